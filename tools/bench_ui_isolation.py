#!/usr/bin/env python3
"""Timing isolation of the UI (issue 6): loop rate, latency and frame-period jitter of the
controller in the real-time simulation, side by side in one run:

  none     the controller alone
  socket   + the control socket with a client subscribed at the highest rate, with preview
  tui      + the control socket with `gimbal-vbac tui` attached (a real process on a pty)

Latency is capture -> serial write on the monotonic clock (the controller's own stamps);
hand-off is the delay from the frame's capture stamp to the start of its processing (p95),
which is where a busy event loop shows. No assertion: figures. On this 2-core machine the
simulator's render and firmware threads share the cores with the controller and the UI;
on the board the camera and the Arduino do that work.

    python tools/bench_ui_isolation.py [--duration 20] [--motion handheld]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading

import numpy as np

# run from a source checkout without installing, as the other tools do
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from gimbal_vbac.cliargs import load_config_or_exit, positive_float
from gimbal_vbac.config import SIM_CONFIG, replace_in
from gimbal_vbac.service.socket_client import ControlClient
from gimbal_vbac.service.socket_server import ControlServer
from gimbal_vbac.sim.closed_loop import sim_config, simulate


def socket_server(cfg, config_path, mode):
    sock = os.path.join(tempfile.mkdtemp(prefix="gimbal-bench-"), "control.sock")
    tcfg = replace_in(cfg, "telemetry.socket_path", sock).telemetry

    @contextlib.asynccontextmanager
    async def serve(controller):
        async with ControlServer(controller, tcfg, config_path=config_path):
            if mode == "socket":
                client = await ControlClient.connect(sock)
                await client.subscribe(rate_hz=tcfg.max_rate_hz, points=True, preview=True)
                try:
                    yield
                finally:
                    await client.close()
            else:
                # the real UI, in its own process on a pty (it needs a terminal)
                master, slave = os.openpty()
                env = dict(os.environ, TERM="xterm-256color", COLUMNS="100", LINES="30")
                proc = subprocess.Popen([sys.executable, "-m", "gimbal_vbac", "tui", "--socket", sock,
                                         "--config", config_path], stdin=slave, stdout=slave,
                                        stderr=slave, env=env, close_fds=True)
                os.close(slave)
                stop = threading.Event()

                def drain():
                    while not stop.is_set():
                        try:
                            if not os.read(master, 65536):
                                return
                        except OSError:
                            return
                threading.Thread(target=drain, daemon=True).start()
                try:
                    yield
                finally:
                    proc.terminate()
                    try:
                        proc.wait(3)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                    stop.set()
                    os.close(master)
    return serve


def measure(cfg, config_path, mode):
    server = None if mode == "none" else socket_server(cfg, config_path, mode)
    res = asyncio.run(simulate(cfg, config_path=config_path, server=server))
    rec = res.controller.recorder.records()
    from gimbal_vbac.service.recorder import STAGES
    handoff = rec["stage_ms"][:, STAGES.index("grab")]
    lat = rec["latency_ms"][np.isfinite(rec["latency_ms"])]
    return {"mode": mode, "loop_hz": res.report["loop_hz"], "frames": res.report["frames"],
            "dropped": res.report["frames_dropped"],
            "latency_ms_mean": float(lat.mean()), "latency_ms_p95": float(np.percentile(lat, 95)),
            "handoff_ms_p95": float(np.percentile(handoff, 95)),
            "rms_error_deg": res.report["rms_error_deg"],
            "states": [s for _, s, _ in res.controller.state_log]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=positive_float, default=20.0)
    ap.add_argument("--motion", default="handheld")
    ap.add_argument("--config", default=str(SIM_CONFIG))
    args = ap.parse_args(argv)
    base = sim_config(load_config_or_exit(args.config), duration_s=args.duration, motion=args.motion,
                      realtime=True)
    rows = [measure(base, args.config, m) for m in ("none", "socket", "tui")]
    print(f"{'mode':8s} {'loop Hz':>8s} {'dropped':>8s} {'lat mean':>9s} {'lat p95':>8s} "
          f"{'hand-off p95':>12s} {'RMS deg':>8s}")
    for r in rows:
        print(f"{r['mode']:8s} {r['loop_hz']:8.2f} {r['dropped']:8d} {r['latency_ms_mean']:8.2f}ms "
              f"{r['latency_ms_p95']:6.2f}ms {r['handoff_ms_p95']:10.2f}ms {r['rms_error_deg']:8.3f}")
    print(json.dumps({r["mode"]: r for r in rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
