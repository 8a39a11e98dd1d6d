"""Shared helpers of the controller tests (tests/service/): the controller in the closed-loop
simulator on the virtual clock, with the setpoints observed at both ends of the link."""

import asyncio
import contextlib

import numpy as np

from gimbal_vbac.config import SIM_CONFIG, load_config, replace_in
from gimbal_vbac.link import protocol as P
from gimbal_vbac.service.controller import STATE_NAMES, Controller
from gimbal_vbac.sim.closed_loop import sim_config, simulate
from gimbal_vbac.sim.harness import FaultPlan
from gimbal_vbac.telemetry import Command, CommandKind

FPS = 45.0
DRIFT_DEG_S = 5.0          # the base turns in yaw at this rate from DRIFT_START_S on
DRIFT_START_S = 0.5
Q_HOME = np.radians(load_config(SIM_CONFIG).kinematics.home_deg)
PROCESSING_S = load_config(SIM_CONFIG).sim.processing_ms / 1e3   # virtual time a frame takes


def _ticks_to_rad(offsets_ticks, servos) -> np.ndarray:
    """SET_TARGETS offsets back to joint angles (the inverse of link.units.joint_to_offsets_ticks)."""
    return np.radians([o / (P.TICKS_PER_US * s.us_per_deg) + s.zero_offset_deg
                       for o, s in zip(offsets_ticks, servos)])


class SetpointSpy:
    """The setpoints of a run, seen at both ends of the link.

    ``calls``: (controller time s, controller state, q_rad) of every send_joint_targets call;
    ``received``: (virtual time s, q_rad) of every SET_TARGETS the simulated firmware decoded.
    """

    def __init__(self, controller: Controller):
        self.calls: list[tuple[float, str, np.ndarray]] = []
        self.received: list[tuple[float, np.ndarray]] = []
        clock, link, fw = controller.clock, controller.link, controller.source.fw
        send, receive = link.send_joint_targets, fw.receive
        decoder = P.FrameDecoder()

        def spy_send(q_rad, *args, **kwargs):
            self.calls.append((clock.now(), controller.state.value, np.array(q_rad, float)))
            return send(q_rad, *args, **kwargs)

        def spy_receive(data):
            for f in decoder.feed(data):
                if isinstance(f, P.WireFrame) and f.type == P.SetTargets.TYPE:
                    msg = P.decode_message(f)
                    self.received.append((clock.now(), _ticks_to_rad(msg.offsets_ticks,
                                                                     controller.cfg.servos)))
            return receive(data)

        link.send_joint_targets = spy_send
        fw.receive = spy_receive

    def sent_between(self, t0: float, t1: float) -> list[np.ndarray]:
        return [q for t, _, q in self.calls if t0 <= t < t1]

    def received_between(self, t0: float, t1: float) -> list[np.ndarray]:
        return [q for t, q in self.received if t0 <= t < t1]

    def last_before(self, t: float) -> np.ndarray:
        return [q for tc, _, q in self.calls if tc < t][-1]

    def first_from(self, t: float) -> np.ndarray:
        return next(q for tc, _, q in self.calls if tc >= t)


def run_sim(duration_s: float, *, motion: str = "still", faults: FaultPlan | None = None,
            at: tuple = (), setup=None, auto_lock: bool = True,
            initial_offset_deg: float | None = None, injected=None, check_ok: bool = True,
            results: list | None = None):
    """The controller in the simulator; ``at``: (virtual time s, action(controller)) pairs run
    between frames (an action may return a coroutine, e.g. controller.command(...));
    ``setup(controller)`` runs before the loop starts. Returns (SimResult, SetpointSpy)."""
    cfg = sim_config(load_config(SIM_CONFIG), duration_s=duration_s, motion=motion)
    cfg = replace_in(cfg, "control.auto_lock", auto_lock)
    spies = []

    @contextlib.asynccontextmanager
    async def around(controller):
        spies.append(SetpointSpy(controller))
        if setup is not None:
            setup(controller)

        async def script():
            for t, action in at:
                await controller.clock.sleep(t - controller.clock.now())
                result = action(controller)
                if asyncio.iscoroutine(result):
                    res = await result
                    if results is not None:
                        results.append((controller.clock.now(), res))
                    if check_ok:
                        assert res.ok, res
        task = asyncio.get_running_loop().create_task(script())
        try:
            yield
        finally:
            task.cancel()

    result = asyncio.run(simulate(cfg, faults=faults, server=around,
                                  initial_offset_deg=initial_offset_deg, injected=injected))
    return result, spies[0]


def states_of(controller) -> list[str]:
    return [s for _, s, _ in controller.state_log]


def entered(controller, state: str, nth: int = 0) -> float:
    """Controller time of the nth entry into ``state``."""
    return [t for t, s, _ in controller.state_log if s == state][nth]


def command(kind: CommandKind):
    return lambda controller: controller.command(Command(kind))


def frames_in_state(controller, state: str) -> int:
    rec = controller.recorder.records()
    return int(np.count_nonzero(rec["state"] == STATE_NAMES.index(state)))


