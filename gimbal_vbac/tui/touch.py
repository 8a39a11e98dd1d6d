"""Touch on the Linux console: the touchscreen read with python-evdev, delivered to Textual.

On the console (``TERM=linux``) Textual gets no mouse events (textual issue #1468), so
nothing of a tap would reach the UI. This module reads the touchscreen's event device
directly and posts the app's own :class:`textual.events.MouseDown` / ``MouseMove`` /
``MouseUp` events, as Textual's drivers do (``App.post_message``; the App then turns a
down/up on one widget into a ``Click``, so buttons press as with a mouse).

Layers, each testable alone:

* :class:`ContactTracker` -- pure: the kernel's event stream, ``(type, code, value)`` tuples
  (multitouch protocol B with slots, or single-touch ``ABS_X``/``ABS_Y`` + ``BTN_TOUCH`` as
  resistive panels send), to the primary contact going down, moving and up, in raw units.
* :class:`TouchMapping` -- pure: raw units to screen cells (range from ``ui.touch_range``
  or the device, then ``ui.touch_transform``: axis swap, mirroring, rotation).
* :class:`TouchInput` -- runs on the app's event loop: reads a :class:`TouchSource` (the
  evdev device, or a fake replaying a recorded stream in tests) and posts mouse events,
  or, during the tap-the-corners calibration, hands the raw points to a listener.
* :func:`find_touch_device` -- by ``ui.touch_device`` or by capabilities (absolute
  multitouch position; direct-input devices -- touchscreens, not touchpads -- first).

python-evdev is imported only here and only when a device is opened (Linux only).
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, AsyncIterator, Callable, Iterable, Protocol

from textual import events

from ..config import TouchTransformConfig, UiConfig

if TYPE_CHECKING:
    from textual.app import App

log = logging.getLogger(__name__)

__all__ = ["ContactTracker", "TouchMapping", "TouchInput", "TouchSource", "EvdevSource",
           "find_touch_device", "calibrate", "TouchCalibrationError", "parse_evtest", "touch_wanted",
           "EV_SYN", "EV_KEY", "EV_ABS", "SYN_REPORT", "BTN_TOUCH", "ABS_X", "ABS_Y",
           "ABS_MT_SLOT", "ABS_MT_POSITION_X", "ABS_MT_POSITION_Y", "ABS_MT_TRACKING_ID"]

# linux/input-event-codes.h (the same numbers evdev.ecodes has; kept here so the pure layers
# and the tests need no evdev)
EV_SYN, EV_KEY, EV_ABS = 0x00, 0x01, 0x03
SYN_REPORT, SYN_DROPPED = 0, 3
BTN_TOUCH = 0x14A
ABS_X, ABS_Y = 0x00, 0x01
ABS_MT_SLOT = 0x2F
ABS_MT_POSITION_X, ABS_MT_POSITION_Y = 0x35, 0x36
ABS_MT_TRACKING_ID = 0x39
INPUT_PROP_DIRECT = 0x01

# A contact that moves less than this many cells between down and up is a tap (no drag).
TAP_SLOP_CELLS = 1


@dataclass(frozen=True)
class Contact:
    """One change of the primary contact: ``kind`` down / move / up, raw panel units."""

    kind: str
    x: float
    y: float


class ContactTracker:
    """The primary contact of a touch event stream (kernel input protocol B, or single touch).

    ``feed(type, code, value)`` one event at a time; at each ``SYN_REPORT`` it returns the
    contact changes of that frame (none, or one of down / move / up). The primary contact is
    the first slot touched while nothing was down; other fingers are ignored until it lifts.
    ``SYN_DROPPED`` (the kernel's buffer overflowed) lifts the contact: the state is unknown
    until the next touch.
    """

    def __init__(self, multitouch: bool = True):
        self.multitouch = multitouch
        self._slot = 0
        self._ids: dict[int, int] = {}             # slot -> tracking id (present = down)
        self._pos: dict[int, list[float]] = {}     # slot -> [x, y]
        self._primary: int | None = None
        self._st_down = False                      # single touch: BTN_TOUCH
        self._st_pos = [math.nan, math.nan]
        self._down = False
        self._last = (math.nan, math.nan)

    def feed(self, type_: int, code: int, value: int) -> list[Contact]:
        if type_ == EV_ABS:
            if self.multitouch:
                if code == ABS_MT_SLOT:
                    self._slot = value
                elif code == ABS_MT_TRACKING_ID:
                    if value < 0:
                        self._ids.pop(self._slot, None)
                    else:
                        self._ids[self._slot] = value
                        self._pos.setdefault(self._slot, [math.nan, math.nan])
                elif code in (ABS_MT_POSITION_X, ABS_MT_POSITION_Y):
                    self._pos.setdefault(self._slot, [math.nan, math.nan])[
                        code - ABS_MT_POSITION_X] = float(value)
            elif code in (ABS_X, ABS_Y):
                self._st_pos[code - ABS_X] = float(value)
        elif type_ == EV_KEY and code == BTN_TOUCH and not self.multitouch:
            self._st_down = value != 0
        elif type_ == EV_SYN and code == SYN_DROPPED:
            self._ids.clear()
            self._st_down = False
            return self._frame()
        elif type_ == EV_SYN and code == SYN_REPORT:
            return self._frame()
        return []

    def _frame(self) -> list[Contact]:
        if self.multitouch:
            if self._primary is not None and self._primary not in self._ids:
                self._primary = None
            if self._primary is None and self._ids and not self._down:
                self._primary = min(self._ids)
            down = self._primary is not None
            pos = self._pos.get(self._primary, self._last) if down else self._last
        else:
            down, pos = self._st_down, self._st_pos
        x, y = float(pos[0]), float(pos[1])
        if down and not (math.isfinite(x) and math.isfinite(y)):
            return []                      # touched, position not reported yet
        out: list[Contact] = []
        if down and not self._down:
            out.append(Contact("down", x, y))
        elif down and (x, y) != self._last:
            out.append(Contact("move", x, y))
        elif not down and self._down:
            out.append(Contact("up", *self._last))
        self._down = down
        if down:
            self._last = (x, y)
        return out


class TouchMapping:
    """Raw panel units to screen cells: normalize with the range, then swap, mirror, rotate."""

    def __init__(self, x_range: tuple[float, float], y_range: tuple[float, float],
                 transform: TouchTransformConfig = TouchTransformConfig()):
        self.x_range, self.y_range, self.transform = x_range, y_range, transform

    def to_unit(self, x: float, y: float) -> tuple[float, float]:
        """The point as screen fractions (0..1 left to right, top to bottom), clamped."""
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        u = (x - x0) / (x1 - x0) if x1 != x0 else 0.5
        v = (y - y0) / (y1 - y0) if y1 != y0 else 0.5
        t = self.transform
        if t.swap_xy:
            u, v = v, u
        if t.flip_x:
            u = 1.0 - u
        if t.flip_y:
            v = 1.0 - v
        r = t.rotate_deg % 360
        if r == 90:                      # clockwise: the top-left corner goes to the top-right
            u, v = 1.0 - v, u
        elif r == 180:
            u, v = 1.0 - u, 1.0 - v
        elif r == 270:
            u, v = v, 1.0 - u
        return min(max(u, 0.0), 1.0), min(max(v, 0.0), 1.0)

    def to_cell(self, x: float, y: float, cols: int, rows: int) -> tuple[int, int]:
        u, v = self.to_unit(x, y)
        return min(int(u * cols), cols - 1), min(int(v * rows), rows - 1)


class TouchSource(Protocol):
    """Where the touch events come from: the evdev device, or a fake in tests."""

    name: str
    multitouch: bool
    x_range: tuple[float, float]
    y_range: tuple[float, float]

    def events(self) -> AsyncIterator[tuple[int, int, int]]:
        """(type, code, value) of each input event, as the kernel reports them."""

    def close(self) -> None: ...


class EvdevSource:
    """A touchscreen's /dev/input/event* node through python-evdev (asyncio reader)."""

    def __init__(self, device: Any):
        from evdev import ecodes
        self.device = device
        self.name = f"{device.name} ({device.path})"
        caps = device.capabilities(absinfo=True)
        absinfo = dict(caps.get(ecodes.EV_ABS, []))
        self.multitouch = ecodes.ABS_MT_POSITION_X in absinfo
        ax, ay = ((ecodes.ABS_MT_POSITION_X, ecodes.ABS_MT_POSITION_Y) if self.multitouch
                  else (ecodes.ABS_X, ecodes.ABS_Y))
        self.x_range = (float(absinfo[ax].min), float(absinfo[ax].max))
        self.y_range = (float(absinfo[ay].min), float(absinfo[ay].max))

    async def events(self) -> AsyncIterator[tuple[int, int, int]]:
        async for ev in self.device.async_read_loop():
            yield ev.type, ev.code, ev.value

    def close(self) -> None:
        try:
            self.device.close()
        except OSError:
            pass


def _is_touch(caps: dict, props: Iterable[int]) -> tuple[bool, int]:
    """(a touch device?, preference: 2 direct multitouch, 1 direct or multitouch, 0 other)."""
    absolute = {c if isinstance(c, int) else c[0] for c in caps.get(EV_ABS, [])}
    keys = set(caps.get(EV_KEY, []))
    mt = {ABS_MT_POSITION_X, ABS_MT_POSITION_Y} <= absolute
    st = {ABS_X, ABS_Y} <= absolute and BTN_TOUCH in keys
    direct = INPUT_PROP_DIRECT in set(props)
    return mt or st, int(mt) + int(direct)


def find_touch_device(wanted: str | None = None, *, list_devices: Callable[[], list[str]] | None = None,
                      open_device: Callable[[str], Any] | None = None) -> Any:
    """The touchscreen's evdev ``InputDevice``, or None (with the reason logged).

    ``wanted``: ``ui.touch_device``, a path (opened as is) or part of a device's name;
    None: every event device is looked at, touch devices by capabilities, the best kept.
    PermissionError when the devices cannot be read (the user is not in group ``input``).
    """
    if list_devices is None or open_device is None:
        import evdev
        list_devices = list_devices or evdev.list_devices
        open_device = open_device or evdev.InputDevice
    if wanted and (wanted.startswith("/") or os.path.exists(wanted)):
        return open_device(wanted)
    best, best_score, denied = None, -1, 0
    for path in sorted(list_devices()):
        try:
            dev = open_device(path)
        except PermissionError:
            denied += 1
            continue
        except OSError as exc:
            log.debug("touch: %s: %s", path, exc)
            continue
        touch, score = _is_touch(dev.capabilities(), dev.input_props())
        if wanted and wanted.lower() not in dev.name.lower():
            touch = False
        if touch and score > best_score:
            if best is not None:
                best.close()
            best, best_score = dev, score
        else:
            dev.close()
    if best is None and denied:
        raise PermissionError(f"cannot read {denied} input device(s) in /dev/input (is this "
                              f"user in group 'input'?)")
    return best


def touch_wanted(ui: UiConfig, environ: dict | None = None) -> bool:
    """Whether to read the touchscreen: ui.touch 'on', or 'auto' on the Linux console (where
    the terminal reports no mouse; a terminal emulator or the browser has its own)."""
    env = os.environ if environ is None else environ
    if ui.touch == "off" or env.get("TEXTUAL_DRIVER", "").endswith("WebDriver"):
        return False
    return ui.touch == "on" or env.get("TERM") == "linux"


class TouchInput:
    """Reads a :class:`TouchSource` on the app's event loop and posts mouse events to it.

    ``raw_listener`` (set by the calibration screen): while set, contacts go to it in raw
    units instead of to the app as mouse events. ``contacts`` counts what was delivered.
    """

    def __init__(self, app: "App", source: TouchSource, ui: UiConfig = UiConfig()):
        self.app = app
        self.source = source
        self.mapping = mapping_for(source, ui)
        self.tracker = ContactTracker(source.multitouch)
        self.raw_listener: Callable[[Contact], None] | None = None
        self.contacts = 0
        self._task: asyncio.Task | None = None
        self._cell: tuple[int, int] | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="touch")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
        self.source.close()

    async def _run(self) -> None:
        try:
            async for type_, code, value in self.source.events():
                self.feed(type_, code, value)
        except OSError as exc:       # the device went away (unplugged): the UI keeps running
            log.warning("touch: %s: %s; touch input stopped", self.source.name, exc)
            self.app.call_later(self.app.notify, f"touchscreen lost: {exc}", severity="error")

    def feed(self, type_: int, code: int, value: int) -> None:
        for c in self.tracker.feed(type_, code, value):
            self.contacts += 1
            if self.raw_listener is not None:
                self.raw_listener(c)
            else:
                self._post(c)

    def _post(self, c: Contact) -> None:
        cols, rows = self.app.size
        if cols <= 0 or rows <= 0:
            return
        x, y = self.mapping.to_cell(c.x, c.y, cols, rows)
        prev = self._cell
        if c.kind == "move" and prev == (x, y):
            return                     # within the same cell: nothing for Textual
        cls = {"down": events.MouseDown, "move": events.MouseMove, "up": events.MouseUp}[c.kind]
        dx, dy = (x - prev[0], y - prev[1]) if prev is not None else (0, 0)
        # button 1 held from down to up, as a mouse drag; screen and widget offsets alike:
        # the App resolves the widget under (x, y) itself.
        event = cls(None, x, y, dx, dy, 1, False, False, False, screen_x=x, screen_y=y)
        event.set_sender(self.app)
        self._cell = None if c.kind == "up" else (x, y)
        self.app.post_message(event)


def mapping_for(source: TouchSource, ui: UiConfig) -> TouchMapping:
    r = ui.touch_range
    xr, yr = ((r[0], r[1]), (r[2], r[3])) if r is not None else (source.x_range, source.y_range)
    return TouchMapping(xr, yr, ui.touch_transform)


# --------------------------------------------------------------------------------------------
# Tap-the-corners calibration (pure)
# --------------------------------------------------------------------------------------------


class TouchCalibrationError(ValueError):
    """The four taps do not describe the screen (one line for the operator)."""


def calibrate(taps: list[tuple[float, float]], targets: list[tuple[float, float]],
              device_x: tuple[float, float], device_y: tuple[float, float]
              ) -> tuple[TouchTransformConfig, tuple[float, float, float, float]]:
    """ui.touch_transform and ui.touch_range from raw taps on known targets.

    ``targets``: where each target was drawn, as screen fractions (0..1, the centre of its
    cell); ``taps``: the raw point the panel reported for each. Each screen axis is fitted
    as a line of the one raw axis that moves most along it (deciding the swap); a negative
    slope is a mirror. The range is that line extrapolated to the screen's edges.
    """
    if len(taps) != len(targets) or len(taps) < 3:
        raise TouchCalibrationError(f"expected at least 3 taps, got {len(taps)}")
    span_x = max(abs(device_x[1] - device_x[0]), 1e-9)
    span_y = max(abs(device_y[1] - device_y[0]), 1e-9)

    def fit(f: list[float], raw: list[float]) -> tuple[float, float, float]:
        n = len(f)
        mf, mr = sum(f) / n, sum(raw) / n
        sff = sum((a - mf) ** 2 for a in f)
        if sff <= 0:
            raise TouchCalibrationError("the targets do not span the screen")
        slope = sum((a - mf) * (b - mr) for a, b in zip(f, raw)) / sff
        resid = max(abs(b - (mr + slope * (a - mf))) for a, b in zip(f, raw))
        return mr - slope * mf, slope, resid

    sx = [t[0] for t in targets]
    sy = [t[1] for t in targets]
    rx = [p[0] for p in taps]
    ry = [p[1] for p in taps]
    # which raw axis follows the screen's x: the one whose normalized slope is larger
    direct = abs(fit(sx, rx)[1]) / span_x + abs(fit(sy, ry)[1]) / span_y
    swapped = abs(fit(sx, ry)[1]) / span_y + abs(fit(sy, rx)[1]) / span_x
    swap = swapped > direct
    (a_u, b_u, e_u), span_u = (fit(sx, ry), span_y) if swap else (fit(sx, rx), span_x)
    (a_v, b_v, e_v), span_v = (fit(sy, rx), span_x) if swap else (fit(sy, ry), span_y)
    for name, b, e, span in (("left-right", b_u, e_u, span_u), ("top-bottom", b_v, e_v, span_v)):
        if abs(b) < 0.2 * span:
            raise TouchCalibrationError(f"the taps barely move {name} (the panel reported "
                                   f"{abs(b):.0f} of {span:.0f} units); tap each target")
        if e > 0.1 * abs(b):
            raise TouchCalibrationError(f"the taps do not line up {name} (off by {e:.0f} units); "
                                   f"tap the centre of each target")
    lo_u, hi_u = sorted((a_u, a_u + b_u))
    lo_v, hi_v = sorted((a_v, a_v + b_v))
    transform = TouchTransformConfig(swap_xy=swap, flip_x=b_u < 0, flip_y=b_v < 0, rotate_deg=0)
    # touch_range is in the panel's own axes: raw x's range first
    if swap:
        rng = (lo_v, hi_v, lo_u, hi_u)
    else:
        rng = (lo_u, hi_u, lo_v, hi_v)
    return transform, tuple(round(v, 1) for v in rng)


# --------------------------------------------------------------------------------------------
# Recorded streams
# --------------------------------------------------------------------------------------------


def parse_evtest(text: str) -> list[tuple[float, int, int, int]]:
    """(time_s, type, code, value) of each event line of an ``evtest`` recording::

        Event: time 1700000000.123456, type 3 (EV_ABS), code 53 (ABS_MT_POSITION_X), value 812
        Event: time 1700000000.123456, -------------- SYN_REPORT ------------
    """
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line.startswith("Event: time "):
            continue
        head, _, rest = line[len("Event: time "):].partition(",")
        t = float(head)
        rest = rest.strip()
        if rest.startswith("-"):
            code = SYN_DROPPED if "SYN_DROPPED" in rest else SYN_REPORT
            out.append((t, EV_SYN, code, 0))
            continue
        try:
            parts = dict(p.strip().split(" ", 1) for p in rest.split(","))
            out.append((t, int(parts["type"].split()[0]), int(parts["code"].split()[0]),
                        int(parts["value"])))
        except (KeyError, ValueError) as exc:
            raise ValueError(f"evtest line {n}: expected 'type N (..), code N (..), value N', "
                             f"got {line!r}") from exc
    return out
