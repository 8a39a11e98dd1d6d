"""A fake controller with the ControllerHandle interface, and fixed telemetry for UI tests.

Deterministic: no clocks, no random numbers; the preview and the feature points are computed
from fixed formulas, so snapshots of the UI are identical on every run.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time

import numpy as np

from gimbal_vbac.telemetry import (Command, CommandKind, CommandResult, LinkStatus, State,
                                   Telemetry)

_NEXT_STATE = {
    CommandKind.HOLD: State.HOLD,
    CommandKind.RELEASE: State.IDLE,
    CommandKind.REACQUIRE: State.ACQUIRE,
    CommandKind.HOME: State.HOME,
}


def fixed_preview(width: int = 80, height: int = 60) -> np.ndarray:
    """A grey test scene: diagonal gradient, a bright disc and a dark checker patch."""
    y, x = np.mgrid[0:height, 0:width]
    img = 40 + 120 * (x + y) / (width + height)
    img[(x - 0.3 * width) ** 2 + (y - 0.4 * height) ** 2 < (0.15 * height) ** 2] = 230
    patch = (x > 0.6 * width) & (x < 0.85 * width) & (y > 0.5 * height) & (y < 0.85 * height)
    img[patch & (((x // 4) + (y // 4)) % 2 == 0)] = 15
    return img.astype(np.uint8)


def fixed_points(n: int = 12, size=(320, 240), offset_px=(3.0, -2.0)) -> tuple[np.ndarray, np.ndarray]:
    """Desired points on an ellipse round the image centre; tracked ones displaced from them."""
    w, h = size
    a = np.arange(n) * 2 * math.pi / n
    desired = np.stack([w / 2 + 0.3 * w * np.cos(a), h / 2 + 0.3 * h * np.sin(a)], axis=1)
    tracked = desired + np.asarray(offset_px) * (1 + 0.5 * np.cos(3 * a))[:, None]
    return tracked.astype(np.float32), desired.astype(np.float32)


FEEDFORWARD_PARAMS = {"filter_hz": 5.0, "latency_compensation": True, "camera_latency_s": 0.022,
                      "actuation_delay_s": 0.01, "transport_delay_s": 0.0005,
                      "servo_lag_s": 0.02, "correction_gain": 60.0}


def make_telemetry(state: State = State.HOLD, **over) -> Telemetry:
    """Fixed, plausible telemetry; ``over`` replaces fields."""
    pts, des = fixed_points()
    fault = state is State.FAULT
    link = LinkStatus(connected=not fault, port="/dev/gimbal-arduino",
                      firmware_version="" if fault else "1.0.2", enabled=not fault,
                      failsafe=fault, frames_sent=12345, naks=0, crc_errors=0,
                      rtt_ms=math.nan if fault else 1.8,
                      error="serial: device disconnected" if fault else "")
    base = Telemetry(
        t_s=12.5, frame_index=562, state=state, loop_hz=0.0 if fault else 44.9,
        latency_ms=math.nan if fault else 14.2, latency_p95_ms=math.nan if fault else 17.9,
        stage_ms={"grab": 0.4, "track": 0.9, "control": 0.1, "link": 0.1},
        n_features=0 if fault else 12, error_px=math.nan if fault else 1.84,
        error_deg=math.nan if fault else 0.21,
        q_deg=(-12.3, 98.6, 84.0), q_dot_deg_s=(1.25, -0.5, 0.0),
        joint_lower_deg=(-90.0, 15.0, -90.0), joint_upper_deg=(90.0, 165.0, 90.0),
        at_limit=(False, False, True), gains=(6.0, 3.0, 40.0), law="proportional",
        law_params={"lambda0": 6.0, "lambda_inf": 3.0, "slope": 40.0}, link=link,
        image_size=(320, 240), capture_size=(640, 480),
        points_px=None if fault else pts, desired_px=None if fault else des,
        preview=fixed_preview(), message="serial link lost; retrying" if fault else "locked")
    return dataclasses.replace(base, **over)


class FakeController:
    """Records commands, applies them to its telemetry, and can run a fake control loop."""

    def __init__(self, snap: Telemetry | None = None, *, result: CommandResult | None = None):
        self.snap = snap or make_telemetry(State.IDLE)
        self.commands: list[Command] = []
        self.result = result            # forced result (e.g. a rejection); None: accept
        self.ticks = 0                  # iterations of run_loop
        self.max_gap_s = 0.0            # longest interval between two loop iterations
        self.command_delay_s = 0.0

    def snapshot(self) -> Telemetry:
        return self.snap

    async def command(self, cmd: Command) -> CommandResult:
        self.commands.append(cmd)
        if self.command_delay_s:
            await asyncio.sleep(self.command_delay_s)
        if self.result is not None:
            return self.result
        s = self.snap
        if cmd.kind in _NEXT_STATE:
            s = dataclasses.replace(s, state=_NEXT_STATE[cmd.kind])
        elif cmd.kind in (CommandKind.ENABLE, CommandKind.DISABLE):
            s = dataclasses.replace(s, link=dataclasses.replace(
                s.link, enabled=cmd.kind is CommandKind.ENABLE))
        elif cmd.kind is CommandKind.SET_MODE:
            s = dataclasses.replace(s, mode=cmd.args["mode"], mode_phase="")
        elif cmd.kind is CommandKind.SELECT_TARGET:
            box = cmd.args.get("rect_px")
            if box is not None:       # capture px -> processing px for the overlay
                kx = s.image_size[0] / s.capture_size[0] if s.capture_size[0] else 1.0
                ky = s.image_size[1] / s.capture_size[1] if s.capture_size[1] else 1.0
                box = (box[0] * kx, box[1] * ky, box[2] * kx, box[3] * ky)
            s = dataclasses.replace(s, mode="centre", mode_phase="tracking", target_box=box)
        elif cmd.kind is CommandKind.SAVE_VIEW:
            s = dataclasses.replace(s, views=tuple(sorted(set(s.views) | {cmd.args["name"]})))
        elif cmd.kind is CommandKind.DELETE_VIEW:
            s = dataclasses.replace(s, views=tuple(v for v in s.views if v != cmd.args["name"]))
        elif cmd.kind is CommandKind.GOTO_VIEW:
            s = dataclasses.replace(s, mode="slew", mode_phase="point", slew_progress=0.0,
                                    slew_planned_s=1.39)
        elif cmd.kind is CommandKind.LIST_VIEWS:
            self.snap = s
            return CommandResult(True, f"{len(s.views)} views", {"views": list(s.views)})
        elif cmd.kind is CommandKind.SET_GAINS:
            g = (cmd.args["lambda0"], cmd.args["lambda_inf"], cmd.args["slope"])
            s = dataclasses.replace(s, gains=g, law_params=dict(zip(
                ("lambda0", "lambda_inf", "slope"), g)) if s.law == "proportional" else s.law_params)
        elif cmd.kind in (CommandKind.SET_FEEDFORWARD, CommandKind.SET_PID):
            s = dataclasses.replace(s, law_params={**s.law_params, **cmd.args})
        elif cmd.kind is CommandKind.JOG:
            q = list(s.q_deg)
            q[cmd.args["joint"]] += cmd.args["delta_deg"]
            s = dataclasses.replace(s, q_deg=tuple(q), state=State.HOME, mode="hold")
        s = dataclasses.replace(s, frame_index=s.frame_index + 1, message=f"did {cmd.kind.value}")
        self.snap = s
        return CommandResult(True, f"did {cmd.kind.value}")

    async def run_loop(self, period_s: float = 0.005) -> None:
        """A stand-in control loop: counts iterations and records the longest gap between them."""
        last = time.perf_counter()
        while True:
            await asyncio.sleep(period_s)
            now = time.perf_counter()
            self.max_gap_s = max(self.max_gap_s, now - last)
            last = now
            self.ticks += 1
            self.snap = dataclasses.replace(self.snap, frame_index=self.snap.frame_index + 1)
