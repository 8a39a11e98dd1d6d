"""The Jog screen: move each joint by hand, in steps, with big buttons.

Every tap sends one ``jog`` command (joint, delta_deg); the controller drops the lock and the
mode, moves at its homing speed limit and ends in IDLE, so the gimbal is visibly not holding
(the banner says so in every state but HOLD). **Hold here** locks on the new view.
"""

from __future__ import annotations

from textual import on
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal
from textual.reactive import reactive
from textual.screen import Screen
from textual.widgets import Button, Static

from ..telemetry import Command, CommandKind, State, Telemetry
from .messages import CommandRequested
from .widgets import JOINT_NAMES, TouchButton, fmt

__all__ = ["JogScreen", "JOG_STEPS_DEG"]

JOG_STEPS_DEG = (-5.0, -1.0, 1.0, 5.0)


class JogScreen(Screen):
    """Joint steps of ±1 and ±5 degrees, the joint angles, and what the gimbal is doing."""

    BINDINGS = [Binding("escape", "app.pop_screen", "Back"),
                Binding("left", "jog(0, -1)", show=False), Binding("right", "jog(0, 1)", show=False),
                Binding("up", "jog(1, 1)", show=False), Binding("down", "jog(1, -1)", show=False)]

    telemetry: reactive[Telemetry | None] = reactive(None, always_update=True)
    """The latest snapshot (set by the App at the refresh rate)."""

    def compose(self) -> ComposeResult:
        yield Static("Jog: move a joint by hand", id="jog-title")
        yield Static("", id="jog-banner")
        for j, name in enumerate(JOINT_NAMES):
            with Horizontal(classes="jog-row"):
                yield Static(name, classes="jog-name", id=f"jog-angle-{j}")
                for d in JOG_STEPS_DEG:
                    yield TouchButton(f"{d:+g}°", id=f"jog-{j}-{'m' if d < 0 else 'p'}{abs(d):g}",
                                      name=f"{j}:{d}", classes="jog-step")
        with Horizontal(id="jog-buttons"):
            yield TouchButton("Hold here", id="jog-hold", variant="success")
            yield TouchButton("Home", id="jog-home")
            yield TouchButton("Back", id="jog-back")

    _ready = False

    def on_mount(self) -> None:
        self._ready = True
        self.telemetry = self.app.handle.snapshot()      # type: ignore[attr-defined]

    def watch_telemetry(self, t: Telemetry | None) -> None:
        if t is None or not self._ready:
            return
        banner = self.query_one("#jog-banner", Static)
        if t.state is State.HOLD:
            banner.update("holding; a jog releases the lock")
            banner.set_class(False, "-not-holding")
        else:
            why = "jogging" if t.state is State.HOME else t.state.value
            banner.update(f"NOT HOLDING ({why}): tap Hold here to lock on this view")
            banner.set_class(True, "-not-holding")
        for j, name in enumerate(JOINT_NAMES):
            self.query_one(f"#jog-angle-{j}", Static).update(
                f"{name}\n{fmt(t.q_deg[j], 1, '°', 6)}")

    def action_jog(self, joint: int, direction: int) -> None:
        self.post_message(CommandRequested(Command(CommandKind.JOG, {
            "joint": joint, "delta_deg": float(direction)})))

    @on(Button.Pressed, ".jog-step")
    def _step(self, event: Button.Pressed) -> None:
        joint, delta = (event.button.name or "0:0").split(":")
        self.post_message(CommandRequested(Command(CommandKind.JOG, {
            "joint": int(joint), "delta_deg": float(delta)})))

    @on(Button.Pressed, "#jog-hold")
    def _hold(self) -> None:
        self.post_message(CommandRequested(Command(CommandKind.HOLD)))

    @on(Button.Pressed, "#jog-home")
    def _home(self) -> None:
        self.post_message(CommandRequested(Command(CommandKind.HOME)))

    @on(Button.Pressed, "#jog-back")
    def _back(self) -> None:
        self.app.pop_screen()
