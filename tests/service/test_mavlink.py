"""The MAVLink endpoint against clients no one here wrote: pymavlink as a ground station
(its own connection, encoder and decoder, real UDP on localhost) and MAVSDK's Gimbal plugin,
both against the whole controller on the simulator's virtual clock (sim.closed_loop). Times
are the controller's clock (sim time), so the figures do not depend on the machine's speed.
"""

import asyncio
import math
import time
from contextlib import asynccontextmanager

import numpy as np
import pytest

from gimbal_vbac.config import SIM_CONFIG, load_config, replace_in
from gimbal_vbac.modes.attitude import matrix_to_euler, quaternion_to_matrix
from gimbal_vbac.sim.closed_loop import sim_config, simulate
from gimbal_vbac.service import mavlink as M

from mavlink_gcs import GroundStation, free_udp_port

CFG = load_config(SIM_CONFIG)
NAN = math.nan


def _cfg(port, duration_s, **kw):
    cfg = sim_config(CFG, duration_s=duration_s, motion="still", seed=1, **kw)
    return replace_in(cfg, "mavlink.endpoint", f"udpout:127.0.0.1:{port}")


def _run(port, duration_s, script, **kw):
    """simulate() with a pymavlink ground station running ``script(gcs, controller)``."""
    out = {}

    @asynccontextmanager
    async def serve(controller):
        gcs = GroundStation(port, controller.clock)
        out["gcs"] = gcs

        async def go():
            try:
                await script(gcs, controller, out)
            except Exception as exc:          # reported by the test, not lost in a task
                out["error"] = exc
        task = asyncio.get_running_loop().create_task(go())
        try:
            yield
        finally:
            task.cancel()
            gcs.close()
    res = asyncio.run(simulate(_cfg(port, duration_s, **kw), server=serve))
    if "error" in out:
        raise out["error"]
    return res, out


def _euler_deg(m):
    return np.degrees(matrix_to_euler(quaternion_to_matrix(m.q)))


def test_pitchyaw_targets_ack_rate_and_attitude(capsys):
    """Issue 19's targets: after DO_GIMBAL_MANAGER_PITCHYAW (pitch -20, yaw 15) the reported
    attitude is within 0.5 deg of the command within the planned time + 10 %; ACK within
    100 ms; attitude status at 10 +- 1 Hz. An attitude outside the joint range is DENIED and
    nothing moves."""
    port = free_udp_port()

    async def script(gcs, c, out):
        assert await gcs.wait_for("HEARTBEAT", 0.0, 2.0) is not None
        await c.clock.sleep(1.0 - c.clock.now())
        out["ack"] = await gcs.command(M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -20.0, 15.0, NAN,
                                       NAN, M.FLAG_PITCH_LOCK | M.FLAG_ROLL_LOCK | M.FLAG_YAW_LOCK)
        out["t_cmd"] = c.clock.now() - out["ack"][1]
        out["planned_s"] = c.modes.attitude.planned_time_s
        await c.clock.sleep(2.0)
        out["q_before_bad"] = c.core.q_cmd.copy()
        out["bad"] = await gcs.command(M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -80.0, 15.0, NAN,
                                       NAN, 0)
        await c.clock.sleep(0.3)
        out["q_after_bad"] = c.core.q_cmd.copy()

    res, out = _run(port, 4.0, script)
    gcs = out["gcs"]
    result, ack_s = out["ack"]
    assert result == M.MAV_RESULT_ACCEPTED and ack_s <= 0.1, out["ack"]
    # attitude status rate: from our time_boot_ms stamps and from the arrival times
    att = gcs.of_type("GIMBAL_DEVICE_ATTITUDE_STATUS")
    boot = np.array([m.time_boot_ms for _, m in att], float) / 1e3
    arrival = np.array([t for t, _ in att])
    rate_boot = (boot.size - 1) / (boot[-1] - boot[0])
    rate_arrival = (arrival.size - 1) / (arrival[-1] - arrival[0])
    assert 9.0 <= rate_boot <= 11.0 and 9.0 <= rate_arrival <= 11.0, (rate_boot, rate_arrival)
    gaps = np.diff(boot)
    assert gaps.max() < 0.15, gaps.max()           # no burst and silence averaging to 10 Hz
    # the other periodic messages (docs/mavlink.md): HEARTBEAT 1 Hz, MANAGER_STATUS 5 Hz
    # (plus one after each change of control: counted from arrival spacing, not totals)
    for name, hz in (("HEARTBEAT", 1.0), ("GIMBAL_MANAGER_STATUS", 5.0)):
        t = np.array([t for t, mm in gcs.of_type(name)
                      if name != "HEARTBEAT" or mm.get_srcComponent() == 154])
        assert t.size >= 3, (name, t)
        spacing = np.median(np.diff(t))
        assert 0.9 / hz <= spacing <= 1.1 / hz, (name, spacing)
    # the attitude reaches the command: first time it stays within 0.5 deg
    t0, planned = out["t_cmd"], out["planned_s"]
    err = np.array([np.hypot(*(_euler_deg(m)[:2] - (15.0, -20.0))) for _, m in att])
    after = arrival >= t0
    bad = np.flatnonzero(after & (err > 0.5))
    t_reach = arrival[bad[-1] + 1] - t0 if bad.size else 0.0
    with capsys.disabled():
        print(f"\n  MAVLink PITCHYAW -20/15: ACK {ack_s * 1e3:.1f} ms, attitude status "
              f"{rate_boot:.2f} Hz (stamps) / {rate_arrival:.2f} Hz (arrivals), within 0.5 deg "
              f"after {t_reach:.3f} s, planned {planned:.3f} s ({t_reach / planned:.2f} x), "
              f"final error {err[-1]:.3f} deg")
    assert t_reach <= 1.1 * planned, (t_reach, planned)
    assert err[-1] < 0.1
    # flags: all locked (hold), yaw in the vehicle frame; no failure in a healthy run
    m = att[-1][1]
    assert m.flags == M.FLAG_ROLL_LOCK | M.FLAG_PITCH_LOCK | M.FLAG_YAW_LOCK | \
        M.FLAG_YAW_IN_VEHICLE_FRAME and m.failure_flags == 0 and m.gimbal_device_id == 1
    # out of the joint range: DENIED with the reason, never clamped (nothing moved)
    assert out["bad"][0] == M.MAV_RESULT_DENIED
    assert np.allclose(out["q_before_bad"], out["q_after_bad"], atol=1e-6)
    texts = [mm.text for _, mm in gcs.of_type("STATUSTEXT")]
    assert any("pitch (q2)" in t for t in texts), texts
    assert res.report["final_state"] == "HOLD"


def test_commands_control_tracking_and_information():
    """CONFIGURE gives control (others are DENIED), TRACK_RECTANGLE / TRACK_POINT -> centre,
    STOP_TRACKING -> hold, SET_ATTITUDE (message) moves, PITCHYAW flags -> follow per axis,
    REQUEST_MESSAGE -> GIMBAL_MANAGER_INFORMATION; unknown commands: UNSUPPORTED when
    addressed to us, silence when broadcast."""
    port = free_udp_port()
    C = M

    async def script(gcs, c, out):
        assert await gcs.wait_for("HEARTBEAT", 0.0, 2.0) is not None
        await c.clock.sleep(0.8 - c.clock.now())
        r = out.setdefault("r", {})
        r["info"] = await gcs.command(C.MAV_CMD_REQUEST_MESSAGE, C.MSG_GIMBAL_MANAGER_INFORMATION)
        r["dev_info"] = await gcs.command(C.MAV_CMD_REQUEST_MESSAGE, C.MSG_GIMBAL_DEVICE_INFORMATION)
        r["req_other"] = await gcs.command(C.MAV_CMD_REQUEST_MESSAGE, 148)
        # someone else takes control: our commands are refused
        r["cfg_other"] = await gcs.command(C.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, 7, 42, -1, -1)
        r["denied"] = await gcs.command(C.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, 0.0, 5.0, NAN, NAN, 0)
        out["status_other"] = (await gcs.wait_for("GIMBAL_MANAGER_STATUS", c.clock.now(), 0.5))[1]
        r["cfg_self"] = await gcs.command(C.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, -2, -2, -1, -1)
        r["rect"] = await gcs.command(C.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.4, 0.4, 0.6, 0.6)
        out["mode_rect"] = c.modes.mode
        r["point_bad"] = await gcs.command(C.MAV_CMD_CAMERA_TRACK_POINT, 1.5, 0.5, 0.1)
        r["rect_bad"] = await gcs.command(C.MAV_CMD_CAMERA_TRACK_RECTANGLE, 0.6, 0.4, 0.4, 0.6)
        r["stop"] = await gcs.command(C.MAV_CMD_CAMERA_STOP_TRACKING)
        out["mode_stop"] = c.modes.mode
        r["point"] = await gcs.command(C.MAV_CMD_CAMERA_TRACK_POINT, 0.5, 0.5, 0.0)
        out["mode_point"], out["box"] = c.modes.mode, c.snapshot().target_box
        # yaw not locked: follow yaw, hold pitch and roll after the move
        r["follow"] = await gcs.command(C.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, NAN, 5.0, NAN, NAN,
                                        C.FLAG_PITCH_LOCK | C.FLAG_ROLL_LOCK)
        out["mode_follow"] = c.modes.mode
        out["follow_axes"] = c.modes.follow.axes.copy()
        r["unsupported"] = await gcs.command(400, 1.0)        # MAV_CMD_COMPONENT_ARM_DISARM
        r["broadcast"] = await gcs.command(400, 1.0, target=(1, 0), timeout_s=0.2)
        r["other_comp"] = await gcs.command(C.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, 0.0, 5.0,
                                            NAN, NAN, 0, target=(1, 100), timeout_s=0.2)
        await c.clock.sleep(1.0)
        # the message: a quaternion (yaw -10, pitch 10, roll 0), all axes locked
        from gimbal_vbac.modes.attitude import euler_to_matrix, matrix_to_quaternion
        q = matrix_to_quaternion(euler_to_matrix(math.radians(-10), math.radians(10), 0.0))
        gcs.conn.mav.gimbal_manager_set_attitude_send(
            1, 154, C.FLAG_PITCH_LOCK | C.FLAG_ROLL_LOCK | C.FLAG_YAW_LOCK, 0, q, NAN, NAN, NAN)
        await c.clock.sleep(1.6)
        out["euler_after_msg"] = np.degrees(matrix_to_euler(c.modes.attitude.kin.attitude(c.core.q_cmd)))
        out["mode_msg"] = c.modes.mode

    res, out = _run(port, 6.5, script)
    r, gcs = out["r"], out["gcs"]
    A, D, U = C.MAV_RESULT_ACCEPTED, C.MAV_RESULT_DENIED, C.MAV_RESULT_UNSUPPORTED
    assert r["info"][0] == A and r["dev_info"][0] == A and r["req_other"][0] == U
    info = gcs.of_type("GIMBAL_MANAGER_INFORMATION")[-1][1]
    assert info.gimbal_device_id == 1 and info.cap_flags & C.CAP_FLAGS == C.CAP_FLAGS
    # pitch -75..75 from the pitch joint's 15..165 deg, yaw and roll +-90
    assert math.degrees(info.pitch_min) == pytest.approx(-75) and \
        math.degrees(info.pitch_max) == pytest.approx(75)
    assert math.degrees(info.yaw_max) == pytest.approx(90)
    dev = gcs.of_type("GIMBAL_DEVICE_INFORMATION")[-1][1]
    assert dev.vendor_name == "gimbal_vbac"
    assert r["cfg_other"][0] == A and r["denied"][0] == D
    st = out["status_other"]
    assert (st.primary_control_sysid, st.primary_control_compid) == (7, 42)
    assert r["cfg_self"][0] == A
    assert r["rect"][0] == A and out["mode_rect"] == "centre"
    assert r["point_bad"][0] == D and r["rect_bad"][0] == D
    assert r["stop"][0] == A and out["mode_stop"] == "hold"
    assert r["point"][0] == A and out["mode_point"] == "centre" and out["box"] is not None
    assert r["follow"][0] == A and out["mode_follow"] == "follow"
    assert out["follow_axes"].tolist() == [True, False, False]
    assert r["unsupported"][0] == U
    assert r["broadcast"] == (None, None) and r["other_comp"] == (None, None)
    e = out["euler_after_msg"]
    assert np.allclose(e, (-10.0, 10.0, 0.0), atol=0.05), e
    assert out["mode_msg"] == "hold"
    # the follow mode showed in the flags: yaw not locked while it followed
    flags = {m.flags for _, m in gcs.of_type("GIMBAL_DEVICE_ATTITUDE_STATUS")}
    assert C.FLAG_ROLL_LOCK | C.FLAG_PITCH_LOCK | C.FLAG_YAW_IN_VEHICLE_FRAME in flags
    # every ACK carried its command back to the sender
    assert all((m.target_system, m.target_component) == (255, 190)
               for _, m in gcs.of_type("COMMAND_ACK"))


def test_mavsdk_gimbal_plugin_takes_control_and_sets_pitch_yaw(capsys):
    """MAVSDK's Gimbal plugin (the mavsdk wheel's native library) finds the gimbal, takes
    primary control, sets pitch -20 / yaw 15 (DO_GIMBAL_MANAGER_PITCHYAW) and reads the
    attitude back from GIMBAL_DEVICE_ATTITUDE_STATUS."""
    try:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.gimbal import ControlMode, GimbalAsync, GimbalMode, SendMode
    except ImportError as exc:             # pragma: no cover - only where the wheel cannot load
        pytest.skip(f"mavsdk cannot run here: {exc}")
    port = free_udp_port()
    out = {}
    WALL_LIMIT_S = 60.0

    @asynccontextmanager
    async def serve(c):
        async def script():
            w0 = time.monotonic()
            try:
                conf = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
                async with Mavsdk(conf) as sdk:
                    await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
                    systems = []
                    while not systems and time.monotonic() - w0 < WALL_LIMIT_S:
                        systems = await sdk.get_systems()
                        await asyncio.sleep(0.05)
                    g = GimbalAsync(systems[0])
                    async for gl in g.subscribe_gimbal_list():
                        if gl.gimbals:
                            break
                    out["gimbals"] = [(x.gimbal_id, x.gimbal_manager_component_id)
                                      for x in gl.gimbals]
                    gid = gl.gimbals[0].gimbal_id
                    await g.take_control(gid, ControlMode.PRIMARY)
                    out["control"] = await g.get_control_status(gid)
                    await g.set_angles(gid, 0.0, -20.0, 15.0, GimbalMode.YAW_LOCK, SendMode.ONCE)
                    t_cmd = c.clock.now()
                    out["planned_s"] = c.modes.attitude.planned_time_s
                    while c.clock.now() < t_cmd + 1.1 * out["planned_s"] + 0.2 and \
                            time.monotonic() - w0 < WALL_LIMIT_S:
                        await asyncio.sleep(0.02)
                    out["attitude"] = await g.get_attitude(gid)
            except Exception as exc:
                out["error"] = exc
            finally:
                c.request_stop()
        task = asyncio.get_running_loop().create_task(script())
        try:
            yield
        finally:
            task.cancel()

    res = asyncio.run(simulate(_cfg(port, 120.0), server=serve))
    if "error" in out:
        raise out["error"]
    a = out["attitude"].euler_angle_forward
    with capsys.disabled():
        print(f"\n  MAVSDK: gimbals {out['gimbals']}, control {out['control'].control_mode}, "
              f"attitude read back pitch {a.pitch_deg:.3f} yaw {a.yaw_deg:.3f} roll "
              f"{a.roll_deg:.3f} deg (planned {out['planned_s']:.3f} s)")
    assert out["gimbals"] == [(1, 154)]
    assert out["control"].control_mode == ControlMode.PRIMARY
    assert (out["control"].sysid_primary_control, out["control"].compid_primary_control) == (245, 190)
    assert abs(a.pitch_deg + 20.0) < 0.5 and abs(a.yaw_deg - 15.0) < 0.5 and abs(a.roll_deg) < 0.5
    assert res.controller.modes.mode == "hold"            # YAW_LOCK: every axis held


# ------------------------------------------------------------------ pure parts


def test_our_quaternion_matches_pymavlinks():
    """The attitude's quaternion against pymavlink's own Euler -> quaternion (z-y'-x'')."""
    from pymavlink.quaternion import Quaternion
    from gimbal_vbac.modes.attitude import euler_to_matrix, matrix_to_quaternion
    rng = np.random.default_rng(3)
    for _ in range(200):
        yaw, pitch, roll = rng.uniform(-math.pi, math.pi), rng.uniform(-1.5, 1.5), \
            rng.uniform(-math.pi, math.pi)
        ours = np.array(matrix_to_quaternion(euler_to_matrix(yaw, pitch, roll)))
        theirs = np.array(Quaternion([roll, pitch, yaw]).q)
        theirs *= np.sign(theirs[0]) or 1.0
        assert np.allclose(ours, theirs, atol=1e-9), (ours, theirs)


def test_control_update_rules():
    src = (245, 190)
    f = M._control_update
    assert f((0, 0), 7, 42, src) == (7, 42)
    assert f((7, 42), -1, -1, src) == (7, 42)
    assert f((7, 42), -2, -2, src) == src
    assert f((7, 42), -3, -3, src) == (7, 42)          # not in control: nothing to remove
    assert f(src, -3, -3, src) == (0, 0)
    assert f(src, 0, 0, src) == (0, 0)


def test_missing_pymavlink_is_one_line(monkeypatch):
    import builtins
    real = builtins.__import__

    def fake(name, *a, **k):
        if name.startswith("pymavlink"):
            raise ImportError("No module named 'pymavlink'")
        return real(name, *a, **k)
    monkeypatch.setattr(builtins, "__import__", fake)
    from gimbal_vbac.errors import UsageError
    with pytest.raises(UsageError) as e:
        M.mavlink_endpoint_arg("udpout:127.0.0.1:14550")
    assert str(e.value) == "--mavlink: needs pymavlink; install the extra: " \
                           "pip install 'gimbal_vbac[mavlink]'"
