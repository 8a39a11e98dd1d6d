"""The whole controller in the closed-loop simulator, on the virtual clock (issue 5 tests).

Each run is the real Controller, the real SerialLink over a real pty to the simulated
firmware, the rendered camera and the servo physics; only time is virtual.
"""

import asyncio
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gimbal_vbac.config import SIM_CONFIG, load_config
from gimbal_vbac.sim.closed_loop import simulate, sim_config
from gimbal_vbac.sim.harness import FaultPlan
from gimbal_vbac.sim.motion import make_profile

REPO = Path(__file__).resolve().parents[2]


def run(motion, duration, faults=None, **kw):
    cfg = sim_config(load_config(SIM_CONFIG), duration_s=duration, motion=motion, **kw)
    return asyncio.run(simulate(cfg, faults=faults))


def test_still_holds_within_005_deg():
    # With the sim's default 0.5 us servo deadband: the feed-forward law's setpoint
    # hysteresis at rest keeps it from hunting around the deadband.
    cfg = sim_config(load_config(SIM_CONFIG), duration_s=3.0, motion="still")
    assert cfg.sim.servo_deadband_us == 0.5
    r = asyncio.run(simulate(cfg))
    after = r.error_deg[r.t_s > 2.0]
    assert after.size > 30 and after.max() < 0.05
    assert r.report["faults"] == 0 and r.report["final_state"] == "HOLD"


def test_steps_settle_within_1_5_s():
    r = run("steps", 9.0)
    windows = [w for w in make_profile("steps").step_windows if w[0] < 7.5]
    assert len(windows) == 2
    for start, _end in windows:
        t_settle = start + 1.5
        seg = r.error_deg[(r.t_s >= t_settle) & (r.t_s < start + 3.0)]
        assert seg.size > 30 and seg.max() < 0.2, (start, seg.max())
        # and the step really disturbed the view (the test would pass on a frozen world)
        assert r.error_deg[(r.t_s >= start) & (r.t_s < t_settle)].max() > 0.3
    assert r.report["settle_times_s"][0] is not None and r.report["settle_times_s"][0] < 1.5


def test_handheld_completes_with_finite_metrics_and_no_fault():
    r = run("handheld", 5.0, seed=4)
    rep = r.report
    for key in ("rms_error_deg", "p95_error_deg", "max_error_deg", "optical_axis_rms_deg",
                "roll_rms_deg", "latency_ms_mean"):
        assert rep[key] is not None and np.isfinite(rep[key]), key
    assert rep["faults"] == 0 and rep["frames"] == 225 and rep["loop_hz"] == pytest.approx(45, abs=0.1)
    assert rep["rms_error_deg"] < 1.0


def test_proportional_law_lags_the_hand():
    """The baseline is really the thesis's law: the same motion, several times the error."""
    ours = run("sine", 4.0).report["rms_error_deg"]
    prop = run("sine", 4.0, law="proportional").report["rms_error_deg"]
    assert prop > 5 * ours


@pytest.fixture
def drift_csv(tmp_path):
    """A hand turning slowly (5 deg/s yaw) after 1 s: a fault displaces the view measurably,
    but stays within what frame-to-frame tracking can bridge after a 1 s gap."""
    p = tmp_path / "drift.csv"
    p.write_text("t_s,yaw_deg,pitch_deg,roll_deg\n0,0,0,0\n1,0,0,0\n13,60,0,0\n")
    return str(p)


def test_camera_and_serial_unplugged_recover(drift_csv):
    faults = FaultPlan(camera=((3.0, 1.0),), serial=((7.0, 1.0),))
    r = run(drift_csv, 11.0, faults=faults)
    rep = r.report
    assert rep["camera_faults"] == 1 and rep["link_faults"] == 1 and rep["faults"] == 2
    states = [s for _, s in r.states]
    assert states.count("FAULT") == 2 and states[-1] == "HOLD"
    clean = run(drift_csv, 11.0)                # the same base without faults
    for t_back in (4.0, 8.0):
        during = r.error_deg[(r.t_s > t_back - 0.5) & (r.t_s < t_back + 0.05)]
        assert during.max() > 1.0               # the servos really held while the base turned
        window = lambda x: (x.t_s > t_back + 2.0) & (x.t_s < t_back + 2.5)  # noqa: E731
        after, base = r.error_deg[window(r)], clean.error_deg[window(clean)]
        # back to what the law leaves on this base anyway, within 0.1 deg (the guard's level
        # may differ between the two runs in this window: the rate level's lag on a 5 deg/s
        # drift is ~0.15 deg until the full level is confirmed), and below 0.25 deg
        assert after.size > 10 and after.max() < min(base.max() + 0.1, 0.25), \
            (t_back, after.max(), base.max())


WALL_TIME_KEYS = ("loop_stall_max_ms", "loop_stall_p99_ms")   # the event loop's wall time


def test_same_seed_same_report():
    a = run("handheld", 2.0, seed=9).report
    b = run("handheld", 2.0, seed=9).report
    c = run("handheld", 2.0, seed=10).report
    for r in (a, b):
        assert r["loop_stall_max_ms"] >= r["loop_stall_p99_ms"] >= 0   # measured on every run
    assert {k: v for k, v in a.items() if k not in WALL_TIME_KEYS} == \
        {k: v for k, v in b.items() if k not in WALL_TIME_KEYS}
    assert a["rms_error_deg"] != c["rms_error_deg"]


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "gimbal_vbac", *args], capture_output=True,
                          text=True, cwd=REPO, **kw)


def test_sim_cli_report(tmp_path):
    rp = tmp_path / "r.json"
    r = _cli("sim", "--motion", "handheld", "--duration", "2", "--seed", "3", "--quiet",
             "--report", str(rp), "--record", str(tmp_path / "rec"))
    assert r.returncode == 0, r.stderr
    rep = json.loads(rp.read_text())
    for key in ("rms_error_deg", "p95_error_deg", "max_error_deg", "optical_axis_rms_deg",
                "roll_rms_deg", "settle_time_s", "loop_hz", "frames", "frames_dropped",
                "reacquisitions", "faults", "latency_ms_mean"):
        assert key in rep
    assert "pointing error after lock" in r.stdout
    assert (tmp_path / "rec" / "records.npz").is_file()
    header = json.loads((tmp_path / "rec" / "header.json").read_text())
    assert header["records"] == rep["frames"] and header["config"]["sim"]["seed"] == 3


@pytest.mark.parametrize("args, fragment", [
    (["--scene", "/nonexistent.png"], "--scene: file not found"),
    (["--motion", "wobble"], "--motion: expected one of still, steps, sine, handheld or a .csv file"),
    (["--duration", "-3"], "--duration: expected a number > 0, got '-3'"),
    (["--seed", "x"], "--seed: expected an integer >= 0"),
    (["--tui"], "--tui: needs --realtime"),
    (["--report", "/nonexistent/dir/r.json"], "--report: directory does not exist"),
])
def test_sim_cli_bad_input(args, fragment):
    r = _cli("sim", *args)
    assert r.returncode == 2
    assert fragment in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_sim_cli_bad_scene_and_csv(tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    r = _cli("sim", "--scene", str(bad))
    assert r.returncode == 2 and "--scene:" in r.stderr and str(bad) in r.stderr
    csv = tmp_path / "m.csv"
    csv.write_text("t_s,yaw_deg,pitch_deg,roll_deg\n0,0,0,0\n1,x,0,0\n")
    r = _cli("sim", "--motion", str(csv))
    assert r.returncode == 2 and "m.csv:3:" in r.stderr, r.stderr


def test_sigterm_mid_run_exits_0_with_report(tmp_path):
    rp = tmp_path / "r.json"
    proc = subprocess.Popen([sys.executable, "-m", "gimbal_vbac", "sim", "--motion", "still",
                             "--duration", "600", "--quiet", "--report", str(rp)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(4.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    rep = json.loads(rp.read_text())
    assert 0 < rep["frames"] < 600 * 45
    assert rep["interrupted"] is True and rep["stopped_by"] == "SIGTERM"
    assert 0 < rep["duration_s"] < 600 and rep["requested_duration_s"] == 600


def test_sim_realtime_serves_the_socket_without_the_tui(tmp_path):
    """`sim --realtime --socket PATH`: a client attaches, gets telemetry with the loop-health
    figures, stops the run; the report has them too."""
    from gimbal_vbac.service.socket_client import ControlClient
    from gimbal_vbac.telemetry import Command, CommandKind

    sock, rp = tmp_path / "c.sock", tmp_path / "r.json"
    proc = subprocess.Popen([sys.executable, "-m", "gimbal_vbac", "sim", "--realtime", "--quiet",
                             "--duration", "60", "--socket", str(sock), "--report", str(rp)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    async def operate():
        for _ in range(300):
            try:
                return await ControlClient.connect(sock)
            except (ConnectionError, OSError):
                await asyncio.sleep(0.05)
        raise AssertionError("no socket")

    async def main():
        c = await operate()
        await c.subscribe(20.0)
        for _ in range(300):
            snap = c.snapshot()
            if c.telemetry_count > 5 and np.isfinite(snap.loop_stall_max_ms):
                break
            await asyncio.sleep(0.05)
        assert snap.loop_stall_max_ms >= snap.loop_stall_p99_ms >= 0
        assert (await c.command(Command(CommandKind.STOP))).ok
        await c.close()

    try:
        asyncio.run(main())
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    rep = json.loads(rp.read_text())
    assert rep["realtime"] is True and rep["loop_stall_max_ms"] >= rep["loop_stall_p99_ms"] >= 0
    assert "event loop stall (wall time)" in out


@pytest.mark.parametrize("args, fragment", [
    (["--socket", "/tmp/x.sock"], "--socket: needs --realtime"),
    (["--realtime", "--socket", "/nonexistent/dir/c.sock"], "--socket: directory does not exist"),
])
def test_sim_socket_flag_is_checked_first(args, fragment):
    r = _cli("sim", *args)
    assert r.returncode == 2 and fragment in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_the_learned_hand_predictor_lowers_the_handheld_error():
    """control.feedforward.hand_predictor (control/hand_predictor.py) against the quadratic
    extrapolation alone, the same 20 s in the hand (seed 1, the nominal plant): the error
    after the first 5 s (the law at the full level, the predictor learned) is lower by a
    quarter at least (measured: 0.291 -> 0.171 deg RMS)."""
    from gimbal_vbac.config import replace_in
    rms = {}
    for on in (False, True):
        cfg = sim_config(load_config(SIM_CONFIG), duration_s=20.0, motion="handheld", seed=1)
        cfg = replace_in(cfg, "control.feedforward.hand_predictor", on)
        r = asyncio.run(simulate(cfg))
        late = r.error_deg[r.t_s > 5.0]
        rms[on] = float(np.sqrt(np.mean(late ** 2)))
        assert r.report["law_level"] == "full" and r.report["faults"] == 0
    print(f"handheld 5-20 s: quadratic {rms[False]:.3f} deg RMS, learned {rms[True]:.3f}")
    assert rms[True] < 0.75 * rms[False]
