"""Honest runs (issue 18, item 6): an interrupted sim reports the simulated time it actually
ran and `interrupted: true`; a long virtual-clock run shows a progress line on a terminal."""

from __future__ import annotations

import asyncio
import io
import json
import os
import pty
import re
import select
import signal
import subprocess
import sys
import time
from contextlib import asynccontextmanager
from pathlib import Path

from gimbal_vbac.config import SIM_CONFIG, load_config
from gimbal_vbac.sim.closed_loop import progress_text, sim_config, simulate
from gimbal_vbac.sim.report import summary_text

REPO = Path(__file__).resolve().parents[2]


def test_progress_text_states_simulated_requested_and_speed():
    assert progress_text(12.34, 60.0, 4.0) == "sim    12.3 / 60 s   21%  3.1x real time"
    assert progress_text(0.0, 60.0, 0.0) == "sim     0.0 / 60 s    0%  —"


def test_summary_of_an_interrupted_run_says_so():
    r = {"duration_s": 5.04, "requested_duration_s": 60.0, "interrupted": True,
         "stopped_by": "SIGINT", "profile": "still", "seed": 1, "law": "feedforward",
         "rms_error_deg": 0.1, "p95_error_deg": 0.2, "max_error_deg": 0.3,
         "optical_axis_rms_deg": 0.1, "roll_rms_deg": 0.0, "loop_hz": 45.0, "frames": 227,
         "frames_dropped": 0, "latency_ms_mean": 12.0, "reacquisitions": 0, "faults": 0,
         "final_state": "HOLD", "mode": "hold"}
    first = summary_text(r, 0.5).splitlines()[0]
    assert first.startswith("simulated 5.04 s of the 60 s requested (interrupted by SIGINT)")
    assert "(10.1x real time)" in first              # 5.04 s in 0.5 s, not 60 s in 0.5 s


def _stop_after(sim_s: float, how: str):
    """A `server` hook that stops the run once the virtual clock passes ``sim_s``."""
    @asynccontextmanager
    async def hook(controller):
        async def watch():
            while controller.clock.now() < sim_s:
                await asyncio.sleep(0.01)
            if how == "signal":
                os.kill(os.getpid(), signal.SIGTERM)
            else:
                controller.request_stop()
        task = asyncio.get_running_loop().create_task(watch())
        try:
            yield
        finally:
            task.cancel()
    return hook


def test_sigterm_in_a_virtual_run_reports_the_time_run_and_interrupted():
    cfg = sim_config(load_config(SIM_CONFIG), duration_s=30.0, motion="still")
    stream = io.StringIO()
    res = asyncio.run(simulate(cfg, server=_stop_after(1.5, "signal"), progress=stream))
    rep = res.report
    assert rep["interrupted"] is True and rep["stopped_by"] == "SIGTERM"
    assert rep["requested_duration_s"] == 30.0
    assert 1.5 <= rep["duration_s"] < 1.8 and abs(res.sim_s - rep["duration_s"]) < 1e-3
    # 45 fps: the frames match the time run, not the time asked for
    assert abs(rep["frames"] - 45 * rep["duration_s"]) < 10
    # the progress line was drawn and wiped (carriage returns, no newline)
    out = stream.getvalue()
    assert "\n" not in out and out.endswith("\r\x1b[K")


def test_a_complete_run_is_not_interrupted():
    cfg = sim_config(load_config(SIM_CONFIG), duration_s=1.0, motion="still")
    rep = asyncio.run(simulate(cfg)).report
    assert rep["interrupted"] is False and rep["stopped_by"] is None
    assert rep["duration_s"] >= 1.0 and rep["requested_duration_s"] == 1.0


def test_ctrl_c_on_the_cli_reports_the_time_run(tmp_path):
    rp = tmp_path / "r.json"
    proc = subprocess.Popen([sys.executable, "-m", "gimbal_vbac", "sim", "--motion", "still",
                             "--duration", "60", "--quiet", "--report", str(rp)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(5.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    rep = json.loads(rp.read_text())
    assert rep["interrupted"] is True and rep["stopped_by"] == "SIGINT"
    assert 0 < rep["duration_s"] < 60
    m = re.search(r"simulated ([0-9.]+) s of the 60 s requested \(interrupted by SIGINT\)", out)
    assert m, out
    assert abs(float(m.group(1)) - rep["duration_s"]) < 0.01


def test_progress_line_on_a_tty_only(tmp_path):
    """On a pseudo-terminal a >10 s virtual run draws `\\rsim ... / 12 s`; on a pipe it does not."""
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "gimbal_vbac", "sim", "--motion", "still",
                             "--duration", "12"], cwd=REPO, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=slave, text=False)
    os.close(slave)
    seen = b""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        r, _, _ = select.select([master], [], [], 0.5)
        if r:
            try:
                chunk = os.read(master, 4096)
            except OSError:       # the child closed its end
                break
            if not chunk:
                break
            seen += chunk
        elif proc.poll() is not None:
            break
    proc.wait(60)
    os.close(master)
    assert proc.returncode == 0
    lines = re.findall(rb"\rsim +([0-9.]+) / 12 s +([0-9]+)%", seen)
    assert lines, seen[-500:]
    t = [float(x) for x, _ in lines]
    assert t == sorted(t) and t[-1] <= 12.0
    piped = subprocess.run([sys.executable, "-m", "gimbal_vbac", "sim", "--motion", "still",
                            "--duration", "10.5"], cwd=REPO, capture_output=True, text=True)
    assert piped.returncode == 0 and "\rsim " not in piped.stderr
