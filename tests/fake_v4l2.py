"""A fake V4L2 node behind the three control ioctls (QUERYCTRL, G_CTRL, S_CTRL), for tests.

It decodes and encodes the kernel's structs exactly as the driver would (videodev2.h), so
the code under test runs its real ioctl path; only the kernel is replaced.
"""

from __future__ import annotations

import errno
import struct

from gimbal_vbac.camera import v4l2_controls as v

_CONTROL = struct.Struct("=Ii")
_QUERYCTRL = struct.Struct("=II32siiiiI8x")

# name -> (cid, min, max, step, default, flags): a typical UVC webcam (uvcvideo)
UVC_CONTROLS = {
    "exposure_auto": (v.CID_EXPOSURE_AUTO, 0, 3, 1, 3, 0),
    "exposure_absolute": (v.CID_EXPOSURE_ABSOLUTE, 3, 2047, 1, 250, v.FLAG_INACTIVE),
    "exposure_auto_priority": (v.CID_EXPOSURE_AUTO_PRIORITY, 0, 1, 1, 0, 0),
    "gain": (v.CID_GAIN, 0, 255, 1, 0, 0),
    "power_line_frequency": (v.CID_POWER_LINE_FREQUENCY, 0, 2, 1, 2, 0),
}


class FakeV4L2Node:
    """Controls of one node; ``values`` by name, ``writes`` the S_CTRL log (name, value)."""

    def __init__(self, controls: dict | None = None, refuse: set[str] = frozenset()):
        self.spec = dict(UVC_CONTROLS if controls is None else controls)
        self.values = {k: d[4] for k, d in self.spec.items()}
        self.by_cid = {d[0]: k for k, d in self.spec.items()}
        self.refuse = set(refuse)
        self.writes: list[tuple[str, int]] = []
        self.paths: list[str] = []
        self.closed = 0

    def controls(self, path: str) -> v.V4L2Controls:
        self.paths.append(path)
        return v.V4L2Controls(path, ioctl=self.ioctl, opener=lambda p: 99,
                              closer=self._close)

    def _close(self, fd: int) -> None:
        assert fd == 99
        self.closed += 1

    def ioctl(self, fd: int, request: int, buf: bytearray) -> int:
        assert fd == 99
        if request == v.VIDIOC_QUERYCTRL:
            cid = _QUERYCTRL.unpack(bytes(buf))[0]
            name = self.by_cid.get(cid)
            if name is None:
                raise OSError(errno.EINVAL, "Invalid argument")
            _, lo, hi, step, default, flags = self.spec[name]
            buf[:] = _QUERYCTRL.pack(cid, 1, name.encode(), lo, hi, step, default, flags)
        elif request in (v.VIDIOC_G_CTRL, v.VIDIOC_S_CTRL):
            cid, value = _CONTROL.unpack(bytes(buf))
            name = self.by_cid.get(cid)
            if name is None:
                raise OSError(errno.EINVAL, "Invalid argument")
            if request == v.VIDIOC_G_CTRL:
                buf[:] = _CONTROL.pack(cid, self.values[name])
            else:
                _, lo, hi, *_ = self.spec[name]
                if name in self.refuse:
                    raise OSError(errno.EACCES, "Permission denied")
                if not lo <= value <= hi:
                    raise OSError(errno.ERANGE, "Numerical result out of range")
                self.writes.append((name, value))
                self.values[name] = value
        else:
            raise OSError(errno.ENOTTY, "Inappropriate ioctl for device")
        return 0
