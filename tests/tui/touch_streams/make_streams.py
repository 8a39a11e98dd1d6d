"""Writes the touch event streams of this folder in `evtest`'s output format.

Not recorded from hardware (none here): synthesized in the order and shape the two kinds
of panel drivers emit, so the replay tests exercise the same parsing and state machine a
recording would. Run `python tests/tui/touch_streams/make_streams.py` to regenerate.

* ``ads7846_*.evtest`` -- a resistive 3.5" panel (ads7846 / XPT2046, single touch):
  ABS_X / ABS_Y 0..4095 plus ABS_PRESSURE and BTN_TOUCH, several noisy samples per touch;
  mounted swapped and mirrored (panel x runs down the screen, panel y right to left), as
  the common 480x320 hats are with the display's rotate=90.
* ``ft5x06_*.evtest`` -- a capacitive panel (edt-ft5x06, multitouch protocol B): slots,
  tracking ids, ABS_MT_POSITION_X / Y 0..479 x 0..319, BTN_TOUCH, in screen orientation.

Each stream has a `# tap NAME COL ROW` / `# drag ...` comment before its events: the screen
cell (at 60x20) it aims at.
"""

from __future__ import annotations

import random
from pathlib import Path

HERE = Path(__file__).resolve().parent
COLS, ROWS = 60, 20
NAMES = {0: "EV_SYN", 1: "EV_KEY", 3: "EV_ABS"}
CODES = {(3, 0): "ABS_X", (3, 1): "ABS_Y", (3, 24): "ABS_PRESSURE", (1, 330): "BTN_TOUCH",
         (3, 47): "ABS_MT_SLOT", (3, 53): "ABS_MT_POSITION_X", (3, 54): "ABS_MT_POSITION_Y",
         (3, 57): "ABS_MT_TRACKING_ID"}


class Writer:
    def __init__(self, t0: float = 1765990000.0):
        self.t = t0
        self.lines: list[str] = []

    def ev(self, type_: int, code: int, value: int) -> None:
        self.lines.append(f"Event: time {self.t:.6f}, type {type_} ({NAMES[type_]}), code "
                          f"{code} ({CODES[(type_, code)]}), value {value}")

    def syn(self, dt: float = 0.008) -> None:
        self.lines.append(f"Event: time {self.t:.6f}, -------------- SYN_REPORT ------------")
        self.t += dt

    def comment(self, text: str) -> None:
        self.lines.append(f"# {text}")


def cell_centre(col: float, row: float) -> tuple[float, float]:
    return (col + 0.5) / COLS, (row + 0.5) / ROWS


def ads_raw(u: float, v: float) -> tuple[int, int]:
    """Screen fractions -> ads7846 raw: panel x runs top to bottom, panel y right to left
    (swap_xy, then flip_x), over 200..3900 of 0..4095 (the usable span of such panels)."""
    lo, hi = 200, 3900
    x = lo + v * (hi - lo)
    y = lo + (1.0 - u) * (hi - lo)
    return round(x), round(y)


def ads_touch(w: Writer, rng: random.Random, path: list[tuple[float, float]]) -> None:
    for i, (col, row) in enumerate(path):
        x, y = ads_raw(*cell_centre(col, row))
        x += rng.randint(-6, 6)
        y += rng.randint(-6, 6)
        if i == 0:
            w.ev(1, 330, 1)
        w.ev(3, 0, x)
        w.ev(3, 1, y)
        w.ev(3, 24, 200 + rng.randint(0, 40))
        w.syn(0.010)
    w.ev(3, 24, 0)
    w.ev(1, 330, 0)
    w.syn(0.15)


def ft_touch(w: Writer, path: list[tuple[float, float]], tracking_id: int) -> None:
    for i, (col, row) in enumerate(path):
        u, v = cell_centre(col, row)
        x, y = round(u * 479), round(v * 319)
        if i == 0:
            w.ev(3, 47, 0)
            w.ev(3, 57, tracking_id)
            w.ev(1, 330, 1)
        w.ev(3, 53, x)
        w.ev(3, 54, y)
        w.syn(0.012)
    w.ev(3, 57, -1)
    w.ev(1, 330, 0)
    w.syn(0.2)


# The main screen's six buttons at 60x20 (row 17-19, 10 columns each): a tap on each centre.
MAIN_BUTTONS = {"hold": 5, "reacquire": 15, "home": 25, "mode": 35, "stop": 45, "menu": 55}


def main() -> None:
    rng = random.Random(18)
    for name, col in MAIN_BUTTONS.items():
        w = Writer()
        w.comment(f"tap {name} {col} 18")
        ads_touch(w, rng, [(col, 18)] * 4)
        (HERE / f"ads7846_tap_{name}.evtest").write_text("\n".join(w.lines) + "\n")
        w = Writer()
        w.comment(f"tap {name} {col} 18")
        ft_touch(w, [(col, 18)] * 2, tracking_id=100 + col)
        (HERE / f"ft5x06_tap_{name}.evtest").write_text("\n".join(w.lines) + "\n")
    # a drag on the preview (columns 31-59, rows 1-16 at 60x20) from (38, 5) to (50, 12)
    w = Writer()
    w.comment("drag preview 38 5 50 12")
    steps = [(38 + i * 12 / 8, 5 + i * 7 / 8) for i in range(9)]
    ft_touch(w, steps, tracking_id=7)
    (HERE / "ft5x06_drag_preview.evtest").write_text("\n".join(w.lines) + "\n")
    w = Writer()
    w.comment("drag preview 38 5 50 12")
    ads_touch(w, rng, steps)
    (HERE / "ads7846_drag_preview.evtest").write_text("\n".join(w.lines) + "\n")
    # two fingers: the second lands while the first is down and must not move the pointer
    w = Writer()
    w.comment("tap hold 5 18 with a second finger at 45 18")
    u, v = cell_centre(5, 18)
    w.ev(3, 47, 0); w.ev(3, 57, 41); w.ev(1, 330, 1)
    w.ev(3, 53, round(u * 479)); w.ev(3, 54, round(v * 319)); w.syn()
    u2, v2 = cell_centre(45, 18)
    w.ev(3, 47, 1); w.ev(3, 57, 42)
    w.ev(3, 53, round(u2 * 479)); w.ev(3, 54, round(v2 * 319)); w.syn()
    w.ev(3, 47, 1); w.ev(3, 57, -1); w.syn()
    w.ev(3, 47, 0); w.ev(3, 57, -1); w.ev(1, 330, 0); w.syn()
    (HERE / "ft5x06_two_fingers.evtest").write_text("\n".join(w.lines) + "\n")


if __name__ == "__main__":
    main()
