"""Screens: main (status, joints, link, preview/plot, buttons), gains settings, log, stop confirm."""

from __future__ import annotations

import asyncio
import math
import os
from collections import deque
from typing import TYPE_CHECKING

from textual import on, work
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Grid, Horizontal, Vertical
from textual.reactive import reactive
from textual.screen import ModalScreen, Screen
from textual.widgets import Button, Label, RichLog, Sparkline, Static

from ..service.commands import RequestError, validate_command
from ..telemetry import Command, CommandKind, State, Telemetry
from ..vocabulary import MODES
from .keypad import KeypadScreen
from .messages import CommandRequested
from .widgets import (JointsPanel, LinkPanel, PointsPlot, PreviewView, StatusBar,
                      TouchButton, mode_text)

if TYPE_CHECKING:
    from .app import GimbalApp

# States in which the first button releases the lock instead of taking one.
LOCKED_STATES = (State.HOLD, State.ACQUIRE, State.RECOVER)
ERROR_HISTORY = 120       # points in the error sparkline (one per new snapshot shown)
# A tap on the preview selects this box around it as the centre target (capture pixels).
TAP_BOX_PX = 80


class MainScreen(Screen):
    """Everything at a glance, and the four big buttons."""

    HORIZONTAL_BREAKPOINTS = [(0, "-narrow"), (90, "-wide")]
    BINDINGS = [
        Binding("h", "hold_release", "Hold/Release", show=False),
        Binding("r", "reacquire", "Re-acquire", show=False),
        Binding("o", "home", "Home", show=False),
        Binding("s", "stop", "Stop", show=False),
        Binding("m", "next_mode", "Mode", show=False),
        Binding("v", "views", "Views"),
        Binding("t", "select_cluster", "Target", show=False),
        Binding("e", "servos", "Servos"),
        Binding("p", "toggle_view", "Plot"),
        Binding("g", "app.settings", "Gains"),
        Binding("j", "app.jog", "Jog"),
        Binding("l", "app.show_log", "Log"),
        Binding("u", "app.menu", "Menu"),
        Binding("q", "app.quit", "Quit"),
    ]

    telemetry: reactive[Telemetry | None] = reactive(None, always_update=True)
    """Latest snapshot, set by the App at the refresh rate; pushed down to the widgets."""
    connected: reactive[bool] = reactive(True)
    """Whether the controller is reachable (False: socket closed; values are stale)."""
    notice: reactive[str] = reactive("")
    """Feedback on the last command (set by the App when its result arrives)."""
    show_plot: reactive[bool] = reactive(False)
    """Narrow layout only: show the points plot instead of the camera preview."""

    def __init__(self) -> None:
        super().__init__()
        self._errors: deque[float] = deque(maxlen=ERROR_HISTORY)
        self._last_frame = None
        self._mounted = False     # watchers may fire before compose; on_mount catches up
        self._texts: dict[str, str] = {}

    # typed access to the widgets
    @property
    def status(self) -> StatusBar:
        return self.query_one("#status", StatusBar)

    @property
    def hold_button(self) -> Button:
        return self.query_one("#hold", Button)

    def compose(self) -> ComposeResult:
        yield StatusBar(id="status")
        with Horizontal(id="body"):
            with Vertical(id="left"):
                yield JointsPanel(id="joints")
                yield LinkPanel(id="link")
                with Horizontal(id="err-row"):
                    yield Label("err", id="err-label")
                    yield Sparkline([], id="err-spark")
                yield Static("", id="mode-info")
                yield Static("", id="message")
                yield Static("", id="notice")
                yield Static("", id="stages")
            with Horizontal(id="right"):
                yield PreviewView(id="preview")
                yield PointsPlot(id="plot")
        with Horizontal(id="actions"):
            yield TouchButton("Hold", id="hold", variant="success")
            yield TouchButton("Re-acquire", id="reacquire", variant="primary")
            yield TouchButton("Home", id="home")
            yield TouchButton("Mode", id="mode")
            yield TouchButton("Stop", id="stop", variant="error")
            yield TouchButton("Menu", id="menu")

    def on_mount(self) -> None:
        self._mounted = True
        self.watch_show_plot(self.show_plot)
        self.watch_connected(self.connected)
        self.watch_starting(self.starting)
        self.watch_notice(self.notice)
        self.watch_telemetry(self.telemetry)

    def watch_telemetry(self, t: Telemetry | None) -> None:
        if t is None or not self._mounted:
            return
        for widget in (self.status, self.query_one(JointsPanel), self.query_one(LinkPanel),
                       self.query_one(PreviewView), self.query_one(PointsPlot)):
            widget.telemetry = t
        if t.frame_index != self._last_frame and t.frame_index >= 0:
            self._last_frame = t.frame_index
            self._errors.append(t.error_px if math.isfinite(t.error_px) else 0.0)
            self.query_one("#err-spark", Sparkline).data = list(self._errors)
        self._set_text("#err-label", f"err {t.error_px:.1f}px" if math.isfinite(t.error_px)
                       else "err —")
        self._set_text("#mode-info", mode_text(t) or f"mode {t.mode or 'hold'}"
                       + (f"  law {t.law}" if t.law else ""))
        self._set_text("#message", t.message)
        self._set_text("#stages", _stages_text(t.stage_ms))
        locked = t.state in LOCKED_STATES
        label, variant = ("Release", "warning") if locked else ("Hold", "success")
        if str(self.hold_button.label) != label:      # a label change costs a layout pass
            self.hold_button.label = label
            self.hold_button.variant = variant

    def _set_text(self, selector: str, text: str) -> None:
        """Update a Static only when its text changes (each update re-lays out the screen)."""
        if self._texts.get(selector) != text:
            self._texts[selector] = text
            self.query_one(selector, Static).update(text)

    starting: reactive[str] = reactive("")
    """Non-empty while waiting for the controller to come up (what the status line says)."""

    def watch_connected(self, connected: bool) -> None:
        if self._mounted:
            self.status.connected = connected

    def watch_starting(self, text: str) -> None:
        if self._mounted:
            self.status.starting = text

    def watch_notice(self, text: str) -> None:
        if self._mounted:
            self._set_text("#notice", text)

    def watch_show_plot(self, show_plot: bool) -> None:
        self.set_class(show_plot, "-show-plot")
        self.set_class(not show_plot, "-show-preview")

    # -- actions: every one only posts a command upward ---------------------------------------
    def _request(self, kind: CommandKind) -> None:
        self.post_message(CommandRequested(Command(kind)))

    def action_hold_release(self) -> None:
        t = self.telemetry
        locked = t is not None and t.state in LOCKED_STATES
        self._request(CommandKind.RELEASE if locked else CommandKind.HOLD)

    def action_reacquire(self) -> None:
        self._request(CommandKind.REACQUIRE)

    def action_home(self) -> None:
        self._request(CommandKind.HOME)

    def action_servos(self) -> None:
        t = self.telemetry
        on_now = t is not None and t.link.enabled
        self._request(CommandKind.DISABLE if on_now else CommandKind.ENABLE)

    def action_stop(self) -> None:
        def confirmed(yes: bool | None) -> None:
            if yes:
                self._request(CommandKind.STOP)
        self.app.push_screen(ConfirmStopScreen(), confirmed)

    def action_toggle_view(self) -> None:
        self.show_plot = not self.show_plot

    def action_next_mode(self) -> None:
        """Cycle hold -> centre -> slew -> dct (set_mode; the controller keeps the setpoint)."""
        t = self.telemetry
        cur = t.mode if t is not None and t.mode in MODES else "hold"
        nxt = MODES[(MODES.index(cur) + 1) % len(MODES)]
        self.post_message(CommandRequested(Command(CommandKind.SET_MODE, {"mode": nxt})))

    def action_select_cluster(self) -> None:
        """Centre on the whole feature cluster (select_target without a box)."""
        self.post_message(CommandRequested(Command(CommandKind.SELECT_TARGET)))

    def action_views(self) -> None:
        self.app.push_screen(ViewsScreen())

    @on(PreviewView.Dragged)
    def _dragged(self, event: PreviewView.Dragged) -> None:
        """A drag on the preview: the box it spans is the target (select_target switches to
        the centre mode by itself)."""
        t = self.telemetry
        if t is None:
            return
        self.post_message(CommandRequested(box_target_command(t, event.box_px)))

    @on(Button.Pressed, "#menu")
    def _menu(self) -> None:
        self.app.action_menu()

    @on(PreviewView.Tapped)
    def _tapped(self, event: PreviewView.Tapped) -> None:
        """Tap on the preview in the centre mode: the box around it is the target."""
        t = self.telemetry
        if t is None or t.mode != "centre":
            self.notice = "tap: switch to the centre mode first (m)"
            return
        self.post_message(CommandRequested(tap_target_command(t, event.x_px, event.y_px)))

    @on(Button.Pressed, "#mode")
    def _mode(self) -> None:
        self.action_next_mode()

    @on(Button.Pressed, "#hold")
    def _hold(self) -> None:
        self.action_hold_release()

    @on(Button.Pressed, "#reacquire")
    def _reacquire(self) -> None:
        self.action_reacquire()

    @on(Button.Pressed, "#home")
    def _home(self) -> None:
        self.action_home()

    @on(Button.Pressed, "#stop")
    def _stop(self) -> None:
        self.action_stop()


def tap_target_command(t: Telemetry, x_px: float, y_px: float) -> Command:
    """select_target with a TAP_BOX_PX box (capture px) around a tap at processing px (x, y)."""
    iw, ih = t.image_size if t.image_size[0] > 0 else (1, 1)
    cw, ch = t.capture_size if t.capture_size[0] > 0 else (iw, ih)
    cx, cy = x_px * cw / iw, y_px * ch / ih
    h = TAP_BOX_PX / 2
    box = [round(max(0.0, cx - h), 1), round(max(0.0, cy - h), 1),
           round(min(float(cw), cx + h), 1), round(min(float(ch), cy + h), 1)]
    return Command(CommandKind.SELECT_TARGET, {"rect_px": box})


def box_target_command(t: Telemetry, box_px: tuple[float, float, float, float]) -> Command:
    """select_target with a box given in processing px, converted to capture px."""
    iw, ih = t.image_size if t.image_size[0] > 0 else (1, 1)
    cw, ch = t.capture_size if t.capture_size[0] > 0 else (iw, ih)
    kx, ky = cw / iw, ch / ih
    x0, y0, x1, y1 = box_px
    box = [round(max(0.0, x0 * kx), 1), round(max(0.0, y0 * ky), 1),
           round(min(float(cw), x1 * kx), 1), round(min(float(ch), y1 * ky), 1)]
    return Command(CommandKind.SELECT_TARGET, {"rect_px": box})


def _stages_text(stage_ms: dict[str, float]) -> str:
    """Per-stage times, two to a line: 'grab      0.4  track     0.9'."""
    cells = [f"{k[:8]:<8}{v:5.1f}" for k, v in stage_ms.items() if math.isfinite(v)]
    rows = ["  ".join(cells[i:i + 2]) for i in range(0, len(cells), 2)]
    return "\n".join(["stage ms", *rows]) if rows else ""


class ConfirmStopScreen(ModalScreen[bool]):
    """Stopping ends the controller process: ask once, with big buttons."""

    BINDINGS = [Binding("y", "answer(True)", "Stop"), Binding("n,escape", "answer(False)", "Cancel")]

    def compose(self) -> ComposeResult:
        with Vertical(id="confirm"):
            yield Static("Stop the controller?\nThe servos hold; the process exits.",
                         id="confirm-text")
            with Horizontal(id="confirm-buttons"):
                yield TouchButton("Stop", id="confirm-yes", variant="error")
                yield TouchButton("Cancel", id="confirm-no")

    def action_answer(self, yes: bool) -> None:
        self.dismiss(yes)

    @on(Button.Pressed)
    def _pressed(self, event: Button.Pressed) -> None:
        self.dismiss(event.button.id == "confirm-yes")


class MenuScreen(Screen):
    """Every action the footer's keys reach, as big buttons (no keyboard needed)."""

    BINDINGS = [Binding("escape,u", "app.pop_screen", "Back", show=False)]
    ITEMS = (("Views", "views", "primary"), ("Jog", "jog", "primary"), ("Gains", "gains", "primary"),
             ("Servos on/off", "servos", "default"), ("Preview/Plot", "plot", "default"),
             ("Log", "log", "default"), ("Touch setup", "touch", "default"),
             ("Servo calib.", "calibrate", "default"),
             ("Quit UI", "quit", "error"), ("Back", "back", "default"))

    def compose(self) -> ComposeResult:
        yield Static("Menu", id="menu-title")
        with Grid(id="menu-grid"):
            for label, key, variant in self.ITEMS:
                yield TouchButton(label, id=f"menu-{key}", variant=variant)

    @on(Button.Pressed)
    def _pressed(self, event: Button.Pressed) -> None:
        key = (event.button.id or "").removeprefix("menu-")
        app = self.app
        main = app.main_screen        # type: ignore[attr-defined]
        app.pop_screen()
        if key == "views":
            app.push_screen(ViewsScreen())
        elif key == "jog":
            app.action_jog()
        elif key == "gains":
            app.action_settings()
        elif key == "servos":
            main.action_servos()
        elif key == "plot":
            main.action_toggle_view()
        elif key == "log":
            app.action_show_log()
        elif key == "touch":
            app.action_calibrate_touch()
        elif key == "calibrate":
            app.action_calibrate_servos()
        elif key == "quit":
            app.exit()


class LogScreen(Screen):
    """Events: state changes, controller messages, commands and their results, log records;
    and where the controller's own log goes while the UI owns the terminal."""

    BINDINGS = [Binding("escape,l", "app.pop_screen", "Back")]

    @property
    def log_view(self) -> RichLog:
        return self.query_one(RichLog)

    def compose(self) -> ComposeResult:
        where = getattr(self.app, "log_where", "")
        yield Static(f"controller log: {where}" if where else "controller log: this process",
                     id="log-where")
        yield RichLog(id="log", wrap=True, markup=False, max_lines=2000)
        with Horizontal(id="log-buttons"):
            yield TouchButton("▲", id="log-up")
            yield TouchButton("▼", id="log-down")
            yield TouchButton("Back", id="log-back")

    TAIL_LINES = 200          # of the controller's log file, when it writes one
    TAIL_PERIOD_S = 1.0

    def on_mount(self) -> None:
        for line in self.gimbal_events():
            self.log_view.write(line)
        where = getattr(self.app, "log_where", "")
        self._tail_path = where if where.startswith("/") and os.path.isfile(where) else None
        self._tail_pos = 0
        if self._tail_path is not None:
            self._tail(first=True)
            self.set_interval(self.TAIL_PERIOD_S, self._tail)

    def _tail(self, first: bool = False) -> None:
        """Show the controller's log file's new lines (its last TAIL_LINES at first)."""
        try:
            with open(self._tail_path, "rb") as f:
                size = f.seek(0, os.SEEK_END)
                if size < self._tail_pos:         # rotated or truncated
                    self._tail_pos = 0
                start = max(0, size - 64 * 1024) if first else self._tail_pos
                f.seek(start)
                data = f.read(size - start)
                self._tail_pos = size
        except OSError:
            return
        lines = data.decode("utf-8", "replace").splitlines()
        if first:
            lines = lines[-self.TAIL_LINES:]
        for line in lines:
            self.log_view.write("log  " + line)

    def gimbal_events(self):
        return list(getattr(self.app, "events", ()))

    @on(Button.Pressed, "#log-up")
    def _up(self) -> None:
        self.log_view.scroll_page_up(animate=False)

    @on(Button.Pressed, "#log-down")
    def _down(self) -> None:
        self.log_view.scroll_page_down(animate=False)

    @on(Button.Pressed, "#log-back")
    def _back(self) -> None:
        self.app.pop_screen()


def propose_view_name(existing) -> str:
    """The next free ``view-N`` (N from 1): a name the operator can keep or edit."""
    taken = set(existing)
    n = 1
    while f"view-{n}" in taken:
        n += 1
    return f"view-{n}"


class ViewsScreen(Screen):
    """Saved views: save the current one (name proposed, editable on the keypad), select one
    with a tap, go to (slew) or delete it. Every target is 3 rows tall."""

    BINDINGS = [Binding("escape", "app.pop_screen", "Back"),
                Binding("enter", "goto", "Go to", show=False),
                Binding("delete", "delete", "Delete", show=False)]
    PAGE = 6                            # view buttons per page (3 columns x 2 rows)

    selected_name: reactive[str | None] = reactive(None)
    """The view the next Go to / Delete acts on."""
    name: reactive[str] = reactive("")
    """The name the next Save uses (proposed, edited on the keypad)."""

    def __init__(self) -> None:
        super().__init__()
        self._names: list[str] = []
        self._page = 0
        self._name_edited = False

    @property
    def gimbal_app(self) -> "GimbalApp":
        return self.app  # type: ignore[return-value]

    @property
    def status_text(self) -> str:
        return str(self.query_one("#views-status", Static).render())

    @property
    def names(self) -> list[str]:
        return list(self._names)

    def compose(self) -> ComposeResult:
        yield Static("Saved views", id="views-title")
        with Horizontal(id="views-save-row"):
            yield TouchButton("", id="view-name")
            yield TouchButton("Save here", id="view-save", variant="success")
        yield Grid(id="views-grid")
        yield Static("", id="views-status")
        with Horizontal(id="views-buttons"):
            yield TouchButton("Go to", id="view-goto", variant="primary")
            yield TouchButton("Delete", id="view-delete", variant="error")
            yield TouchButton("◀", id="views-prev")
            yield TouchButton("▶", id="views-next")
            yield TouchButton("Back", id="views-back")

    _ready = False

    def on_mount(self) -> None:
        self._ready = True
        snap = self.gimbal_app.handle.snapshot()
        self.set_names(list(snap.views))
        self.watch_name(self.name)
        self._draw_page()
        self._run(Command(CommandKind.LIST_VIEWS))

    def watch_name(self, name: str) -> None:
        if self._ready:
            self.query_one("#view-name", Button).label = f"name: {name} ✎"

    def watch_selected_name(self, name: str | None) -> None:
        if self._ready:
            self._draw_page()

    def set_names(self, names: list[str]) -> None:
        if names != self._names:
            self._names = list(names)
            if self.selected_name not in self._names:
                self.selected_name = self._names[0] if self._names else None
            self._page = min(self._page, max(0, (len(names) - 1) // self.PAGE))
            if self._ready:
                self._draw_page()
        if not self._name_edited or not self.name:
            self.name = propose_view_name(self._names)

    def _draw_page(self) -> None:
        self.run_worker(self._redraw(), group="views-draw")

    async def _redraw(self) -> None:
        """Replace the page's view buttons (one redraw at a time: removal and mounting are
        asynchronous, two interleaved ones would leave stale buttons)."""
        lock = self.__dict__.setdefault("_draw_lock", asyncio.Lock())
        async with lock:
            grid = self.query_one("#views-grid", Grid)
            await grid.remove_children()
            shown = self._names[self._page * self.PAGE:(self._page + 1) * self.PAGE]
            await grid.mount_all(
                [TouchButton(n, name=n, classes="view-item",
                             variant="warning" if n == self.selected_name else "default")
                 for n in shown] or [Static("no saved views yet", classes="views-empty")])

    def set_status(self, text: str, error: bool = False) -> None:
        w = self.query_one("#views-status", Static)
        w.update(text)
        w.set_class(error, "-error")

    def selected(self) -> str | None:
        return self.selected_name

    @work(group="views", exclusive=True)
    async def _run(self, cmd: Command) -> None:
        res = await self.gimbal_app.execute(cmd)
        if res.data and isinstance(res.data.get("views"), list):
            self.set_names([str(v) for v in res.data["views"]])
        else:
            self.set_names(list(self.gimbal_app.handle.snapshot().views))
        if cmd.kind is not CommandKind.LIST_VIEWS or not res.ok:
            self.set_status(res.message if res.ok else f"refused: {res.message}", not res.ok)
        if res.ok and cmd.kind is CommandKind.SAVE_VIEW:
            self._name_edited = False
            self.name = propose_view_name(self._names)
        if res.ok and cmd.kind is CommandKind.GOTO_VIEW:
            self.app.pop_screen()          # watch the slew on the main screen

    @on(Button.Pressed, ".view-item")
    def _pick(self, event: Button.Pressed) -> None:
        self.selected_name = event.button.name

    @on(Button.Pressed, "#view-name")
    def _edit_name(self) -> None:
        def done(text: str | None) -> None:
            if text is not None:
                self._name_edited = True
                self.name = text
        self.app.push_screen(KeypadScreen("View name", self.name,
                                          hint="A-Z a-z 0-9 _ . - (edit the number)"), done)

    @on(Button.Pressed, "#view-save")
    def action_save(self) -> None:
        try:
            args = validate_command(CommandKind.SAVE_VIEW, {"name": self.name.strip()})
        except RequestError as exc:
            self.set_status(f"name: {exc.message}", True)
            return
        self._run(Command(CommandKind.SAVE_VIEW, args))

    @on(Button.Pressed, "#view-goto")
    def action_goto(self) -> None:
        name = self.selected()
        if name is None:
            self.set_status("no view selected", True)
            return
        self._run(Command(CommandKind.GOTO_VIEW, {"name": name}))

    @on(Button.Pressed, "#view-delete")
    def action_delete(self) -> None:
        name = self.selected()
        if name is None:
            self.set_status("no view selected", True)
            return
        self._run(Command(CommandKind.DELETE_VIEW, {"name": name}))

    @on(Button.Pressed, "#views-prev")
    def _prev(self) -> None:
        if self._page > 0:
            self._page -= 1
            self._draw_page()

    @on(Button.Pressed, "#views-next")
    def _next(self) -> None:
        if (self._page + 1) * self.PAGE < len(self._names):
            self._page += 1
            self._draw_page()

    @on(Button.Pressed, "#views-back")
    def _back(self) -> None:
        self.app.pop_screen()
