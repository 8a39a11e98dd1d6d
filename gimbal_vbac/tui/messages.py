"""Messages the UI's screens post upward; the App turns them into controller commands."""

from __future__ import annotations

from textual.message import Message

from ..telemetry import Command


class CommandRequested(Message):
    """The operator asked for a command (button, key or settings screen)."""

    def __init__(self, command: Command) -> None:
        super().__init__()
        self.command = command
