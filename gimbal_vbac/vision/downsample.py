"""Capture size -> processing size (``processing.downsample``), and the pixel maps between them."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["Downsampler"]


class Downsampler:
    """Capture -> processing size into two alternating preallocated buffers.

    ``method`` (``processing.downsample``): "auto" uses cv2.pyrDown for an exact half (pixel
    i of the result sits at 2i of the input, so K scales by the plain ratio) and cv2.resize
    INTER_AREA for any other size (pixel centres map as (i + 0.5) / s - 0.5); "area" always
    INTER_AREA (for a half, a 2x2 mean: half pyrDown's cost, 0.04 vs 0.08 ms at 640x480,
    but less accurate tracking, docs/vision.md). ``pixel_offset`` is that convention for
    CameraModel.scaled_to. The same size is passed through ("none").
    """

    def __init__(self, capture_size: tuple[int, int], processing_size: tuple[int, int],
                 method: str = "auto"):
        self.capture_size = (int(capture_size[0]), int(capture_size[1]))
        self.processing_size = (int(processing_size[0]), int(processing_size[1]))
        cw, ch = self.capture_size
        pw, ph = self.processing_size
        if method not in ("auto", "area"):
            raise ValueError(f"processing.downsample: expected 'auto' or 'area', got {method!r}")
        if (pw, ph) == (cw, ch):
            self.method = "none"
        elif method == "auto" and (2 * pw, 2 * ph) == (cw, ch):
            self.method = "pyrdown"
        else:
            self.method = "resize"
        self.pixel_offset = 0.5 if self.method == "resize" else 0.0
        self.sx = cw / pw
        self.sy = ch / ph
        self._bufs = [np.empty((ph, pw), np.uint8), np.empty((ph, pw), np.uint8)]
        self._k = 0

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if self.method == "none":
            return image
        self._k ^= 1
        dst = self._bufs[self._k]
        if self.method == "pyrdown":
            cv2.pyrDown(image, dst, self.processing_size)
        else:
            cv2.resize(image, self.processing_size, dst, interpolation=cv2.INTER_AREA)
        return dst

    def to_capture(self, p: np.ndarray) -> np.ndarray:
        """Processing-image pixels (N, 2) -> capture-image pixels (N, 2) float32."""
        o = self.pixel_offset
        if o == 0.0 and self.sx == self.sy:
            # (pyrDown's exact half, every frame's case: the same float32 products, one call)
            return np.multiply(p, self.sx, dtype=np.float32)
        out = np.empty(p.shape, np.float32)
        out[:, 0] = (p[:, 0] + o) * self.sx - o
        out[:, 1] = (p[:, 1] + o) * self.sy - o
        return out

    def to_processing(self, p: np.ndarray) -> np.ndarray:
        """Capture-image pixels (N, 2) -> processing-image pixels (N, 2) float32."""
        o = self.pixel_offset
        out = np.empty(p.shape, np.float32)
        out[:, 0] = (p[:, 0] + o) / self.sx - o
        out[:, 1] = (p[:, 1] + o) / self.sy - o
        return out
