"""Pan-follow on the hand-held base, the whole app on the virtual clock (issue 19's target):
the held axes keep the hold mode's RMS, the followed yaw lags the hand by about its time
constant, and the follow takes no step at the deadband's edge."""

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gimbal_vbac.config import SIM_CONFIG, load_config
from gimbal_vbac.sim.closed_loop import sim_config, simulate

REPO = Path(__file__).resolve().parents[2]
CFG = load_config(SIM_CONFIG)


def test_follow_on_the_handheld_base(tmp_path, capsys):
    rp = tmp_path / "follow.json"
    r = subprocess.run([sys.executable, "-m", "gimbal_vbac", "sim", "--mode", "follow",
                        "--motion", "handheld", "--duration", "10", "--seed", "1", "--quiet",
                        "--report", str(rp)], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert "mode follow: follow_lag_s {yaw:" in r.stdout, r.stdout
    follow = json.loads(rp.read_text())
    hold = asyncio.run(simulate(sim_config(CFG, duration_s=10.0, motion="handheld", seed=1,
                                           mode="hold"))).report
    tau = CFG.control.follow.time_constant_s
    tick_deg = 0.5 / CFG.servos[0].us_per_deg
    fh, hh = follow["held_rms_deg"], hold["held_rms_deg"]
    with capsys.disabled():
        print(f"\n  sim follow (handheld, 10 s): follow_lag_s {follow['follow_lag_s']['yaw']:.3f} "
              f"(tau {tau:g}), follow_delay_s {follow['follow_delay_s']['yaw']:.3f}, "
              f"follow_jerk {follow['follow_jerk']['yaw']:.0f} vs hand_jerk "
              f"{follow['hand_jerk']['yaw']:.0f} deg/s^3, edge step "
              f"{follow['follow_edge_step_deg']['yaw']:.4f} deg (tick {tick_deg:g}); held RMS "
              f"pitch {fh['pitch']:.3f} / roll {fh['roll']:.3f} deg, hold mode "
              f"{hh['pitch']:.3f} / {hh['roll']:.3f} deg")
    assert follow["mode"] == "follow" and follow["final_state"] == "HOLD"
    assert follow["reacquisitions"] == 0
    for axis in ("pitch", "roll"):
        assert fh[axis] <= 1.25 * hh[axis] + 0.02, (axis, fh, hh)
    assert set(follow["follow_lag_s"]) == {"yaw"}
    assert tau <= follow["follow_lag_s"]["yaw"] <= 1.6 * tau
    assert follow["follow_edge_step_deg"]["yaw"] < tick_deg
    assert follow["follow_jerk"]["yaw"] < follow["hand_jerk"]["yaw"]
    # in hold mode nothing follows: the yaw is held like the rest
    assert set(hh) == {"yaw", "pitch", "roll"} and hh["yaw"] < 0.5


@pytest.mark.parametrize("args, fragment", [
    (["--mavlink", ""], "--mavlink: expected a pymavlink connection string"),
    (["--mavlink", "udpin:nonsense", "--duration", "0.5"], "mavlink.endpoint: cannot open 'udpin:nonsense'"),
])
def test_cli_bad_mavlink_flag(args, fragment):
    r = subprocess.run([sys.executable, "-m", "gimbal_vbac", "sim", *args], capture_output=True,
                       text=True, cwd=REPO)
    assert r.returncode == 2, r.stderr
    assert fragment in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_leaving_follow_holds_where_the_follow_left_the_view(tmp_path):
    """The hand turns 20 deg and stays: the view follows (to the deadband); switching to
    hold then holds that view (the tracker relocks on it), it does not swing back."""
    from contextlib import asynccontextmanager
    from gimbal_vbac.telemetry import Command, CommandKind
    csv = tmp_path / "pan.csv"
    csv.write_text("t_s,yaw_deg,pitch_deg,roll_deg\n0,0,0,0\n1,0,0,0\n3,20,0,0\n10,20,0,0\n")
    cfg = sim_config(CFG, duration_s=6.0, motion=str(csv), seed=1, mode="follow")
    results = []

    @asynccontextmanager
    async def serve(c):
        async def go():
            await c.clock.sleep(4.2)          # axes changed while following: no jump either
            results.append((c.clock.now(), await c.command(Command(CommandKind.SET_FOLLOW,
                                                                   {"pitch": "hold"}))))
            await c.clock.sleep(5.0 - c.clock.now())
            results.append((c.clock.now(), await c.command(Command(CommandKind.SET_MODE,
                                                                   {"mode": "hold"}))))
        task = asyncio.get_running_loop().create_task(go())
        try:
            yield
        finally:
            task.cancel()
    res = asyncio.run(simulate(cfg, server=serve))
    assert len(results) == 2 and all(r[1].ok for r in results), results
    rec = res.controller.recorder.records()
    t, q1 = rec["t_s"], rec["q_cmd_deg"][:, 0]
    db = CFG.control.follow.deadband_deg
    before = q1[(t > 4.5) & (t < 5.0)]
    # followed: the yaw joint is back near the deadband's edge, not at -20
    assert np.all(np.abs(before + db) < 1.0), before
    after = q1[t > 5.0]
    assert np.abs(np.diff(q1[t > 4.1])).max() < 0.5       # (a swing back: 18 deg)
    assert np.abs(after - before[-1]).max() < 0.3, (after.min(), after.max(), before[-1])
    assert res.controller.modes.mode == "hold" and res.report["final_state"] == "HOLD"
