"""Live tuning (issue 18, item 3): set_feedforward / set_pid / jog validated by the command
table, applied to the running law; a gain changed in a running sim changes the law's output."""

from __future__ import annotations

import asyncio
import dataclasses
from contextlib import asynccontextmanager

import numpy as np
import pytest

from gimbal_vbac.config import FeedForwardConfig, SIM_CONFIG, load_config
from gimbal_vbac.service.commands import RequestError, validate_command
from gimbal_vbac.service.recorder import Recorder
from gimbal_vbac.sim.closed_loop import sim_config, simulate
from gimbal_vbac.telemetry import Command, CommandKind, Telemetry

T_CHANGE_S = 1.5


def _tune_at(t_s: float, cmd: Command | None, seen: list):
    """A `server` hook: at t_s on the virtual clock send ``cmd`` and note the result and the
    law's state right after."""
    @asynccontextmanager
    async def hook(controller):
        async def go():
            while controller.clock.now() < t_s:
                await asyncio.sleep(0.005)
            if cmd is not None:
                res = await controller.command(cmd)
                seen.append((res, controller.core.law_impl, controller.snapshot()))
            else:
                seen.append((None, controller.core.law_impl, controller.snapshot()))
        task = asyncio.get_running_loop().create_task(go())
        try:
            yield
        finally:
            task.cancel()
    return hook


def _run(cmd: Command | None, law: str = "feedforward"):
    cfg = sim_config(load_config(SIM_CONFIG), duration_s=3.0, motion="handheld", seed=2, law=law)
    rec = Recorder(capacity=1000)
    seen: list = []
    asyncio.run(simulate(cfg, server=_tune_at(T_CHANGE_S, cmd, seen), recorder=rec))
    r = rec.records()
    return r["t_s"], np.asarray(r["q_cmd_deg"]), seen


def test_a_feedforward_gain_changed_in_a_running_sim_changes_the_law_output():
    t0, q0, seen0 = _run(None)
    t1, q1, seen1 = _run(Command(CommandKind.SET_FEEDFORWARD, {"correction_gain": 5.0,
                                                               "filter_hz": 2.0}))
    res, law, _ = seen1[0]
    assert res.ok and res.message == "feedforward correction_gain 5, filter_hz 2"
    assert (law.correction_gain, law.filter_hz) == (5.0, 2.0)
    n = min(len(t0), len(t1))
    assert np.array_equal(t0[:n], t1[:n])                    # same virtual frames
    before = t0[:n] < T_CHANGE_S - 0.05
    after = t0[:n] > T_CHANGE_S + 0.1
    # deterministic: identical setpoints up to the change, different after it
    assert np.array_equal(q0[:n][before], q1[:n][before])
    diff = np.abs(q0[:n][after] - q1[:n][after]).max()
    assert diff > 0.05, diff
    # telemetry carries the law's tunables for the Gains screen
    snap: Telemetry = seen0[0][2]
    shipped = load_config(SIM_CONFIG).control.feedforward.correction_gain
    assert snap.law == "feedforward" and snap.law_params["correction_gain"] == shipped
    assert set(snap.law_params) == {f.name for f in dataclasses.fields(FeedForwardConfig)}
    assert {"filter_hz", "latency_compensation", "camera_latency_s", "actuation_delay_s",
            "transport_delay_s", "servo_lag_s", "correction_gain"} <= set(snap.law_params)
    assert Telemetry.from_json(snap.to_json()).law_params == snap.law_params
    # the guard's level and its changes are in telemetry (the UI and socket clients see a
    # step-down); a 3 s run starts at the rate level
    back = Telemetry.from_json(snap.to_json())
    assert snap.law_level in ("rate", "full") and back.law_level == snap.law_level
    assert back.guard_events == snap.guard_events >= 0


def test_set_pid_changes_only_the_keys_given():
    _t, _q, seen = _run(Command(CommandKind.SET_PID, {"kp": 3.0}), law="pid")
    res, law, _snap = seen[0]
    assert res.ok and (law.pid.kp, law.pid.ki, law.pid.kd) == (3.0, 4.0, 0.05)


@pytest.mark.parametrize("kind, args, field, fragment", [
    (CommandKind.SET_FEEDFORWARD, {}, "args", "expected at least one of 'filter_hz'"),
    (CommandKind.SET_FEEDFORWARD, {"correction_gain": -1}, "args.correction_gain",
     "expected a number in (0, 10000], got -1"),
    (CommandKind.SET_FEEDFORWARD, {"corection_gain": 5}, "args.corection_gain",
     "did you mean 'correction_gain'?"),
    (CommandKind.SET_FEEDFORWARD, {"latency_compensation": 1}, "args.latency_compensation",
     "expected true or false, got 1"),
    (CommandKind.SET_PID, {"kp": "fast"}, "args.kp", "expected a number in [0, 1000], got 'fast'"),
    (CommandKind.JOG, {"joint": 3, "delta_deg": 1}, "args.joint", "expected 0 (yaw), 1 (pitch) or 2 (roll)"),
    (CommandKind.JOG, {"joint": 0, "delta_deg": 11}, "args.delta_deg", "in [-10, 10], got 11"),
    (CommandKind.JOG, {"joint": 0}, "args.delta_deg", "missing required key"),
])
def test_bad_tuning_arguments_name_the_field(kind, args, field, fragment):
    with pytest.raises(RequestError) as e:
        validate_command(kind, args)
    assert e.value.field == field and fragment in e.value.message, (e.value.field, e.value.message)


def test_jog_moves_one_joint_speed_limited_and_releases_the_lock():
    cfg = sim_config(load_config(SIM_CONFIG), duration_s=3.0, motion="still", seed=1)
    seen: list = []
    rec = Recorder(capacity=1000)
    asyncio.run(simulate(cfg, server=_tune_at(T_CHANGE_S, Command(CommandKind.JOG, {
        "joint": 0, "delta_deg": 5.0}), seen), recorder=rec))
    res, _law, snap = seen[0]
    assert res.ok and "not holding" in res.message
    r = rec.records()
    t, q, state = r["t_s"], np.asarray(r["q_cmd_deg"]), r["state"]
    i0 = np.searchsorted(t, T_CHANGE_S)
    yaw0 = q[i0 - 1, 0]
    assert abs(q[-1, 0] - yaw0 - 5.0) < 0.3                 # moved 5 deg of yaw...
    assert np.abs(q[-1, 1:] - q[i0 - 1, 1:]).max() < 0.05   # ...and nothing else
    rate = np.abs(np.diff(q[i0:, 0]) / np.diff(t[i0:]))
    assert rate.max() <= 90.0 + 1.0                         # at the homing speed limit
    from gimbal_vbac.service.controller import STATE_NAMES
    assert STATE_NAMES[state[-1]] == "IDLE"                 # the lock was released


def test_a_gain_change_keeps_a_plant_files_per_servo_model(tmp_path):
    """With control.plant_file the servo estimate runs each servo's own fit; a gain changed
    live leaves it (the controller used to set the section's one response on every change)."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "ident"))
    from test_plant_file import plant, servo

    from gimbal_vbac.config import replace_in
    from gimbal_vbac.ident.plant_file import ServosFit, write_plant_file
    p = tmp_path / "plant.yaml"
    write_plant_file(p, plant(servos=ServosFit(yaw=servo(delay_s=0.0290), pitch=None,
                                               roll=servo(natural_hz=12.0))))
    joints: list = []

    @asynccontextmanager
    async def hook(controller):
        async def go():
            while controller.clock.now() < 1.0:
                await asyncio.sleep(0.005)
            joints.append(controller.core.servo.joints)
            res = await controller.command(Command(CommandKind.SET_FEEDFORWARD,
                                                   {"correction_gain": 30.0}))
            joints.append((res, controller.core.servo.joints, controller.core.law_impl))
        task = asyncio.get_running_loop().create_task(go())
        try:
            yield
        finally:
            task.cancel()
    cfg = replace_in(sim_config(load_config(SIM_CONFIG), duration_s=1.5, seed=1),
                     "control.plant_file", str(p))
    asyncio.run(simulate(cfg, recorder=Recorder(), server=hook))
    before, (res, after, law) = joints
    assert res.ok and law.correction_gain == 30.0
    assert before[0].delay_s != 0.0 and before[0].backlash_rad > 0      # the per-servo fit
    assert after == before and law.guard.arm.model == law.config_model
    assert law.config_model.joints == before
