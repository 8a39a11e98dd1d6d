"""Frame sources: the V4L2 camera, replay of a video file or an image folder, and the factory.

All implement :class:`gimbal_vbac.camera.frames.FrameSource`: a grab thread keeps only the newest
frame (with its ``time.monotonic()`` capture time and a frame counter) behind a Condition;
frames overwritten before anyone read them are counted in ``stats.dropped``, never queued.

The simulated camera lives in :mod:`gimbal_vbac.sim`; it registers itself here with
:func:`register_source` (importing :mod:`gimbal_vbac.sim` does; this module imports nothing of the simulator).
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from ..config import CameraConfig, Config
from .frames import Frame, FrameSource, SourceError, SourceStats
from .imagefiles import ImageFileError, read_image
from .v4l2_controls import V4L2Controls, apply_camera_controls, device_path

__all__ = ["V4L2Source", "ReplaySource", "make_source", "register_source", "to_grey",
           "IMAGE_EXTENSIONS"]

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".tif", ".tiff")

# Consecutive failed reads before the device is considered gone and reopened. One failed
# read of the V4L2 backend already means a select() timeout (10 s) or an I/O error.
_FAILURES_BEFORE_REOPEN = 1
# How long stop() waits for the grab thread; a driver stuck in read() cannot be interrupted,
# the thread is a daemon and is abandoned after this.
_JOIN_TIMEOUT_S = 2.0


def to_grey(image: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
    """A driver frame as a C-contiguous uint8 greyscale (h, w) image.

    Handles what OpenCV's V4L2 backend returns with and without RGB conversion: grey (h, w),
    BGR (h, w, 3), raw YUYV (h, w, 2; Y is channel 0), and a compressed MJPG buffer (1, n)
    when ``size`` says a full frame was expected.
    """
    if image.dtype != np.uint8:
        raise ValueError(f"expected an 8-bit frame, got dtype {image.dtype}")
    if image.ndim == 2:
        if size is not None and image.shape[0] == 1 and image.shape[1] != size[0]:
            return _decode(image)
        return np.ascontiguousarray(image)
    if image.ndim == 3:
        ch = image.shape[2]
        if ch == 1:
            return np.ascontiguousarray(image[:, :, 0])
        if ch == 2:
            return np.ascontiguousarray(image[:, :, 0])
        if ch == 3:
            return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if ch == 4:
            return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"expected a grey, BGR, YUYV or MJPG frame, got shape {image.shape}")


def _decode(buf: np.ndarray) -> np.ndarray:
    img = cv2.imdecode(buf.reshape(-1), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError(f"cannot decode a compressed frame of {buf.size} bytes")
    return img


def _fourcc_text(value: float) -> str:
    v = int(value)
    if v <= 0:
        return "?"
    return "".join(chr((v >> (8 * i)) & 0xFF) for i in range(4)).strip("\x00") or "?"


def _resolve(fut: asyncio.Future) -> None:
    if not fut.done():
        fut.set_result(None)


class _NewestFrame:
    """Newest-frame-only slot shared by a producer thread and read()/aget(); counts drops."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.stats = SourceStats()
        self._frame: Frame | None = None
        self._unread = False
        self._last_index = -1
        self.closed = False
        # asyncio readers waiting in aget(): (loop, future), woken by put() and close()
        self._waiters: list[tuple[asyncio.AbstractEventLoop, asyncio.Future]] = []

    def put(self, image: np.ndarray, t_capture_s: float) -> Frame:
        with self.cond:
            frame = Frame(image, t_capture_s, self.stats.captured)
            self.stats.captured += 1
            if self._unread:
                self.stats.dropped += 1
            self._frame = frame
            self._unread = True
            self.cond.notify_all()
            self._wake_waiters()
            return frame

    def _wake_waiters(self) -> None:
        for loop, fut in self._waiters:
            try:
                loop.call_soon_threadsafe(_resolve, fut)
            except RuntimeError:        # that loop is closed: nobody is waiting any more
                pass
        self._waiters.clear()

    async def aget(self, timeout_s: float | None) -> Frame | None:
        """get() for an asyncio reader, without a thread of its own: put() wakes the loop
        directly (call_soon_threadsafe), one thread switch where a get() in an executor
        takes two (the pool thread, then the loop); about 0.03 ms less per frame here."""
        loop = asyncio.get_running_loop()
        with self.cond:
            fut = None
            if not (self._unread or self.closed):
                fut = loop.create_future()
                self._waiters.append((loop, fut))
        if fut is not None:
            timer = loop.call_later(timeout_s, _resolve, fut) if timeout_s is not None else None
            try:
                await fut
            finally:
                if timer is not None:
                    timer.cancel()
                with self.cond:
                    if (loop, fut) in self._waiters:
                        self._waiters.remove((loop, fut))
        return self.get(0.0)

    def get(self, timeout_s: float | None) -> Frame | None:
        with self.cond:
            ok = self.cond.wait_for(lambda: self._unread or self.closed, timeout_s)
            if not ok or not self._unread:
                return None
            frame = self._frame
            assert frame is not None and frame.index > self._last_index
            self._unread = False
            self._last_index = frame.index
            self.stats.delivered += 1
            return frame

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()
            self._wake_waiters()

    def reopen(self) -> None:
        with self.cond:
            self.closed = False


# -------------------------------------------------------------------------------------------
# V4L2
# -------------------------------------------------------------------------------------------

CaptureFactory = Callable[[Any, int], Any]
ControlsFactory = Callable[[str], Any]


def _default_capture(device: Any, api: int) -> Any:
    return cv2.VideoCapture(device, api)


class V4L2Source:
    """A V4L2 camera through ``cv2.VideoCapture(device, cv2.CAP_V4L2)``, grabbed in a thread.

    ``capture_factory(device, api)`` returns an object with the cv2.VideoCapture methods used
    here (isOpened, read, set, get, release); tests inject a fake, and may inject ``wait``
    (called with the back-off in seconds from the grab thread; returns True to stop; default
    an interruptible sleep that stop() ends early). When reads fail the device
    is released and reopened with exponential back-off between ``reopen_backoff_min_s`` and
    ``reopen_backoff_max_s``; the process keeps running and read() simply times out meanwhile.
    ``state`` is one of 'stopped', 'running', 'reopening'; ``last_error`` the latest problem.
    Exposure, gain, the power-line filter and frame-rate priority are V4L2 controls written
    through ``controls_factory(path)`` (default :class:`~gimbal_vbac.camera.v4l2_controls.V4L2Controls`)
    after each open; what the config leaves at keep / null is not touched.
    """

    def __init__(self, cfg: CameraConfig, *, capture_factory: CaptureFactory | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 wait: Callable[[float], bool] | None = None,
                 controls_factory: ControlsFactory | None = None):
        self.cfg = cfg
        dev = cfg.device.strip()
        self.device: Any = int(dev) if dev.isdigit() else dev
        self._factory = capture_factory or _default_capture
        self._controls_factory = controls_factory or V4L2Controls
        self._clock = clock
        self._slot = _NewestFrame()
        self._cap: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wait = wait or self._stop.wait
        self._size = (cfg.width, cfg.height)
        self.state = "stopped"
        self.last_error = ""
        self.granted: dict[str, Any] = {}
        self.reopen_attempts = 0

    # FrameSource ------------------------------------------------------------------------
    @property
    def stats(self) -> SourceStats:
        return self._slot.stats

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    def start(self) -> None:
        if self._thread is not None:
            return
        self._cap = self._open()
        if self._cap is None:
            raise SourceError(f"camera.device: cannot open V4L2 device {self.cfg.device!r}: "
                              f"{self.last_error}")
        self._stop.clear()
        self._slot.reopen()
        self.state = "running"
        self._thread = threading.Thread(target=self._run, name="v4l2-grab", daemon=True)
        self._thread.start()

    def read(self, timeout_s: float | None = None) -> Frame | None:
        return self._slot.get(timeout_s)

    async def aread(self, timeout_s: float | None = None) -> Frame | None:
        """read() for the controller's loop (no executor thread in the hand-off)."""
        return await self._slot.aget(timeout_s)

    def stop(self) -> None:
        self._stop.set()
        self._slot.close()
        t, self._thread = self._thread, None
        if t is not None:
            t.join(_JOIN_TIMEOUT_S)
            if t.is_alive():
                log.warning("camera %s: grab thread still blocked in the driver after %.1f s; "
                            "abandoning it", self.cfg.device, _JOIN_TIMEOUT_S)
        if self._cap is not None and (t is None or not t.is_alive()):
            self._release()
        self.state = "stopped"

    # internals --------------------------------------------------------------------------
    def _open(self) -> Any:
        try:
            cap = self._factory(self.device, cv2.CAP_V4L2)
        except Exception as exc:  # a factory/driver error must not kill the grab thread
            self.last_error = f"{type(exc).__name__}: {exc}".splitlines()[0]
            return None
        if cap is None or not cap.isOpened():
            self.last_error = "device did not open (missing, busy or not a capture device)"
            if cap is not None:
                cap.release()
            return None
        self._configure(cap)
        return cap

    def _configure(self, cap: Any) -> None:
        c = self.cfg
        asked = {"fourcc": c.pixel_format, "width": c.width, "height": c.height, "fps": c.fps}
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*c.pixel_format))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, c.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, c.height)
        cap.set(cv2.CAP_PROP_FPS, c.fps)
        # raw frames: grey stays grey, YUYV gives its Y plane without a BGR round trip
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        # Exposure and the rest: V4L2 controls, not CAP_PROP_* (OpenCV cannot leave a control
        # alone once asked, nor say whether one exists; docs/vision.md).
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0)
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0)
        granted = {"fourcc": _fourcc_text(cap.get(cv2.CAP_PROP_FOURCC)), "width": w,
                   "height": h, "fps": float(cap.get(cv2.CAP_PROP_FPS) or 0.0)}
        granted.update(self._apply_controls())
        self.granted = granted
        if w > 0 and h > 0:
            self._size = (w, h)
        differs = [k for k in asked if k in granted and str(asked[k]) != str(granted[k])
                   and not (isinstance(asked[k], float) and abs(asked[k] - granted[k]) < 1e-3)]
        text = ", ".join(f"{k}={granted[k]}" for k in granted)
        if differs:
            log.warning("camera %s: asked %s; driver granted %s", c.device,
                        ", ".join(f"{k}={asked[k]}" for k in asked), text)
        else:
            log.info("camera %s: driver granted %s", c.device, text)

    def _apply_controls(self) -> dict[str, Any]:
        """Write the V4L2 controls the config sets; what the driver reports back."""
        c = self.cfg
        if c.auto_exposure == "keep" and all(v is None for v in (
                c.exposure_us, c.gain, c.constant_frame_rate, c.power_line_hz)):
            return {}                 # nothing to set: the node is not even opened
        path = device_path(self.device)
        try:
            controls = self._controls_factory(path)
        except OSError as exc:
            log.warning("camera %s: cannot open %s for its controls (%s); exposure, gain and "
                        "the power-line filter are left as they are", c.device, path,
                        exc.strerror or exc)
            return {}
        try:
            return apply_camera_controls(c, controls)
        finally:
            controls.close()

    def _release(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            try:
                cap.release()
            except Exception as exc:
                log.debug("camera %s: release failed: %s", self.cfg.device, exc)

    def _run(self) -> None:
        failures = 0
        backoff = self.cfg.reopen_backoff_min_s
        while not self._stop.is_set():
            cap = self._cap
            if cap is None:
                self.state = "reopening"
                if self._wait(backoff) or self._stop.is_set():
                    break
                self.reopen_attempts += 1
                cap = self._open()
                if cap is None:
                    self.stats.errors += 1
                    log.warning("camera %s: reopen failed (%s); next attempt in %.1f s",
                                self.cfg.device, self.last_error,
                                min(2 * backoff, self.cfg.reopen_backoff_max_s))
                    backoff = min(2 * backoff, self.cfg.reopen_backoff_max_s)
                    continue
                self._cap = cap
                self.stats.reopens += 1
                self.state = "running"
                log.info("camera %s: reopened", self.cfg.device)
                continue
            try:
                ok, image = cap.read()
                problem = "read failed (device vanished or stalled)"
            except Exception as exc:  # driver errors must not end the grab thread
                ok, image = False, None
                problem = f"read raised {type(exc).__name__}: {exc}".splitlines()[0]
            t = self._clock()
            if self._stop.is_set():
                break
            if ok and image is not None:
                try:
                    grey = to_grey(image, self._size)
                except ValueError as exc:
                    self.stats.errors += 1
                    self.last_error = str(exc)
                    log.warning("camera %s: bad frame: %s", self.cfg.device, exc)
                    continue
                self._size = (grey.shape[1], grey.shape[0])
                self._slot.put(grey, t)
                failures = 0
                backoff = self.cfg.reopen_backoff_min_s   # reset only after a good frame
                continue
            failures += 1
            self.stats.errors += 1
            self.last_error = problem
            if failures >= _FAILURES_BEFORE_REOPEN:
                log.warning("camera %s: %s; releasing it, reopening in %.1f s",
                            self.cfg.device, self.last_error, backoff)
                self._release()
                failures = 0
        self.state = "stopped"


# -------------------------------------------------------------------------------------------
# Replay
# -------------------------------------------------------------------------------------------


class ReplaySource:
    """Frames from a video file or an image folder (sorted by file name), as greyscale.

    ``realtime=False`` (default): read() returns the next frame as soon as it is decoded,
    none is dropped, and ``t_capture_s = index / fps`` (a virtual clock, so offline runs are
    reproducible). ``realtime=True``: a thread paces frames at ``fps`` with newest-frame-only
    semantics and ``time.monotonic()`` timestamps, dropping what the reader misses, like a
    camera. ``fps`` None takes a video's own rate, else ``default_fps`` (image folders).
    ``loop`` restarts at the end; otherwise read() returns None for good once the frames are
    exhausted (``finished`` is then True).
    """

    def __init__(self, path: str | os.PathLike, *, fps: float | None = None,
                 default_fps: float = 30.0, realtime: bool = False, loop: bool = False,
                 clock: Callable[[], float] = time.monotonic):
        self.path = Path(path)
        self.realtime = realtime
        self.loop = loop
        self._clock = clock
        self._fps_arg = fps
        self.fps = float(fps) if fps else float(default_fps)
        self._pending: np.ndarray | None = None
        self._files: list[Path] | None = None
        self._cap: Any = None
        self._pos = 0
        self._size = (0, 0)
        self._stats = SourceStats()
        self._slot = _NewestFrame()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._started = False
        self.finished = False

    @property
    def stats(self) -> SourceStats:
        return self._slot.stats if self.realtime else self._stats

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    def start(self) -> None:
        if self._started:
            return
        p = self.path
        if not p.exists():
            raise SourceError(f"camera.replay_path: {p}: not found; expected a video file or "
                              f"an image folder")
        if p.is_dir():
            files = sorted(f for f in p.iterdir()
                           if f.is_file() and f.suffix.lower() in IMAGE_EXTENSIONS)
            if not files:
                raise SourceError(f"camera.replay_path: {p}: no images "
                                  f"({', '.join(IMAGE_EXTENSIONS)}) in this folder")
            self._files = files
        else:
            cap = cv2.VideoCapture(str(p))
            if not cap.isOpened():
                cap.release()
                raise SourceError(f"camera.replay_path: {p}: cannot open as a video file")
            self._cap = cap
            if self._fps_arg is None:
                vfps = cap.get(cv2.CAP_PROP_FPS)
                if vfps and 0 < vfps < 1000:
                    self.fps = float(vfps)
        first = self._next_image()
        if first is None:
            self._close_reader()
            raise SourceError(f"camera.replay_path: {p}: no readable frame")
        self._pending = first
        self._size = (first.shape[1], first.shape[0])
        self._started = True
        if self.realtime:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="replay", daemon=True)
            self._thread.start()

    def read(self, timeout_s: float | None = None) -> Frame | None:
        if not self._started:
            raise SourceError("replay source read before start()")
        if self.realtime:
            return self._slot.get(timeout_s)
        image = self._take()
        if image is None:
            return None
        frame = Frame(image, self._stats.captured / self.fps, self._stats.captured)
        self._stats.captured += 1
        self._stats.delivered += 1
        return frame

    def stop(self) -> None:
        self._stop.set()
        self._slot.close()
        t, self._thread = self._thread, None
        if t is not None:
            t.join(_JOIN_TIMEOUT_S)
        self._close_reader()

    # internals --------------------------------------------------------------------------
    def _take(self) -> np.ndarray | None:
        image = self._pending
        if image is None:
            return None
        self._pending = self._next_image()
        if self._pending is None:
            if self.loop and self._rewind():
                self._pending = self._next_image()
            if self._pending is None:
                self.finished = True
        return image

    def _run(self) -> None:
        period = 1.0 / self.fps
        t_next = self._clock()
        while not self._stop.is_set():
            image = self._take()
            if image is None:
                break
            now = self._clock()
            if t_next > now and self._stop.wait(t_next - now):
                break
            self._slot.put(image, self._clock())
            t_next += period
        self._slot.close()

    def _rewind(self) -> bool:
        if self._files is not None:
            self._pos = 0
            return True
        if self._cap is not None:
            return bool(self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0))
        return False

    def _close_reader(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _next_image(self) -> np.ndarray | None:
        """Next greyscale image of the expected size; unreadable ones are counted and skipped."""
        stats = self._slot.stats if self.realtime else self._stats
        while True:
            if self._files is not None:
                if self._pos >= len(self._files):
                    return None
                f = self._files[self._pos]
                self._pos += 1
                where = str(f)
                try:
                    img = read_image(f, cv2.IMREAD_GRAYSCALE)   # size checked from the header
                except ImageFileError as exc:
                    stats.errors += 1
                    log.warning("replay: %s; skipped", exc)
                    continue
            elif self._cap is not None:
                ok, img = self._cap.read()
                if not ok:
                    return None
                where = f"{self.path} frame {int(self._cap.get(cv2.CAP_PROP_POS_FRAMES)) - 1}"
            else:
                return None
            if img is None:
                stats.errors += 1
                log.warning("replay: %s: cannot read as an image; skipped", where)
                continue
            img = to_grey(img)
            if self._size != (0, 0) and (img.shape[1], img.shape[0]) != self._size:
                stats.errors += 1
                log.warning("replay: %s: expected %dx%d like the first frame, got %dx%d; "
                            "skipped", where, *self._size, img.shape[1], img.shape[0])
                continue
            return img


# -------------------------------------------------------------------------------------------
# Factory
# -------------------------------------------------------------------------------------------

SourceFactory = Callable[[Config], FrameSource]
_FACTORIES: dict[str, SourceFactory] = {}


def register_source(name: str, factory: SourceFactory) -> None:
    """Make ``camera.source: <name>`` build its source with ``factory(cfg)``."""
    _FACTORIES[name] = factory


register_source("v4l2", lambda cfg: V4L2Source(cfg.camera))
register_source("replay", lambda cfg: ReplaySource(cfg.camera.replay_path or "",
                                                   default_fps=cfg.camera.fps,
                                                   realtime=cfg.camera.replay_realtime))


def make_source(cfg: Config) -> FrameSource:
    """The frame source ``cfg.camera.source`` names (not started). Raises SourceError."""
    name = cfg.camera.source
    if name not in _FACTORIES:
        raise SourceError(f"camera.source: expected one of {', '.join(map(repr, _FACTORIES))}, "
                          f"got {name!r}")
    return _FACTORIES[name](cfg)
