"""The touchscreen UI application: renders controller snapshots, sends operator commands.

The App holds a :class:`~gimbal_vbac.telemetry.ControllerHandle` — the controller itself (in
process) or a :class:`~gimbal_vbac.service.socket_client.ReconnectingClient` (out of process);
both have ``snapshot()`` and ``async command()``. A timer reads ``snapshot()`` at
``refresh_hz`` (at most 10 Hz) and hands it down to the screens; nothing is rendered per
telemetry message, so the controller's frame rate never drives the UI's work.

Touch on the Linux console: a :class:`~gimbal_vbac.tui.touch.TouchInput` (given as
``touch_source``) posts the app's own mouse events, so every button works by touch.
"""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path

from textual.app import App
from textual.binding import Binding

from ..config import UiConfig
from ..telemetry import Command, CommandResult, ControllerHandle, State, Telemetry
from .gains import GainsScreen
from .jog import JogScreen
from .messages import CommandRequested
from .screens import LogScreen, MainScreen, MenuScreen, ViewsScreen
from .touch import TouchInput, TouchSource
from .touch_calibrate import TouchCalibrationScreen

MAX_REFRESH_HZ = 10.0
MAX_EVENTS = 1000


class GimbalApp(App[int]):
    """gimbal-vbac operator UI. ``run()`` returns 0 (the UI never decides the controller's fate).

    ``starting``: the status line's text until the handle is connected the first time (the
    UI draws at once, before the controller is up). ``log_where``: where the controller logs
    (shown in the Log screen). ``touch_source``: a touchscreen to read (None: none);
    ``touch_status`` says why there is none.
    """

    CSS_PATH = "app.tcss"
    TITLE = "gimbal-vbac"
    ENABLE_COMMAND_PALETTE = False
    BINDINGS = [Binding("c", "calibrate_servos", "Calibrate")]

    def __init__(self, handle: ControllerHandle, *, config_path: str | Path | None = None,
                 refresh_hz: float = MAX_REFRESH_HZ, starting: str = "", log_where: str = "",
                 touch_source: TouchSource | None = None, touch_ui: UiConfig = UiConfig(),
                 touch_status: str = "not configured"):
        super().__init__()
        self.handle = handle
        self.config_path = str(config_path) if config_path else None
        self.refresh_hz = min(float(refresh_hz), MAX_REFRESH_HZ)
        self.events: deque[str] = deque(maxlen=MAX_EVENTS)
        self.starting = starting
        self.log_where = log_where
        self.touch_ui = touch_ui
        self.touch_status = touch_status if touch_source is None else f"{touch_source.name}"
        self._touch_source = touch_source
        self.touch: TouchInput | None = None
        self._main = MainScreen()
        self._last: Telemetry | None = None
        self._last_connected = True

    @property
    def main_screen(self) -> MainScreen:
        return self._main

    def get_default_screen(self) -> MainScreen:
        return self._main

    def on_mount(self) -> None:
        self._main.starting = self.starting
        if self._touch_source is not None:
            self.touch = TouchInput(self, self._touch_source, self.touch_ui)
            self.touch.start()
            self.add_event(f"touch: reading {self._touch_source.name}")
        self.call_after_refresh(self.poll)      # once the main screen's widgets exist
        self.set_interval(1.0 / self.refresh_hz, self.poll)

    async def on_unmount(self) -> None:
        if self.touch is not None:
            await self.touch.stop()

    def set_handle(self, handle: ControllerHandle, config_path: str | None = None) -> None:
        """The controller is up: show it (replaces the 'starting…' placeholder)."""
        self.handle = handle
        if config_path and not self.config_path:
            self.config_path = config_path
        self.starting = ""
        self._main.starting = ""
        self.poll(force=True)

    # -- telemetry in ---------------------------------------------------------------------------
    def poll(self, force: bool = False) -> None:
        """Read the latest snapshot and hand it to the screens if anything changed."""
        snap = self.handle.snapshot()
        connected = bool(getattr(self.handle, "connected", True))
        if not force and snap is self._last and connected == self._last_connected:
            return
        if not self.starting:
            self._note_changes(snap, connected)
        self._last, self._last_connected = snap, connected
        self._main.connected = connected or bool(self.starting)
        if not self.starting:            # a placeholder has no values worth drawing
            self._main.telemetry = snap
        if isinstance(self.screen, JogScreen):
            self.screen.telemetry = snap

    def _note_changes(self, t: Telemetry, connected: bool) -> None:
        old = self._last
        if connected != self._last_connected:
            self.add_event("controller " + ("reconnected" if connected else "disconnected"), t)
        if t.frame_index < 0 and t.state is not State.FAULT:   # (no frame yet: a camera
            return                                             # missing at start is FAULT)
        if old is None or old.state != t.state or (old.frame_index < 0 and t.frame_index >= 0
                                                   and old.state is not State.FAULT):
            prev = "" if old is None or old.frame_index < 0 else f"{old.state.value} -> "
            self.add_event(f"state {prev}{t.state.value}", t)
        if t.message and (old is None or old.message != t.message):
            self.add_event(t.message, t)
        if old is not None and old.link.connected != t.link.connected:
            self.add_event("servo link " + ("up" if t.link.connected else
                                            f"down: {t.link.error or 'no reason given'}"), t)
        if old is not None and t.link.failsafe and not old.link.failsafe:
            self.add_event("firmware failsafe latched", t)

    def add_event(self, text: str, t: Telemetry | None = None) -> None:
        """Append one line to the log (stamped with the controller's clock when known)."""
        stamp = f"{t.t_s:9.2f} " if t is not None and math.isfinite(t.t_s) and t.frame_index >= 0 \
            else " " * 10
        line = stamp + text
        self.events.append(line)
        if isinstance(self.screen, LogScreen):
            self.screen.log_view.write(line)

    # -- commands out ---------------------------------------------------------------------------
    async def execute(self, cmd: Command) -> CommandResult:
        """Send one command to the controller, log it, show the result, refresh at once."""
        what = cmd.kind.value + (f" {cmd.args}" if cmd.args else "")
        self.add_event(f"> {what}", self._last)
        if self.starting:
            res = CommandResult(False, f"the controller is not up yet ({self.starting})")
        else:
            try:
                res = await self.handle.command(cmd)
            except Exception as exc:  # a controller bug must not take the UI down
                res = CommandResult(False, f"{type(exc).__name__}: {exc}")
        verdict = "ok" if res.ok else "refused"
        text = f"{cmd.kind.value}: {verdict}" + (f" ({res.message})" if res.message else "")
        self.add_event(f"< {text}", self._last)
        self._main.notice = text
        self.poll(force=True)
        return res

    def on_command_requested(self, message: CommandRequested) -> None:
        self.run_worker(self.execute(message.command), group="commands")

    # -- navigation -----------------------------------------------------------------------------
    def action_settings(self) -> None:
        self.push_screen(GainsScreen(self.handle.snapshot()))

    def action_show_log(self) -> None:
        self.push_screen(LogScreen())

    def action_menu(self) -> None:
        self.push_screen(MenuScreen())

    def action_jog(self) -> None:
        self.push_screen(JogScreen())

    def action_views(self) -> None:
        self.push_screen(ViewsScreen())

    def action_calibrate_touch(self) -> None:
        self.push_screen(TouchCalibrationScreen())

    def action_calibrate_servos(self) -> None:
        """The servo calibration screen (tui/calibrate_servos.py), on the config's serial port:
        it opens the link itself, so the controller must have let go of it."""
        if not self.config_path:
            self._main.notice = "calibrate: no config file (start the UI with --config)"
            return
        from ..config import ConfigError, load_config
        from .calibrate_servos import CalibrateServosScreen, ServoBench
        try:
            cfg = load_config(self.config_path)
        except ConfigError as exc:
            self._main.notice = f"calibrate: {exc.errors[0]}"
            return
        self.push_screen(CalibrateServosScreen(ServoBench(cfg), self.config_path))
