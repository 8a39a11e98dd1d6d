"""An on-screen keypad for numbers and view names: every key a 3-row touch target.

``KeypadScreen(title, value)`` is a modal screen that returns the edited text (OK) or None
(Cancel / Esc). Physical keys work too (digits, ``.``, ``-``, ``_``, Backspace, Enter, Esc).
It only edits text: the caller validates it (the config schema, the view-name rule).
"""

from __future__ import annotations

from textual import on
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Grid, Vertical
from textual.reactive import reactive
from textual.screen import ModalScreen
from textual.widgets import Button, Static

from .widgets import TouchButton

__all__ = ["KeypadScreen", "KEYS", "MAX_LENGTH"]

# (label, key id, grid columns): 5 columns x 4 rows
KEYS = (("7", "7", 1), ("8", "8", 1), ("9", "9", 1), ("-", "minus", 1), ("⌫", "back", 1),
        ("4", "4", 1), ("5", "5", 1), ("6", "6", 1), (".", "dot", 1), ("C", "clear", 1),
        ("1", "1", 1), ("2", "2", 1), ("3", "3", 1), ("_", "under", 1), ("Cancel", "cancel", 1),
        ("0", "0", 2), ("OK", "ok", 3))
_CHARS = {"minus": "-", "dot": ".", "under": "_"}
MAX_LENGTH = 32


class KeypadScreen(ModalScreen[str | None]):
    """Edit one value with big keys; dismissed with the text (OK) or None (Cancel)."""

    BINDINGS = [Binding("escape", "cancel", "Cancel", show=False),
                Binding("enter", "ok", "OK", show=False),
                Binding("backspace", "key('back')", show=False)]

    text: reactive[str] = reactive("")
    """The text being edited."""

    def __init__(self, title: str, value: str = "", *, hint: str = "") -> None:
        super().__init__()
        self._title = title
        self._hint = hint
        self.set_reactive(KeypadScreen.text, value)

    def compose(self) -> ComposeResult:
        with Vertical(id="keypad"):
            yield Static(self._title, id="keypad-title")
            yield Static(self.text + "▏", id="keypad-value")
            if self._hint:
                yield Static(self._hint, id="keypad-hint")
            with Grid(id="keypad-keys"):
                for label, key, span in KEYS:
                    b = TouchButton(label, id=f"key-{key}",
                                    variant="success" if key == "ok" else "default")
                    if span > 1:
                        b.styles.column_span = span
                    yield b

    _ready = False

    def on_mount(self) -> None:
        self._ready = True

    def watch_text(self, text: str) -> None:
        if self._ready:
            self.query_one("#keypad-value", Static).update(text + "▏")

    def action_key(self, key: str) -> None:
        if key == "back":
            self.text = self.text[:-1]
        elif key == "clear":
            self.text = ""
        elif key == "ok":
            self.dismiss(self.text)
        elif key == "cancel":
            self.dismiss(None)
        elif len(self.text) < MAX_LENGTH:
            self.text += _CHARS.get(key, key)

    def action_ok(self) -> None:
        self.dismiss(self.text)

    def action_cancel(self) -> None:
        self.dismiss(None)

    def on_key(self, event) -> None:
        ch = event.character
        if ch and (ch.isdigit() or ch in ".-_") and event.key != "enter":
            event.stop()
            self.action_key({v: k for k, v in _CHARS.items()}.get(ch, ch))

    @on(Button.Pressed)
    def _pressed(self, event: Button.Pressed) -> None:
        event.stop()
        self.action_key(event.button.id.removeprefix("key-"))
