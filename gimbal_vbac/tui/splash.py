"""The UI's first frame, drawn before anything heavy is imported (docs/ui.md).

A "starting…" screen written straight to the terminal with two escape sequences; the
Textual UI replaces it with its own STARTING status line, then the live screen. Only ``os``
and ``sys`` here, so it costs nothing to show it first.
"""

import os
import sys

SPLASH = "gimbal-vbac: starting… (the UI attaches when the controller is up)"


def splash(stream=None) -> bool:
    """Clear the terminal and show one status line, as the UI's STARTING state looks."""
    stream = sys.__stderr__ if stream is None else stream
    try:
        if not stream.isatty():
            return False
        cols, rows = os.get_terminal_size(stream.fileno())
    except (OSError, ValueError, AttributeError):
        return False
    text = SPLASH[:max(0, cols - 12)]
    # alternate screen (as Textual's), clear, home; reverse-video badge as the status bar
    stream.write("\x1b[?1049h\x1b[2J\x1b[H\x1b[30;47m STARTING \x1b[0m  " + text
                 + f"\x1b[{max(1, rows // 2)};1H" + text.center(cols)[:cols])
    stream.flush()
    return True


