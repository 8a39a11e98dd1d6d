"""The one frame-source interface shared by the V4L2 camera, replay and the simulated camera.

A source grabs in its own thread (or renders, for the simulator) and keeps only the newest
frame: ``read`` never returns a frame older than one it already returned, and frames that
were overwritten before anyone read them are counted as dropped, never queued.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One captured image.

    image: uint8 greyscale, shape (height, width), C-contiguous.
    t_capture_s: delivery time on the source's clock, seconds: time.monotonic() for real
        sources, taken when the driver handed the frame over, i.e. after exposure and
        transfer; the virtual clock for the simulator, exposure (mid) time plus
        ``sim.latency_frames / fps``. The exposure itself happened about
        ``control.feedforward.camera_latency_s`` before this stamp.
    index: frame counter of the source, starting at 0, counting every captured frame
        (including the ones later dropped), so gaps in ``index`` are drops.
    """

    image: np.ndarray
    t_capture_s: float
    index: int


@dataclass
class SourceStats:
    """Counters of a frame source (cumulative since start)."""

    captured: int = 0   # frames the source received from the driver / rendered
    delivered: int = 0  # frames handed out by read()
    dropped: int = 0    # frames overwritten by a newer one before being read
    errors: int = 0     # read failures (device vanished, decode error, ...)
    reopens: int = 0    # successful reopen after a failure


@runtime_checkable
class FrameSource(Protocol):
    """What the controller needs of a camera."""

    @property
    def stats(self) -> SourceStats: ...

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the frames in pixels."""
        ...

    def start(self) -> None:
        """Open the device and start grabbing. Raises SourceError if it cannot open."""
        ...

    def read(self, timeout_s: float | None = None) -> Frame | None:
        """Block until a frame newer than the last one returned exists; None on timeout."""
        ...

    def stop(self) -> None:
        """Stop grabbing and release the device. Idempotent."""
        ...

    # Optional: ``async def aread(timeout_s) -> Frame | None``, read() for an asyncio loop.
    # The controller awaits it when a source has it, else it calls read() in a thread.


class SourceError(RuntimeError):
    """A frame source cannot be opened or has failed for good (one-line message)."""


async def read_frame(source, timeout_s: float,
                     executor: concurrent.futures.Executor) -> Frame | None:
    """The next frame from the event loop: a source with ``aread`` (the virtual-time
    simulator) is awaited, any other's blocking ``read`` runs in ``executor`` (the grab
    thread's hand-off must not block the loop). SourceError passes through."""
    if hasattr(source, "aread"):
        return await source.aread(timeout_s)
    return await asyncio.get_running_loop().run_in_executor(executor, source.read, timeout_s)
