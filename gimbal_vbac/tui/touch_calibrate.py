"""One screen of touch calibration: tap the four corners, see the result, save it.

While the targets are shown, touches go to this screen in the panel's raw units (not as
mouse events: the mapping is what is being measured). After the fourth tap the axis swap,
mirroring and range are fitted (:func:`gimbal_vbac.tui.touch.calibrate`), applied at once,
and **Save** writes ``ui.touch_transform`` and ``ui.touch_range`` into the config file.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from textual import on, work
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal
from textual.screen import Screen
from textual.widgets import Button, Static

from ..config import ConfigError, TouchTransformConfig, UiConfig
from .config_edit import save_section
from .touch import TouchCalibrationError, Contact, TouchMapping, calibrate
from .widgets import TouchButton

if TYPE_CHECKING:
    from .app import GimbalApp

__all__ = ["TouchCalibrationScreen", "CORNERS"]

CORNERS = ("top-left", "top-right", "bottom-right", "bottom-left")
# Targets sit this many cells in from the edges (a finger at the very edge of a resistive
# panel reads poorly).
INSET_CELLS = 2


class TouchCalibrationScreen(Screen):
    """Tap the + in each corner; the fitted mapping is applied, Save writes it to the config."""

    BINDINGS = [Binding("escape", "back", "Back", show=False)]

    def __init__(self) -> None:
        super().__init__()
        self.taps: list[tuple[float, float]] = []
        self.result: tuple[TouchTransformConfig, tuple[float, ...]] | None = None

    @property
    def gimbal_app(self) -> "GimbalApp":
        return self.app  # type: ignore[return-value]

    @property
    def status_text(self) -> str:
        return str(self.query_one("#cal-text", Static).render())

    def compose(self) -> ComposeResult:
        yield Static("+", id="cal-target")
        yield Static("", id="cal-text")
        with Horizontal(id="cal-buttons"):
            yield TouchButton("Save", id="cal-save", variant="success")
            yield TouchButton("Retry", id="cal-retry")
            yield TouchButton("Back", id="cal-back")

    def on_mount(self) -> None:
        self.start()

    def start(self) -> None:
        self.taps, self.result = [], None
        touch = self.gimbal_app.touch
        self.query_one("#cal-buttons").display = touch is None
        if touch is None:
            self.query_one("#cal-target").display = False
            self.query_one("#cal-save").display = False
            self.query_one("#cal-retry").display = False
            self._say(f"No touchscreen is read: {self.gimbal_app.touch_status}. Back: Esc.")
            return
        touch.raw_listener = self._contact
        self._place()

    def target_cells(self) -> list[tuple[int, int]]:
        w, h = self.size.width, self.size.height
        i = INSET_CELLS
        return [(i, i - 1), (w - 1 - i, i - 1), (w - 1 - i, h - i), (i, h - i)]

    def _place(self) -> None:
        n = len(self.taps)
        x, y = self.target_cells()[n]
        target = self.query_one("#cal-target", Static)
        target.display = True
        target.styles.offset = (x, y)
        self._say(f"Touch calibration: tap the + in the {CORNERS[n]} corner ({n + 1} of 4).")

    def _say(self, text: str, error: bool = False) -> None:
        w = self.query_one("#cal-text", Static)
        w.update(text)
        w.set_class(error, "-error")

    def _contact(self, c: Contact) -> None:
        if c.kind != "up":               # the point where the finger lifted: settled
            return
        self.taps.append((c.x, c.y))
        if len(self.taps) < len(CORNERS):
            self._place()
            return
        self._finish()

    def _finish(self) -> None:
        touch = self.gimbal_app.touch
        touch.raw_listener = None
        self.query_one("#cal-target").display = False
        self.query_one("#cal-buttons").display = True
        w, h = self.size.width, self.size.height
        targets = [((x + 0.5) / w, (y + 0.5) / h) for x, y in self.target_cells()]
        try:
            transform, rng = calibrate(self.taps, targets, touch.source.x_range,
                                       touch.source.y_range)
        except TouchCalibrationError as exc:
            self._say(f"Calibration failed: {exc}. Retry?", True)
            self.query_one("#cal-save").display = False
            return
        self.result = (transform, rng)
        touch.mapping = TouchMapping((rng[0], rng[1]), (rng[2], rng[3]), transform)
        self.gimbal_app.touch_ui = UiConfig(**{**vars(self.gimbal_app.touch_ui),
                                               "touch_transform": transform, "touch_range": rng})
        self.query_one("#cal-save").display = bool(self.gimbal_app.config_path)
        self._say(f"Applied: swap_xy {transform.swap_xy}, flip_x {transform.flip_x}, flip_y "
                  f"{transform.flip_y}, range x {rng[0]:g}..{rng[1]:g} y {rng[2]:g}..{rng[3]:g}. "
                  + ("Save writes it to the config." if self.gimbal_app.config_path
                     else "No config file: not saved."))

    @on(Button.Pressed, "#cal-retry")
    def _retry(self) -> None:
        self.start()

    @on(Button.Pressed, "#cal-back")
    def action_back(self) -> None:
        touch = self.gimbal_app.touch
        if touch is not None:
            touch.raw_listener = None
        self.app.pop_screen()

    @on(Button.Pressed, "#cal-save")
    def _save(self) -> None:
        if self.result is not None:
            self._write(*self.result)

    @work(thread=True, group="config", exclusive=True)
    def _write(self, transform: TouchTransformConfig, rng: tuple[float, ...]) -> None:
        path = self.gimbal_app.config_path
        try:
            save_section(path, vars(transform), ("ui", "touch_transform"))
            save_section(path, {"touch_range": list(rng)}, ("ui",))
        except (ConfigError, OSError) as exc:
            text = "\n".join(exc.errors) if isinstance(exc, ConfigError) else \
                f"cannot write {path}: {exc.strerror or exc}"
            self.app.call_from_thread(self._say, text, True)
            return
        self.app.call_from_thread(self._say, f"saved to {path} (ui.touch_transform, "
                                             f"ui.touch_range)")
