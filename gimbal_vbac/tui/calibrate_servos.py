"""``gimbal-vbac calibrate-servos``: find each servo's pulse range, centre and direction by hand,
on the touchscreen (docs/ui.md, "Calibrating the servos").

- :class:`ServoBench`: the servos through the firmware, directly on the serial link (the
  controller must not hold the port: ``run`` opens it exclusively, and the bench says so):
  raw pulses in us (a working calibration spanning the firmware's whole range, centred where
  each servo is, so nothing jumps), a slow test sweep, and at the end SET_CALIBRATION and
  SAVE_CALIBRATION with the values found;
- :class:`CalibrateServosScreen`: big buttons and steppers (60x20 cells): the servo, jog in
  1 / 10 / 50 us, mark min / centre / max, flip the direction, sweep, save (the ``servos``
  section of the config, written atomically with the rest of the file kept, then the
  firmware's calibration and EEPROM);
- :class:`CalibrateServosApp` for the command; the operator UI reaches the same screen
  (``c``, :meth:`gimbal_vbac.tui.app.GimbalApp.action_calibrate_servos`).

Pulses in us, firmware ticks of 0.5 us (PROTOCOL.md §3).
"""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Optional

from textual import on, work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal
from textual.reactive import reactive
from textual.screen import Screen
from textual.widgets import Button, Footer, Static

from ..config import Config, ConfigError, ServoConfig
from ..link import protocol as P
from ..link.ports import LinkError
from ..link.serial_link import SerialLink, frame_period_ms
from ..link.units import calibration_from_config
from .servo_config_edit import save_servos, servos_candidate

__all__ = ["ServoBench", "CalibrateServosScreen", "CalibrateServosApp", "JOG_STEPS_US",
           "SWEEP_SPEED_US_S"]

JOG_STEPS_US = (-50, -10, -1, 1, 10, 50)
SWEEP_SPEED_US_S = 300.0        # the test sweep: 600 -> 2400 us in 6 s, slow enough to watch
SWEEP_SETTLE_S = 0.3            # wait at each end of the sweep
NAMES = ("yaw", "pitch", "roll")


class ServoBench:
    """The three servos as raw pulses (us), through a SerialLink of its own."""

    def __init__(self, cfg: Config, link: Optional[SerialLink] = None):
        self.cfg = cfg
        self.link = link if link is not None else SerialLink(cfg.serial, cfg.servos)
        self.caps = P.DEFAULT_CAPS
        self.pulses_us = [float(s.center_pulse_us) for s in cfg.servos]
        # the calibration in force in the firmware, per servo: (centre ticks, direction)
        self._in_force: list[tuple[int, int]] = [(round(2 * p), 1) for p in self.pulses_us]
        self.connected = False

    @property
    def pulse_range_us(self) -> tuple[float, float]:
        return self.caps.min_ticks / P.TICKS_PER_US, self.caps.max_ticks / P.TICKS_PER_US

    async def connect(self) -> None:
        """Up, failsafe cleared, a working calibration (the whole range, direction +1,
        centred where each servo is), enabled, holding every servo where it is."""
        hello = await self.link.connect()
        self.caps = hello.caps
        status = await self.link.get_status()
        if status.failsafe:
            await self.link.clear_failsafe()
        self.pulses_us = [float(p) for p in status.pulses_us]
        for i, (p, s) in enumerate(zip(self.pulses_us, self.cfg.servos)):
            centre = min(max(round(P.TICKS_PER_US * p), self.caps.min_ticks + 1),
                         self.caps.max_ticks - 1)
            speed = min(calibration_from_config(s).max_speed_ticks_s, self.caps.max_speed_ticks_s)
            await self.link.set_calibration(i, P.ServoCalibration(
                self.caps.min_ticks, self.caps.max_ticks, centre, 1, speed))
            self._in_force[i] = (centre, 1)
        await self.link.enable()
        self._send()
        self.connected = True

    def _send(self, max_step_ticks: Optional[int] = None) -> None:
        offsets = [d * (round(P.TICKS_PER_US * p) - c)
                   for p, (c, d) in zip(self.pulses_us, self._in_force)]
        if not self.link.send_offsets(offsets, max_step_ticks):
            raise LinkError("servo link down")

    def jog_to(self, servo: int, pulse_us: float) -> float:
        """Move one servo to a pulse (clamped to the firmware's range); the pulse sent."""
        lo, hi = self.pulse_range_us
        p = min(max(round(2 * pulse_us) / 2, lo), hi)
        self.pulses_us[servo] = p
        self._send()
        return p

    async def sweep(self, servo: int, lo_us: float, hi_us: float, end_us: float,
                    speed_us_s: float = SWEEP_SPEED_US_S) -> None:
        """lo -> hi -> end at ``speed_us_s`` (the firmware's max_step), waiting at each."""
        period_s = frame_period_ms(self.cfg.serial.servos_frame_hz) / 1000.0
        step = max(1, round(speed_us_s * P.TICKS_PER_US * period_s))
        for target in (lo_us, hi_us, end_us):
            distance = abs(target - self.pulses_us[servo])
            self.pulses_us[servo] = target
            self._send(step)
            await asyncio.sleep(distance / speed_us_s + SWEEP_SETTLE_S)

    async def apply_and_save(self, servos: tuple[ServoConfig, ...]) -> None:
        """SET_CALIBRATION of each servo from its config, then SAVE_CALIBRATION (EEPROM);
        the jogs go on through the new calibration."""
        for i, s in enumerate(servos):
            cal = calibration_from_config(s)
            problems = cal.problems() + self.caps.problems(cal)
            if problems:
                raise LinkError(f"servos[{i}]: {'; '.join(problems)}")
        for i, s in enumerate(servos):
            cal = calibration_from_config(s)
            await self.link.set_calibration(i, cal)
            self._in_force[i] = (cal.centre_ticks, cal.direction)
        await self.link.save_calibration()
        self._send()

    async def close(self) -> None:
        self.connected = False
        await self.link.close()


class BigButton(Button, can_focus=False):
    """A button for the touchscreen: pressed by touch or by its key, never focused. No press
    flash: Textual ignores taps during its 0.2 s flash, and a stepper must count every tap."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.active_effect_duration = 0.0


@dataclasses.dataclass
class Marks:
    """What the operator marked for one servo (us, +1/-1)."""

    min_us: float
    centre_us: float
    max_us: float
    direction: int

    @classmethod
    def of(cls, s: ServoConfig) -> "Marks":
        return cls(s.min_pulse_us, s.center_pulse_us, s.max_pulse_us, s.direction)

    def values(self) -> dict:
        return {"min_pulse_us": self.min_us, "center_pulse_us": self.centre_us,
                "max_pulse_us": self.max_us, "direction": self.direction}


class CalibrateServosScreen(Screen):
    """Jog, mark, sweep, save: one servo at a time."""

    DEFAULT_CSS = """
    CalibrateServosScreen { layout: vertical; }
    CalibrateServosScreen #cal-title { height: 1; background: $panel; }
    CalibrateServosScreen #cal-readout { height: 2; padding: 0 1; }
    CalibrateServosScreen #cal-status { height: 2; color: $accent; padding: 0 1; }
    CalibrateServosScreen #cal-status.-error { color: $error; }
    CalibrateServosScreen .cal-row { height: 3; }
    CalibrateServosScreen .cal-row BigButton { width: 1fr; min-width: 6; height: 3; }
    CalibrateServosScreen BigButton.-selected { background: $success; }
    """
    BINDINGS = [
        Binding("1", "select(0)", "Yaw", show=False),
        Binding("2", "select(1)", "Pitch", show=False),
        Binding("3", "select(2)", "Roll", show=False),
        Binding("left", "jog(-1)", "-1 us", show=False),
        Binding("right", "jog(1)", "+1 us", show=False),
        Binding("down", "jog(-10)", "-10 us", show=False),
        Binding("up", "jog(10)", "+10 us", show=False),
        Binding("n", "mark('min')", "Min"),
        Binding("c", "mark('centre')", "Centre"),
        Binding("x", "mark('max')", "Max"),
        Binding("d", "flip", "Dir"),
        Binding("w", "sweep", "Sweep"),
        Binding("ctrl+s", "save", "Save"),
        Binding("escape", "back", "Back"),
    ]

    selected: reactive[int] = reactive(0)
    """The servo being calibrated (0 yaw, 1 pitch, 2 roll)."""

    def __init__(self, bench: ServoBench, config_path: Optional[str], *,
                 standalone: bool = False) -> None:
        """``standalone``: Back ends the app (calibrate-servos) instead of returning to the
        screen below (the operator UI)."""
        super().__init__()
        self.bench = bench
        self.config_path = config_path
        self.standalone = standalone
        self.marks = [Marks.of(s) for s in bench.cfg.servos]
        self._mounted = False

    # -- typed access ---------------------------------------------------------------------
    @property
    def status_text(self) -> str:
        return str(self.query_one("#cal-status", Static).render())

    @property
    def readout_text(self) -> str:
        return str(self.query_one("#cal-readout", Static).render())

    def compose(self) -> ComposeResult:
        yield Static("", id="cal-title")
        with Horizontal(classes="cal-row"):
            for i, name in enumerate(NAMES):
                yield BigButton(name.capitalize(), id=f"servo-{i}")
        yield Static("", id="cal-readout")
        with Horizontal(classes="cal-row"):
            for d in JOG_STEPS_US:
                yield BigButton(f"{d:+d}", id=f"jog{'m' if d < 0 else 'p'}{abs(d)}")
        with Horizontal(classes="cal-row"):
            yield BigButton("Min", id="mark-min")
            yield BigButton("Centre", id="mark-centre")
            yield BigButton("Max", id="mark-max")
            yield BigButton("Dir", id="flip")
        with Horizontal(classes="cal-row"):
            yield BigButton("Sweep", id="sweep", variant="primary")
            yield BigButton("Save", id="save", variant="success")
            yield BigButton("Back", id="back")
        yield Static("connecting…", id="cal-status")
        yield Footer()

    def on_mount(self) -> None:
        self._mounted = True
        self._refresh()
        if not self.bench.connected:
            self._connect()

    @work(group="servo-link", exclusive=True)
    async def _connect(self) -> None:
        try:
            await self.bench.connect()
        except LinkError as exc:
            self.set_status(f"servo link: {exc} (is the controller running? it holds the "
                            f"port: stop it first)", True)
            return
        self.set_status("jog each servo to its limits and centre, mark them, then Save")
        self._refresh()

    def set_status(self, text: str, error: bool = False) -> None:
        w = self.query_one("#cal-status", Static)
        w.update(text)
        w.set_class(error, "-error")

    def _refresh(self) -> None:
        if not self._mounted:
            return
        i = self.selected
        m = self.marks[i]
        s = self.bench.cfg.servos[i]
        self.query_one("#cal-title", Static).update(
            f" servos[{i}] {NAMES[i]} ({s.name})  "
            f"{'link up' if self.bench.connected else 'no link'}")
        self.query_one("#cal-readout", Static).update(
            f"pulse {self.bench.pulses_us[i]:7.1f} us   direction {m.direction:+d}\n"
            f"min {m.min_us:g}  centre {m.centre_us:g}  max {m.max_us:g} us")
        for k in range(3):
            self.query_one(f"#servo-{k}", BigButton).set_class(k == i, "-selected")

    def watch_selected(self, _: int) -> None:
        self._refresh()

    # -- actions --------------------------------------------------------------------------
    def action_select(self, servo: int) -> None:
        self.selected = servo

    def action_jog(self, delta_us: float) -> None:
        if not self.bench.connected:
            self.set_status("no servo link", True)
            return
        i = self.selected
        try:
            p = self.bench.jog_to(i, self.bench.pulses_us[i] + delta_us)
        except LinkError as exc:
            self.set_status(f"servo link: {exc}", True)
            return
        self.set_status(f"{NAMES[i]} at {p:g} us")
        self._refresh()

    def action_mark(self, which: str) -> None:
        i = self.selected
        p = self.bench.pulses_us[i]
        setattr(self.marks[i], {"min": "min_us", "centre": "centre_us", "max": "max_us"}[which],
                p)
        self.set_status(f"{NAMES[i]}: {which} = {p:g} us")
        self._refresh()

    def action_flip(self) -> None:
        m = self.marks[self.selected]
        m.direction = -m.direction
        self.set_status(f"{NAMES[self.selected]}: direction {m.direction:+d} (a positive joint "
                        f"angle {'lengthens' if m.direction > 0 else 'shortens'} the pulse)")
        self._refresh()

    def action_sweep(self) -> None:
        if not self.bench.connected:
            self.set_status("no servo link", True)
            return
        self._sweep(self.selected)

    @work(group="servo-link", exclusive=True)
    async def _sweep(self, i: int) -> None:
        m = self.marks[i]
        self.set_status(f"{NAMES[i]}: sweeping {m.min_us:g} -> {m.max_us:g} -> {m.centre_us:g} us")
        try:
            await self.bench.sweep(i, m.min_us, m.max_us, m.centre_us)
        except LinkError as exc:
            self.set_status(f"servo link: {exc}", True)
            return
        self.set_status(f"{NAMES[i]}: sweep done, at the centre {m.centre_us:g} us")
        self._refresh()

    def action_save(self) -> None:
        if not self.config_path:
            self.set_status("no config file to save to", True)
            return
        self._save()

    @work(thread=True, group="config", exclusive=True)
    def _save(self) -> None:
        """Validate against the whole file, write it, then the firmware's calibration."""
        edits = {i: m.values() for i, m in enumerate(self.marks)}
        try:
            _, cfg = servos_candidate(self.config_path, edits)
        except ConfigError as exc:
            self.app.call_from_thread(self.set_status, exc.errors[0], True)
            return
        try:
            save_servos(self.config_path, edits)
        except (ConfigError, OSError) as exc:
            msg = exc.errors[0] if isinstance(exc, ConfigError) else \
                f"cannot write {self.config_path}: {exc.strerror or exc}"
            self.app.call_from_thread(self.set_status, msg, True)
            return
        self.app.call_from_thread(self._send_calibration, cfg.servos)

    @work(group="servo-link", exclusive=True)
    async def _send_calibration(self, servos: tuple[ServoConfig, ...]) -> None:
        self.bench.cfg = dataclasses.replace(self.bench.cfg, servos=servos)
        if not self.bench.connected:
            self.set_status(f"saved to {self.config_path}; no servo link: the firmware gets "
                            f"it at the next connect", True)
            return
        try:
            await self.bench.apply_and_save(servos)
        except LinkError as exc:
            self.set_status(f"saved to {self.config_path}; firmware: {exc}", True)
            return
        self.set_status(f"saved to {self.config_path} and to the firmware's EEPROM")

    def action_back(self) -> None:
        self._close_and_leave()

    @work(group="servo-link", exclusive=True)
    async def _close_and_leave(self) -> None:
        """The link is closed (the firmware's failsafe holds the servos), then back."""
        await self.bench.close()
        if self.standalone:
            self.app.exit(0)
        else:
            self.app.pop_screen()

    # -- buttons --------------------------------------------------------------------------
    @on(Button.Pressed)
    def _pressed(self, event: Button.Pressed) -> None:
        bid = event.button.id or ""
        if bid.startswith("servo-"):
            self.action_select(int(bid[-1]))
        elif bid.startswith("jog"):
            self.action_jog((-1 if bid[3] == "m" else 1) * int(bid[4:]))
        elif bid.startswith("mark-"):
            self.action_mark(bid[5:])
        elif bid == "flip":
            self.action_flip()
        elif bid == "sweep":
            self.action_sweep()
        elif bid == "save":
            self.action_save()
        elif bid == "back":
            self.action_back()


class CalibrateServosApp(App[int]):
    """``gimbal-vbac calibrate-servos``: the screen alone."""

    TITLE = "gimbal-vbac calibrate-servos"
    ENABLE_COMMAND_PALETTE = False

    def __init__(self, bench: ServoBench, config_path: Optional[str]):
        super().__init__()
        self.bench = bench
        self.config_path = config_path

    def on_mount(self) -> None:
        self.push_screen(CalibrateServosScreen(self.bench, self.config_path, standalone=True))

    async def on_unmount(self) -> None:
        if self.bench.connected:
            await self.bench.close()
