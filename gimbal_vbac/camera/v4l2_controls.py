"""V4L2 camera controls (exposure, gain, power-line filter) through the kernel's ioctls.

Why ioctls and not OpenCV or linuxpy: OpenCV's ``CAP_PROP_*`` pass through only some controls,
cannot say whether a control exists or what its range is, and cannot leave one alone once its
backend has touched it; linuxpy would do this well but is a new dependency (and one more
thing to build on the board) for four controls and three ioctls. The ioctls used here are a
stable kernel ABI with fixed structs (``linux/videodev2.h``): VIDIOC_QUERYCTRL,
VIDIOC_G_CTRL, VIDIOC_S_CTRL. Everything below takes an ``ioctl`` callable (default
``fcntl.ioctl``), so tests drive it with a fake device (tests/camera/test_v4l2_controls.py).

V4L2 allows a second open of a capture node for controls while OpenCV streams from it.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import struct
from dataclasses import dataclass
from typing import Any, Callable

from ..config import CameraConfig

__all__ = ["ControlInfo", "V4L2Controls", "apply_camera_controls", "device_path",
           "CID_EXPOSURE_AUTO", "CID_EXPOSURE_ABSOLUTE", "CID_EXPOSURE_AUTO_PRIORITY",
           "CID_GAIN", "CID_POWER_LINE_FREQUENCY", "VIDIOC_QUERYCTRL", "VIDIOC_G_CTRL",
           "VIDIOC_S_CTRL", "EXPOSURE_MODES", "POWER_LINE_MENU", "EXPOSURE_UNIT_US"]

log = logging.getLogger(__name__)


def _iowr(nr: int, size: int) -> int:
    """_IOWR('V', nr, size) of asm-generic/ioctl.h: direction read|write (3) << 30."""
    return (3 << 30) | (size << 16) | (ord("V") << 8) | nr


# struct v4l2_control { __u32 id; __s32 value; }
_CONTROL = struct.Struct("=Ii")
# struct v4l2_queryctrl { __u32 id, type; __u8 name[32]; __s32 minimum, maximum, step,
#                         default_value; __u32 flags; __u32 reserved[2]; }
_QUERYCTRL = struct.Struct("=II32siiiiI8x")
VIDIOC_QUERYCTRL = _iowr(36, _QUERYCTRL.size)   # 0xC0445624
VIDIOC_G_CTRL = _iowr(27, _CONTROL.size)        # 0xC008561B
VIDIOC_S_CTRL = _iowr(28, _CONTROL.size)        # 0xC008561C

# Control ids (linux/v4l2-controls.h)
_CID_USER_BASE = 0x00980900
_CID_CAMERA_BASE = 0x009A0900
CID_GAIN = _CID_USER_BASE + 19
CID_POWER_LINE_FREQUENCY = _CID_USER_BASE + 24
CID_EXPOSURE_AUTO = _CID_CAMERA_BASE + 1
CID_EXPOSURE_ABSOLUTE = _CID_CAMERA_BASE + 2
CID_EXPOSURE_AUTO_PRIORITY = _CID_CAMERA_BASE + 3

# V4L2_CID_EXPOSURE_AUTO menu (enum v4l2_exposure_auto_type); camera.auto_exposure names
EXPOSURE_MODES = {"auto": 0, "manual": 1, "shutter_priority": 2, "aperture_priority": 3}
# V4L2_CID_POWER_LINE_FREQUENCY menu; camera.power_line_hz values
POWER_LINE_MENU = {0: 0, 50: 1, 60: 2}
# V4L2_CID_EXPOSURE_ABSOLUTE counts 100 us units
EXPOSURE_UNIT_US = 100.0

FLAG_DISABLED = 0x0001
FLAG_READ_ONLY = 0x0004
FLAG_INACTIVE = 0x0010

Ioctl = Callable[[int, int, Any], Any]


@dataclass(frozen=True)
class ControlInfo:
    """What VIDIOC_QUERYCTRL says of one control."""

    cid: int
    name: str
    minimum: int
    maximum: int
    step: int
    default: int
    flags: int

    @property
    def writable(self) -> bool:
        return not self.flags & (FLAG_DISABLED | FLAG_READ_ONLY)

    def nearest(self, value: float) -> int:
        """``value`` clamped to the range and rounded to the control's step."""
        v = min(max(value, self.minimum), self.maximum)
        step = max(1, self.step)
        return int(self.minimum + round((v - self.minimum) / step) * step)


def device_path(device: Any) -> str:
    """camera.device as a node path ('0' and 0 are /dev/video0)."""
    if isinstance(device, int) or str(device).strip().isdigit():
        return f"/dev/video{int(device)}"
    return str(device)


class V4L2Controls:
    """The controls of one V4L2 node; ``close()`` when done. OSError when it cannot be opened."""

    def __init__(self, path: str, *, ioctl: Ioctl = fcntl.ioctl,
                 opener: Callable[[str], int] | None = None,
                 closer: Callable[[int], None] = os.close):
        self.path = path
        self._ioctl = ioctl
        self._close = closer
        self.fd = (opener or (lambda p: os.open(p, os.O_RDWR | os.O_NONBLOCK)))(path)

    def close(self) -> None:
        if self.fd is not None:
            self._close(self.fd)
            self.fd = None

    def query(self, cid: int) -> ControlInfo | None:
        """The control's description, or None when the driver does not have it (EINVAL)."""
        buf = bytearray(_QUERYCTRL.pack(cid, 0, b"", 0, 0, 0, 0, 0))
        try:
            self._ioctl(self.fd, VIDIOC_QUERYCTRL, buf)
        except OSError as exc:
            if exc.errno == errno.EINVAL:
                return None
            raise
        _cid, _type, name, lo, hi, step, default, flags = _QUERYCTRL.unpack(bytes(buf))
        return ControlInfo(cid, name.split(b"\0", 1)[0].decode("ascii", "replace"), lo, hi,
                           step, default, flags)

    def get(self, cid: int) -> int:
        buf = bytearray(_CONTROL.pack(cid, 0))
        self._ioctl(self.fd, VIDIOC_G_CTRL, buf)
        return _CONTROL.unpack(bytes(buf))[1]

    def set(self, cid: int, value: int) -> None:
        self._ioctl(self.fd, VIDIOC_S_CTRL, bytearray(_CONTROL.pack(cid, int(value))))


def _wanted(cfg: CameraConfig) -> list[tuple[str, int, float, Callable[[int], Any]]]:
    """(config key, control id, value to write, how to report a read-back value), in the
    order they must be written: the exposure mode before the exposure time (a manual time is
    refused while auto exposure is on), gain and the rest after."""
    out: list[tuple[str, int, float, Callable[[int], Any]]] = []
    if cfg.auto_exposure != "keep":
        modes = {v: k for k, v in EXPOSURE_MODES.items()}
        out.append(("auto_exposure", CID_EXPOSURE_AUTO, EXPOSURE_MODES[cfg.auto_exposure],
                    lambda v: modes.get(v, v)))
    if cfg.exposure_us is not None:
        out.append(("exposure_us", CID_EXPOSURE_ABSOLUTE, cfg.exposure_us / EXPOSURE_UNIT_US,
                    lambda v: v * EXPOSURE_UNIT_US))
    if cfg.gain is not None:
        out.append(("gain", CID_GAIN, cfg.gain, lambda v: v))
    if cfg.constant_frame_rate is not None:
        # exposure_auto_priority = 1 lets auto exposure lengthen the frame period
        out.append(("constant_frame_rate", CID_EXPOSURE_AUTO_PRIORITY,
                    0 if cfg.constant_frame_rate else 1, lambda v: v == 0))
    if cfg.power_line_hz is not None:
        menu = {v: k for k, v in POWER_LINE_MENU.items()}
        out.append(("power_line_hz", CID_POWER_LINE_FREQUENCY, POWER_LINE_MENU[cfg.power_line_hz],
                    lambda v: menu.get(v, "auto" if v == 3 else v)))
    return out


def apply_camera_controls(cfg: CameraConfig, controls: V4L2Controls) -> dict[str, Any]:
    """Write the controls the config sets (keep / null: not touched, not even read) and
    return what the driver reports afterwards, keyed by config name. A control the driver
    lacks, refuses or clamps gives one warning naming the config key; nothing raises."""
    granted: dict[str, Any] = {}
    dev = controls.path
    for key, cid, value, report in _wanted(cfg):
        try:
            info = controls.query(cid)
        except OSError as exc:
            log.warning("camera %s: camera.%s: cannot query the control: %s", dev, key,
                        exc.strerror or exc)
            continue
        if info is None:
            log.warning("camera %s: camera.%s: the driver has no such control; left as it is",
                        dev, key)
            continue
        if not info.writable:
            log.warning("camera %s: camera.%s: the control '%s' is read-only or disabled; "
                        "left as it is", dev, key, info.name)
            continue
        raw = info.nearest(value)
        if abs(raw - value) > 1e-9 and key not in ("auto_exposure", "power_line_hz",
                                                   "constant_frame_rate"):
            log.warning("camera %s: camera.%s: %g is outside the driver's range or step "
                        "(%s %d..%d step %d); using %g", dev, key, getattr(cfg, key),
                        info.name, info.minimum, info.maximum, info.step, report(raw))
        try:
            controls.set(cid, raw)
            got = controls.get(cid)
        except OSError as exc:
            log.warning("camera %s: camera.%s: the driver refused %s = %d: %s", dev, key,
                        info.name, raw, exc.strerror or exc)
            continue
        if got != raw:
            log.warning("camera %s: camera.%s: asked %s = %d, the driver keeps %d", dev, key,
                        info.name, raw, got)
        granted[key] = report(got)
    return granted
