"""Widgets of the main screen. Each one renders a Telemetry snapshot given to it from above.

No widget talks to the controller: values come down as reactives set by the screen, and user
actions go up as :class:`~gimbal_vbac.tui.messages.CommandRequested` messages.
"""

from __future__ import annotations

import math

import numpy as np
from rich.color import Color
from rich.segment import Segment
from rich.style import Style
from rich.text import Text
from textual import events
from textual.message import Message
from textual.reactive import reactive
from textual.strip import Strip
from textual.widget import Widget
from textual.widgets import Button

from ..telemetry import State, Telemetry


class TouchButton(Button, can_focus=False):
    """A button for the touchscreen: pressed by touch/click or by its key, never focused (a
    focus ring means nothing without a keyboard, and keys are screen bindings)."""

    # Textual ignores a press while the last one's flash lasts (0.2 s): too long for a
    # stepper tapped repeatedly; 0.08 s still swallows a bouncing double contact.
    ACTIVE_EFFECT_S = 0.08

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.active_effect_duration = self.ACTIVE_EFFECT_S

JOINT_NAMES = ("yaw", "pitch", "roll")
STATE_STYLE = {
    State.IDLE: "bold black on grey70",
    State.ACQUIRE: "bold black on yellow",
    State.HOLD: "bold black on green3",
    State.RECOVER: "bold black on dark_orange",
    State.HOME: "bold black on deep_sky_blue1",
    State.FAULT: "bold white on red3",
}
TRACKED_RGB = (40, 230, 80)     # green: where the features are
DESIRED_RGB = (230, 60, 230)    # magenta: where they should be
TARGET_RGB = (255, 210, 0)      # yellow: the centre mode's target box


def mode_text(t: Telemetry) -> str:
    """One line about the control mode (empty in the hold mode): phase, slew progress and
    failure reason, DCT iterations, the follow mode's axes, a commanded attitude's move."""
    if (t.mode == "hold" or not t.mode) and not t.mode_phase:
        return ""
    parts = [f"mode {t.mode}"]
    if t.mode_phase:
        parts.append(t.mode_phase)
    if t.mode_phase.startswith("attitude") and math.isfinite(t.slew_progress):
        parts.append(f"{100 * t.slew_progress:.0f}%")           # a commanded attitude move
    elif t.mode == "slew":
        if math.isfinite(t.slew_progress):
            parts.append(f"{100 * t.slew_progress:.0f}%")
        if math.isfinite(t.slew_planned_s):
            parts.append(f"plan {t.slew_planned_s:.2f} s")
        if t.mode_phase == "failed" and t.mode_reason:
            parts.append(f"— {t.mode_reason}")
    elif t.mode == "dct":
        parts.append(f"{t.dct_iterations} it" + (" ✓" if t.dct_converged else ""))
        if t.mode_phase == "lost" and t.mode_reason:
            parts.append(f"— {t.mode_reason}")
    return " ".join(parts)


def fmt(x: float, nd: int = 1, unit: str = "", width: int = 0) -> str:
    """A number for display; NaN (unknown) becomes an em dash."""
    s = "—" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"
    s = s.rjust(width)
    return f"{s}{unit}"


class StatusBar(Widget):
    """One line: controller state, loop rate, latency, features and error."""

    telemetry: reactive[Telemetry | None] = reactive(None, always_update=True)
    """The snapshot shown (None before the first one)."""
    connected: reactive[bool] = reactive(True)
    """False when the controller (socket) has gone away: the values shown are stale."""
    starting: reactive[str] = reactive("")
    """Non-empty while the UI waits for the controller to come up: what it waits for."""

    def render(self) -> Text:
        t = self.telemetry
        out = Text(no_wrap=True, overflow="ellipsis")
        if self.starting:
            out.append(" STARTING ", "bold black on grey70")
            out.append(f"  starting… {self.starting}")
            return _join_cropped([out], self.size.width)
        if not self.connected:
            out.append(" NO CONTROLLER ", "bold white on red3")
            out.append("  controller disconnected")
            return out
        if t is None or (t.frame_index < 0 and t.state is not State.FAULT):
            out.append(" WAIT ", "bold black on grey50")
            out.append("  waiting for telemetry")
            return out
        out.append(f" {t.state.value} ", STATE_STYLE.get(t.state, "reverse"))
        wide = self.size.width >= 80
        out.append(f"  {fmt(t.loop_hz)} Hz")
        out.append(f"  lat {fmt(t.latency_ms)}")
        if wide:
            out.append(f"/{fmt(t.latency_p95_ms)} p95")
        out.append(" ms")
        out.append(f"  {t.n_features} feat")
        out.append("  err ")
        out.append(f"{fmt(t.error_px, 2)} px {fmt(t.error_deg, 2)}°", "bold")
        if wide:
            out.append(f"  #{t.frame_index}", "dim")
        return _join_cropped([out], self.size.width)


class JointsPanel(Widget):
    """Joint angles with a bar between their limits, and joint rates."""

    telemetry: reactive[Telemetry | None] = reactive(None, always_update=True)
    """The snapshot shown."""

    def render(self) -> Text:
        t = self.telemetry
        out = Text(no_wrap=True)
        w = self.size.width
        bar_w = max(5, w - 22)
        out.append("joint   deg" + " " * (bar_w + 1) + "  deg/s\n", "dim")
        for i, name in enumerate(JOINT_NAMES):
            if t is None:
                out.append(f"{name:<5}\n")
                continue
            q, lo, hi = t.q_deg[i], t.joint_lower_deg[i], t.joint_upper_deg[i]
            at_limit = t.at_limit[i]
            out.append(f"{name:<5}")
            out.append(fmt(q, 1, "", 7), "bold red" if at_limit else "bold")
            out.append(" ")
            out.append_text(_limit_bar(q, lo, hi, bar_w, at_limit))
            out.append("!" if at_limit else " ", "bold red")
            out.append(fmt(t.q_dot_deg_s[i], 1, "", 7))
            if i < 2:
                out.append("\n")
        return out


def _limit_bar(q: float, lo: float, hi: float, width: int, at_limit: bool) -> Text:
    """├───●────┤ with the marker at q between lo and hi; near a limit it turns yellow/red."""
    inner = width - 2
    bar = Text("├", "dim")
    if not (hi > lo) or not math.isfinite(q):
        bar.append("─" * inner, "dim")
    else:
        frac = min(1.0, max(0.0, (q - lo) / (hi - lo)))
        pos = round(frac * (inner - 1))
        near = min(frac, 1 - frac) < 0.1
        style = "bold red" if at_limit else ("bold yellow" if near else "bold cyan")
        bar.append("─" * pos, "dim")
        bar.append("●", style)
        bar.append("─" * (inner - 1 - pos), "dim")
    bar.append("┤", "dim")
    return bar


class LinkPanel(Widget):
    """Servo link: connection, firmware version, servos on/off, failsafe, round trip."""

    telemetry: reactive[Telemetry | None] = reactive(None, always_update=True)
    """The snapshot shown."""

    def render(self) -> Text:
        t = self.telemetry
        if t is None:
            return Text("")
        ln = t.link
        lines = [Text("link "), Text("servos "), Text("")]
        if ln.connected:
            lines[0].append("● up", "bold green")
            lines[0].append(f"  fw {ln.firmware_version or '?'}")
        else:
            lines[0].append("○ down", "bold red")
        if ln.failsafe:
            lines[0].append("  FAILSAFE", "bold white on red3")
        lines[1].append("ON" if ln.enabled else "OFF", "bold green" if ln.enabled else "bold yellow")
        lines[1].append(f"  rtt {fmt(ln.rtt_ms)} ms")
        if ln.error:
            lines[2].append(ln.error, "red")
        else:
            lines[2].append(f"naks {ln.naks}  crc {ln.crc_errors}", "dim")
        return _join_cropped(lines, self.size.width)


def _join_cropped(lines: list[Text], width: int) -> Text:
    """Lines joined with newlines, each cut to the widget width with an ellipsis."""
    out = Text(no_wrap=True)
    for i, line in enumerate(lines):
        if width > 1 and line.cell_len > width:
            line.truncate(width - 1)
            line.append("…")
        out.append_text(line)
        if i < len(lines) - 1:
            out.append("\n")
    return out


class PointsPlot(Widget):
    """Tracked (●) versus desired (+) feature positions over the processing image.

    The error is magnified (×N in the title) when it would be smaller than a cell, so its
    direction stays visible; positions of the desired points are to scale.
    """

    telemetry: reactive[Telemetry | None] = reactive(None, always_update=True)
    """The snapshot shown."""

    def render(self) -> Text:
        t = self.telemetry
        w, h = self.size.width, self.size.height
        out = Text(no_wrap=True)
        if t is None or t.points_px is None or t.desired_px is None or w < 4 or h < 3 \
                or t.image_size[0] <= 0 or t.image_size[1] <= 0:
            out.append("no features".center(max(w, 1)), "dim")
            return out
        gw, gh = w, h - 1
        iw, ih = t.image_size
        sx, sy = gw / iw, gh / ih
        des = np.asarray(t.desired_px, float).reshape(-1, 2)
        trk = np.asarray(t.points_px, float).reshape(-1, 2)
        n = min(len(des), len(trk))
        des, trk = des[:n], trk[:n]
        err_cells = np.abs((trk - des) * (sx, sy)).max() if n else 0.0
        mag = 1
        for m in (1, 2, 5, 10, 20, 50):
            mag = m
            if err_cells * m >= 1.5:
                break
        shown = des + mag * (trk - des)
        grid = [[" "] * gw for _ in range(gh)]
        styles = [[""] * gw for _ in range(gh)]
        cx, cy = gw // 2, gh // 2
        grid[cy][cx] = "┼"
        styles[cy][cx] = "dim"

        def put(p, ch, style):
            c, r = int(p[0] * sx), int(p[1] * sy)
            if 0 <= c < gw and 0 <= r < gh:
                grid[r][c], styles[r][c] = ch, style

        for p in des:
            put(p, "+", "bold magenta")
        for p in shown:
            put(p, "●", "bold green")
        title = "● tracked + desired" + (f" ×{mag}" if mag > 1 else "")
        out.append(title[:w].ljust(w) + "\n", "dim")
        for r in range(gh):
            for c in range(gw):
                out.append(grid[r][c], styles[r][c] or None)
            if r < gh - 1:
                out.append("\n")
        return out


class PreviewView(Widget):
    """Low-resolution camera preview drawn with half blocks (▀: two pixels per cell), with the
    tracked features (green), their desired positions (magenta) and the centre target box
    (yellow) overlaid. A tap (click) posts :class:`PreviewView.Tapped` with the point in
    processing-image pixels."""

    class Tapped(Message):
        """A tap on the preview; ``x_px``, ``y_px``: processing-image pixels."""

        def __init__(self, x_px: float, y_px: float) -> None:
            super().__init__()
            self.x_px = x_px
            self.y_px = y_px

    telemetry: reactive[Telemetry | None] = reactive(None, always_update=True)
    """The snapshot shown."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._lines: list[Strip] = []
        self._lines_size = (0, 0)
        self._styles: dict[tuple, Style] = {}

    def watch_telemetry(self) -> None:
        self._lines = []      # rebuilt lazily at the current size

    def on_resize(self) -> None:
        self._lines = []

    def cell_to_image_px(self, x: int, y: int) -> tuple[float, float] | None:
        """Processing-image pixel under the cell (x, y) of the widget, or None (off the picture)."""
        t = self.telemetry
        w, h = self.size.width, self.size.height
        if t is None or t.preview is None or t.preview.ndim != 2 or w <= 0 or h <= 0:
            return None
        ih, iw = t.preview.shape
        scale = min(w / iw, 2 * h / ih)
        ow, oh = max(1, int(iw * scale)), max(1, int(ih * scale))
        pad, top = (w - ow) // 2, (h - (oh + 1) // 2) // 2
        cx, cy = x - pad, 2 * (y - top) + 0.5          # a cell is two picture rows
        if not (0 <= cx < ow and 0 <= cy < oh):
            return None
        src_w, src_h = t.image_size if t.image_size[0] > 0 else (iw, ih)
        return ((cx + 0.5) * src_w / ow, cy * src_h / oh)

    class Dragged(Message):
        """A drag across the preview: the box it spans, processing-image pixels."""

        def __init__(self, box_px: tuple[float, float, float, float]) -> None:
            super().__init__()
            self.box_px = box_px

    def on_mouse_down(self, event: events.MouseDown) -> None:
        self._drag_from = (event.x, event.y)
        self._dragged = False
        self.capture_mouse()           # the drag may end outside the preview

    def on_mouse_move(self, event: events.MouseMove) -> None:
        start = getattr(self, "_drag_from", None)
        if start is not None and event.button and (abs(event.x - start[0]) > 1
                                                   or abs(event.y - start[1]) > 1):
            self._dragged = True

    def on_mouse_up(self, event: events.MouseUp) -> None:
        start, self._drag_from = getattr(self, "_drag_from", None), None
        self.release_mouse()
        if start is None or not getattr(self, "_dragged", False):
            return
        w, h = self.size.width, self.size.height
        clamp = lambda x, y: (min(max(x, 0), w - 1), min(max(y, 0), h - 1))  # noqa: E731
        a = self.cell_to_image_px(*clamp(*start))
        b = self.cell_to_image_px(*clamp(event.x, event.y))
        if a is None or b is None:
            return
        box = (min(a[0], b[0]), min(a[1], b[1]), max(a[0], b[0]), max(a[1], b[1]))
        if box[2] > box[0] and box[3] > box[1]:
            self.post_message(self.Dragged(box))

    def on_click(self, event: events.Click) -> None:
        if getattr(self, "_dragged", False):
            self._dragged = False      # the click that ends a drag is not a tap
            return
        p = self.cell_to_image_px(event.x, event.y)
        if p is not None:
            self.post_message(self.Tapped(*p))

    def render_line(self, y: int) -> Strip:
        size = (self.size.width, self.size.height)
        if not self._lines or size != self._lines_size:
            self._lines, self._lines_size = self._build(), size
        return self._lines[y] if y < len(self._lines) else Strip.blank(self.size.width)

    def _style(self, top: tuple, bottom: tuple) -> Style:
        key = (top, bottom)
        s = self._styles.get(key)
        if s is None:
            if len(self._styles) > 4096:
                self._styles.clear()
            s = self._styles[key] = Style(color=Color.from_rgb(*top),
                                          bgcolor=Color.from_rgb(*bottom))
        return s

    def _build(self) -> list[Strip]:
        w, h = self.size.width, self.size.height
        t = self.telemetry
        if w <= 0 or h <= 0:
            return []
        if t is None or t.preview is None or t.preview.ndim != 2 or t.preview.size == 0:
            msg = "no preview"
            blank = [Strip.blank(w) for _ in range(h)]
            blank[h // 2] = Strip([Segment(msg.center(w)[:w], Style(dim=True))])
            return blank
        rgb = render_preview_rgb(t, w, 2 * h)
        ph, pw = rgb.shape[:2]
        pad = (w - pw) // 2
        rows = (ph + 1) // 2
        top = (h - rows) // 2
        lines = [Strip.blank(w) for _ in range(top)]
        for r in range(rows):
            segs = [Segment(" " * pad)] if pad > 0 else []
            top_row = rgb[2 * r]
            bot_row = rgb[2 * r + 1] if 2 * r + 1 < ph else None
            for c in range(pw):
                if bot_row is None:
                    segs.append(Segment("▀", Style(color=Color.from_rgb(*top_row[c]))))
                else:
                    segs.append(Segment("▀", self._style(tuple(top_row[c]), tuple(bot_row[c]))))
            lines.append(Strip(segs).adjust_cell_length(w))
        lines += [Strip.blank(w) for _ in range(h - len(lines))]
        return lines


def render_preview_rgb(t: Telemetry, max_w: int, max_h: int) -> np.ndarray:
    """The preview scaled (nearest neighbour, aspect kept) to fit max_w x max_h pixels, as an
    (h, w, 3) uint8 array with the features overlaid. Pure: the widget only turns it into cells."""
    img = np.asarray(t.preview)
    ih, iw = img.shape
    scale = min(max_w / iw, max_h / ih)
    ow, oh = max(1, int(iw * scale)), max(1, int(ih * scale))
    cols = np.minimum((np.arange(ow) * iw / ow).astype(int), iw - 1)
    rows = np.minimum((np.arange(oh) * ih / oh).astype(int), ih - 1)
    grey = img[rows][:, cols]
    rgb = np.repeat(grey[:, :, None], 3, axis=2).astype(np.uint8)
    src_w, src_h = t.image_size if t.image_size[0] > 0 else (iw, ih)
    for pts, colour in ((t.desired_px, DESIRED_RGB), (t.points_px, TRACKED_RGB)):
        if pts is None:
            continue
        p = np.asarray(pts, float).reshape(-1, 2)
        c = (p[:, 0] * ow / src_w).astype(int)
        r = (p[:, 1] * oh / src_h).astype(int)
        ok = (c >= 0) & (c < ow) & (r >= 0) & (r < oh)
        rgb[r[ok], c[ok]] = colour
    if t.target_box is not None:
        x0, y0, x1, y1 = t.target_box
        c0, c1 = (int(np.clip(v * ow / src_w, 0, ow - 1)) for v in (x0, x1))
        r0, r1 = (int(np.clip(v * oh / src_h, 0, oh - 1)) for v in (y0, y1))
        rgb[r0, c0:c1 + 1] = TARGET_RGB
        rgb[r1, c0:c1 + 1] = TARGET_RGB
        rgb[r0:r1 + 1, c0] = TARGET_RGB
        rgb[r0:r1 + 1, c1] = TARGET_RGB
    return rgb
