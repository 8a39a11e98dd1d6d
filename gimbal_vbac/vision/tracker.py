"""Vision front end: LK tracking, homography lock and re-initialisation.

The parts it is built from live beside it: :mod:`.downsample` (capture -> processing size),
:mod:`.detector` (corners, and :class:`VisionError`), :mod:`.geometry` (homographies, the
rotation-and-zoom fit, similarities).

Per frame (:meth:`FeatureTracker.update`), on the capture image downsampled to the
processing size (``cv2.pyrDown`` for an exact half, else ``cv2.resize`` INTER_AREA, or
INTER_AREA always with ``processing.downsample: area``; K is scaled to match, see
:meth:`CameraModel.scaled_to`):

1. **flow**: Lucas-Kanade from the previous frame (window and termination from
   ``tracker.*``), then the backward pass for the forward-backward check. The forward pass
   starts where the last frame's image motion (a RANSAC similarity, constant velocity)
   carries each feature and searches the base level only (``tracker.predict``,
   ``tracker.predicted_levels``); what it loses is searched again on the full pyramid
   (``tracker.pyramid_levels``), and all of it when the re-found tracks show a jerk (see
   :meth:`FeatureTracker._flow`). The backward pass starts at the original positions
   (``OPTFLOW_USE_INITIAL_FLOW``) and runs on the base level only: a correct forward track
   leaves nothing to search for, a wrong one does not converge back. OpenCV's Python binding
   does not accept the pyramids of ``cv2.buildOpticalFlowPyramid`` (checked with OpenCV 5.1:
   "Expected Ptr<cv::UMat> for argument 'prevImg'"), so they cannot be shared between
   passes; skipping pyramids is what makes both passes cheap.
2. **refine**: LK from frame to frame has a bias that grows with the rotation between frames
   (the patch rotates inside its window), and a bias repeated every frame accumulates into
   drift (about 1.3 px median over the 100-frame roll test without this step). Each feature
   therefore keeps the patch it was born with, and its LK position is refined against that
   patch by an inverse-compositional Gauss-Newton step on the translation
   (``tracker.refine_iterations``), the patch sampled through its local warp: birth frame ->
   reference -> previous frame (undistort, homographies, distort: one 2x2 map per feature),
   turned by this frame's image rotation and scale (the RANSAC similarity of the LK
   displacements, cv2.estimateAffinePartial2D, that also predicts the next frame). The error no longer accumulates: each frame
   measures the position against the birth patch. Patches whose normalized cross-correlation
   with it falls below ``tracker.min_ncc`` are dropped.
3. **model**: the refined points are undistorted to normalized x, y (cv2.undistortPoints; the
   image is never undistorted) and a RANSAC homography reference -> current is fitted in
   normalized coordinates (a rotating camera moves image points by H = R up to scale there,
   distortion or not). Points off it by more than ``tracker.refine_threshold_px`` are outliers
   and are dropped (a point on a moving object, or one being covered by one). Features in
   their first ``tracker.probation_frames`` frames are checked against the model but do not
   vote for it: corners on the edge of an occluder must not outvote the scene.
4. **replenish**: when fewer than ``tracker.redetect_below`` features remain, new corners are
   detected away from the live ones, and each new feature's desired position is its position
   mapped back to the reference: through the homography, or through the 4-degree-of-freedom
   rotation-and-zoom fit of the same features when that explains them as well (it
   extrapolates to just-uncovered parts of the image where a homography fitted to one side
   does not). The reference itself never changes except by an explicit
   :meth:`FeatureTracker.lock` / :meth:`FeatureTracker.relock`.

With ``tracker.refine_patch_px: 0`` steps 2 and 3 become the plain pipeline: RANSAC homography
on the LK positions with ``tracker.ransac_threshold_px`` (and the drift).

Coordinates: "px" are pixels of the *capture* image (OpenCV convention, (0, 0) is the centre
of the top-left pixel), distorted, as the camera delivers them; "norm" are undistorted
normalized coordinates x = X/Z, y = Y/Z of the camera frame. All ``tracker.*_px`` and
``detector.*_px`` settings are in pixels of the *processing* image.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from ..camera.frames import Frame
from ..camera.model import CameraModel, load_calibration
from ..config import Config, DetectorConfig, ProcessingConfig, TrackerConfig
from .detector import CornerDetector, VisionError
from .downsample import Downsampler
from .geometry import fit_rotation_zoom, homography_transform, similarity_2x3

__all__ = ["FeatureTracker", "TrackResult", "StageTimes", "LockError", "VisionError"]

log = logging.getLogger(__name__)

# Gauss-Newton Hessian of a patch below this (grey levels^2 per pixel) is flat: no feature.
_MIN_PATCH_EIGEN = 1.0
# New features get their desired position from the rotation+zoom model instead of the
# homography when its RMS residual is at most this much larger (processing px): it fits as well
# (so the camera really rotates about its centre and K is right) and extrapolates better.
_MODEL_SELECT_MARGIN_PX = 0.05
# The local patch maps are recomputed from the homography every this many frames and carried
# along by the frame-to-frame similarity in between (their drift stays far below 1 %).
_J_REFRESH_FRAMES = 4
# Fewest re-found tracks moving together that make a jerk (see FeatureTracker._prediction_was_off)
_JERK_MIN_TRACKS = 8
# Fixed RNG state of the USAC homography, so runs are reproducible.
_USAC_SEED = 12345


class LockError(RuntimeError):
    """lock()/relock() is not possible now (too few features, no frame yet, already locked)."""


@dataclass
class StageTimes:
    """Wall time of each stage of one update, milliseconds (time.perf_counter)."""

    downsample_ms: float = 0.0   # capture -> processing size
    flow_ms: float = 0.0         # LK forward + backward
    model_ms: float = 0.0        # undistort points + RANSAC homography (both fits)
    refine_ms: float = 0.0       # patch refinement against the birth patches
    replenish_ms: float = 0.0    # detection of new corners and their templates
    total_ms: float = 0.0


@dataclass(frozen=True)
class TrackResult:
    """Features of one frame. Row i of every array is the same feature.

    ids: (N,) int64 feature ids, unique over the tracker's life.
    xy_norm: (N, 2) float64 current undistorted normalized x, y (camera frame) = s.
    xy_desired_norm: (N, 2) float64 desired x, y = s*, the feature's position in the
        reference view. The control error is e = xy_norm - xy_desired_norm (only meaningful
        when ``locked``).
    px: (N, 2) float32 current position in capture-image pixels (distorted).
    H_cur_to_ref: (3, 3) float64 homography of normalized coordinates, current -> reference:
        [x_ref, y_ref, 1] ~ H [x, y, 1] (for a purely rotating camera H = R_ref<-cur up to
        scale); None when it could not be estimated.
    n_inliers: features tracked into this frame and consistent with its homography (the
        first N - n_new rows; 0 when no homography could be fitted, the rows then being
        unverified LK tracks).
    n_new: features added by replenishment in this frame (the last n_new rows; checked
        against the model from the next frame on).
    locked: a reference is held; lost: fewer than ``tracker.min_features`` inliers (the
        controller goes to RECOVER; the reference is kept).
    index, t_capture_s: the frame's counter and capture time (from :class:`Frame`).
    locks, relocks: how often lock() and relock() were called on this tracker.
    """

    index: int
    t_capture_s: float
    ids: np.ndarray
    xy_norm: np.ndarray
    xy_desired_norm: np.ndarray
    px: np.ndarray
    H_cur_to_ref: np.ndarray | None
    n_inliers: int
    n_new: int
    locked: bool
    lost: bool
    locks: int
    relocks: int
    times: StageTimes = field(default_factory=StageTimes)

    @property
    def n(self) -> int:
        return int(self.ids.shape[0])

    @property
    def error_norm(self) -> np.ndarray:
        """e = s - s*, (N, 2) normalized."""
        return self.xy_norm - self.xy_desired_norm


@dataclass
class _Features:
    """Per-feature state; row i is one feature. Compacted (rows removed) as features die."""

    ids: np.ndarray        # (N,) int64
    pts: np.ndarray        # (N, 1, 2) float32 current processing px
    xy: np.ndarray         # (N, 2) float64 current normalized (undistorted pts)
    anchor: np.ndarray     # (N, 3, 2) float64 reference-frame normalized: the feature, and the
                           # points 1 px right and 1 px down of it in its birth frame
    G: np.ndarray          # (N, 2, P*P) float32 Hessian^-1 * zero-mean template gradient
    b0: np.ndarray         # (N, 2) float32 G . template
    T: np.ndarray          # (N, P*P) float32 zero-mean template
    T_norm: np.ndarray     # (N,) float32 |T|
    born: np.ndarray       # (N,) int64 update count at birth (features of the reference: older)
    J: np.ndarray          # (N, 2, 2) float32 local map birth patch -> previous frame, px/px

    @property
    def n(self) -> int:
        return int(self.ids.shape[0])

    def keep(self, mask: np.ndarray) -> "_Features":
        if mask.all():
            return self
        return _Features(*(getattr(self, f.name)[mask] for f in dataclasses.fields(self)))

    @staticmethod
    def empty(p2: int) -> "_Features":
        return _Features(np.zeros(0, np.int64), np.zeros((0, 1, 2), np.float32),
                         np.zeros((0, 2)), np.zeros((0, 3, 2)), np.zeros((0, 2, p2), np.float32),
                         np.zeros((0, 2), np.float32), np.zeros((0, p2), np.float32),
                         np.zeros(0, np.float32), np.zeros(0, np.int64),
                         np.zeros((0, 2, 2), np.float32))

    def concat(self, other: "_Features") -> "_Features":
        return _Features(*(np.concatenate([getattr(self, f.name), getattr(other, f.name)])
                           for f in dataclasses.fields(self)))


def _warn_if_aspect_differs(camera: CameraModel, capture_size: tuple[int, int]) -> None:
    ca = camera.width / camera.height
    ka = capture_size[0] / capture_size[1]
    if abs(ca - ka) > 0.01 * ka:
        log.warning("calibration %dx%d and capture %dx%d differ in aspect ratio: K is "
                    "scaled anisotropically, which is right only for a binned sensor mode",
                    camera.width, camera.height, *capture_size)


def _lk_params(cfg: TrackerConfig) -> tuple[dict, dict, dict]:
    """cv2.calcOpticalFlowPyrLK arguments of the three passes (see FeatureTracker._flow): the
    full search (``tracker.pyramid_levels``), the predicted pass (``tracker.predicted_levels``,
    from the prediction) and the backward check (base level, from the original positions)."""
    w = cfg.window_px
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.max_iterations, cfg.epsilon)
    full = dict(winSize=(w, w), maxLevel=cfg.pyramid_levels, criteria=criteria)
    predicted = dict(winSize=(w, w), maxLevel=cfg.predicted_levels, criteria=criteria,
                     flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    backward = dict(winSize=(w, w), maxLevel=0, criteria=criteria,
                    flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    return full, predicted, backward


class FeatureTracker:
    """Tracks corners frame to frame and holds the reference (desired) view.

    ``camera``: the calibration (any size; scaled to the capture size by the width/height
    ratios, then to the processing size). ``capture_size``: (width, height) of the frames
    given to :meth:`update`. Before :meth:`lock` the tracker runs with a floating reference
    (features are tracked and replenished so the controller can see whether there is enough
    texture to lock; ``locked`` is False); after a total loss it re-detects. Once locked the
    reference is only changed by :meth:`relock` (counted) or dropped by :meth:`unlock`.
    """

    def __init__(self, camera: CameraModel, capture_size: tuple[int, int],
                 processing: ProcessingConfig, detector: DetectorConfig,
                 tracker: TrackerConfig):
        self.cfg = tracker
        self.det_cfg = detector
        self.down = Downsampler(capture_size, (processing.width, processing.height),
                                processing.downsample)
        self.camera_capture = camera.scaled_to(*self.down.capture_size)
        self.camera = self.camera_capture.scaled_to(*self.down.processing_size,
                                                    pixel_offset=self.down.pixel_offset)
        _warn_if_aspect_differs(camera, self.down.capture_size)
        self.detector = CornerDetector(detector, self.down.processing_size)
        self._lk_fw, self._lk_predicted, self._lk_bw = _lk_params(tracker)
        # crop margin of the base-level passes (processing px, see _lk_pass): half a window,
        # its bilinear and derivative neighbours, and 8 px for LK's own steps
        self._crop_margin = tracker.window_px // 2 + 2 + 8
        self._f_proc = math.sqrt(self.camera.fx * self.camera.fy)
        self._usac = self._usac_params(tracker.ransac_threshold_px)
        self._usac_fine = self._usac_params(tracker.refine_threshold_px)
        self._init_patch_grid(tracker.refine_patch_px)
        self._feat = _Features.empty(self._patch ** 2)
        self._next_id = 0
        self._prev: np.ndarray | None = None
        self._H_ref2cur = np.eye(3)
        self._locked = False
        self._locks = 0
        self._relocks = 0
        self._last: TrackResult | None = None
        self._last_index = -1
        self._frame_no = 0
        # frame-to-frame image motion of the last frame (similarity 2x3, processing px): the
        # prediction of the next LK pass; None when unknown (first frame, after a failure)
        self._motion: np.ndarray | None = None
        self._predictable = True   # False after a frame whose motion was a jerk
        self.retracks = 0         # frames in which tracks lost by the predicted pass were re-searched

    def _init_patch_grid(self, p: int) -> None:
        """Patch refinement: side P = ``p`` pixels, grid offsets centred on the feature, and
        the margin (processing px) features must keep from the image border."""
        if p in (1, 2):
            raise VisionError(f"tracker.refine_patch_px: expected 0 (off) or at least 3, got {p}")
        self._patch = p
        r = (p - 1) / 2.0
        g = np.arange(p, dtype=np.float32) - r
        gu, gv = np.meshgrid(g, g)
        # homogeneous grid offsets (P*P, 3): (u, v, 1)
        self._gridh = np.stack([gu.ravel(), gv.ravel(), np.ones(p * p, np.float32)], 1)
        self._M = np.empty((0, 2, 3), np.float32)
        # the same grid with a one-pixel border, row-major (P+2)^2 offsets, for the templates
        gb = np.arange(p + 2, dtype=np.float32) - (r + 1)
        gbu, gbv = np.meshgrid(gb, gb)
        self._grid_border = np.stack([gbu.ravel(), gbv.ravel()], 1)
        self._margin = max(r + 2.0, 2.0)
        pw, ph = self.down.processing_size
        self._bounds = (self._margin, self._margin, pw - 1 - self._margin, ph - 1 - self._margin)

    def _usac_params(self, threshold_px: float) -> Any:
        p = cv2.UsacParams()
        p.threshold = threshold_px / self._f_proc       # normalized units
        p.confidence = 0.999
        p.maxIterations = 500
        p.final_polisher = cv2.LSQ_POLISHER
        p.randomGeneratorState = _USAC_SEED
        return p

    @classmethod
    def from_config(cls, cfg: Config, camera: CameraModel | None = None) -> "FeatureTracker":
        """Tracker for ``cfg`` (calibration file loaded unless ``camera`` is given)."""
        camera = camera or load_calibration(cfg.calibration.file)
        return cls(camera, (cfg.camera.width, cfg.camera.height), cfg.processing, cfg.detector,
                   cfg.tracker)

    # ------------------------------------------------------------------------- public
    @property
    def locked(self) -> bool:
        return self._locked

    @property
    def locks(self) -> int:
        return self._locks

    @property
    def relocks(self) -> int:
        return self._relocks

    @property
    def last(self) -> TrackResult | None:
        """The result of the latest update (or lock)."""
        return self._last

    def update(self, frame: Frame | np.ndarray) -> TrackResult:
        """Track one capture frame; returns its features (see :class:`TrackResult`).

        The tracker keeps the (processed) frame until the next call: when the processing
        size equals the capture size that is the caller's array, which must not be
        overwritten in place meanwhile (the sources here hand out a new array per frame).
        """
        t0 = time.perf_counter()
        image, index, t_cap = self._unpack(frame)
        self._frame_no += 1
        times = StageTimes()
        proc = self.down(image)
        t1 = time.perf_counter()
        times.downsample_ms = (t1 - t0) * 1e3
        n_new = 0
        H = None
        n_inl = 0
        if self._prev is None or self._feat.n == 0:
            if not self._locked:
                self._restart(proc)
            n_inl = self._feat.n
            H = np.eye(3) if n_inl else None
            self._prev = proc
            times.replenish_ms = (time.perf_counter() - t1) * 1e3
        else:
            H, n_inl, n_new = self._track(proc, times)
            self._prev = proc
        lost = n_inl < self.cfg.min_features
        if lost and not self._locked and self._feat.n < self.cfg.min_features:
            self._feat = _Features.empty(self._patch ** 2)   # floating: start over next frame
        times.total_ms = (time.perf_counter() - t0) * 1e3
        res = self._result(index, t_cap, H, n_inl, n_new, lost, times)
        self._last = res
        return res

    def lock(self) -> TrackResult:
        """Make the current view the reference: desired positions := current positions.

        Raises LockError when already locked (use relock), before the first frame, or with
        fewer than ``detector.min_acquire`` features even after detecting more.
        """
        if self._locked:
            raise LockError("already locked; call relock() to replace the reference")
        res = self._rebase()
        self._locks += 1
        self._locked = True
        return self._replace_last(res)

    def relock(self) -> TrackResult:
        """Replace the reference by the current view (explicit, counted in ``relocks``).

        Works locked or not; raises LockError like :meth:`lock` and then changes nothing.
        """
        res = self._rebase()
        self._relocks += 1
        self._locked = True
        return self._replace_last(res)

    def relock_to(self, H_ref_to_new: np.ndarray) -> TrackResult:
        """Replace the reference by the view the homography ``H_ref_to_new`` (normalized
        coordinates, old reference -> new) maps it to: every desired position moves through
        it (counted in ``relocks``). A slew ends this way on the view it planned to reach,
        not on wherever the hand had the camera at that frame (docs/modes.md).

        Needs a locked reference and a tracked frame; raises LockError otherwise.
        """
        if not self._locked or self._last is None or self._feat.n == 0:
            raise LockError("relock_to needs a locked reference and tracked features")
        G = np.asarray(H_ref_to_new, float)
        if G.shape != (3, 3) or not np.isfinite(G).all() or abs(np.linalg.det(G)) < 1e-12:
            raise LockError("relock_to: expected a finite, invertible 3x3 homography")
        f = self._feat
        f.anchor = homography_transform(G, f.anchor.reshape(-1, 2)).reshape(-1, 3, 2)
        H = self._H_ref2cur @ np.linalg.inv(G)
        self._H_ref2cur = H / H[2, 2]
        self._relocks += 1
        last = self._last
        res = self._result(last.index, last.t_capture_s, self._H_ref2cur, last.n_inliers, 0,
                           last.lost, StageTimes())
        return self._replace_last(res)

    def unlock(self) -> None:
        """Drop the reference; tracking continues with a floating reference."""
        self._locked = False

    def desired_px(self, result: TrackResult | None = None) -> np.ndarray:
        """Desired positions s* of a result as capture-image pixels (N, 2), for overlays."""
        res = result or self._last
        if res is None or res.n == 0:
            return np.zeros((0, 2), np.float32)
        return self.camera_capture.project(res.xy_desired_norm).astype(np.float32)

    # ------------------------------------------------------------------------- internals
    def _unpack(self, frame: Frame | np.ndarray) -> tuple[np.ndarray, int, float]:
        if isinstance(frame, Frame):
            image, index, t_cap = frame.image, frame.index, frame.t_capture_s
        else:
            image, index, t_cap = frame, self._last_index + 1, float("nan")
        self._last_index = index
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 2:
            got = (f"{image.dtype} array of shape {image.shape}" if isinstance(image, np.ndarray)
                   else type(image).__name__)
            raise VisionError(f"frame {index}: expected a uint8 greyscale (height, width) image, "
                              f"got {got}")
        if (image.shape[1], image.shape[0]) != self.down.capture_size:
            raise VisionError(f"frame {index}: expected {self.down.capture_size[0]}x"
                              f"{self.down.capture_size[1]} (camera.width x camera.height), "
                              f"got {image.shape[1]}x{image.shape[0]}")
        return image, index, t_cap

    def _restart(self, proc: np.ndarray) -> None:
        """Floating reference := this frame; detect a fresh feature set."""
        self._feat = _Features.empty(self._patch ** 2)
        self._H_ref2cur = np.eye(3)
        self._motion = None
        pts = self.detector.detect(proc, self.det_cfg.max_corners)
        if len(pts):
            self._add(proc, pts, np.eye(3), reference=True)

    def _add(self, proc: np.ndarray, pts: np.ndarray, H_cur2ref: np.ndarray,
             reference: bool = False) -> int:
        """Add features at processing px ``pts`` (n, 2) of ``proc``; returns how many.

        ``reference``: they define the reference (no probation); else they are replenished
        ones, checked against the model for ``tracker.probation_frames`` before they vote.
        """
        pts = pts[self._inside(pts)]
        if len(pts) == 0:
            return 0
        if self._patch:
            G, b0, T, T_norm, ok = self._templates(proc, pts)
        else:
            m = len(pts)
            G, b0 = np.zeros((m, 2, 0), np.float32), np.zeros((m, 2), np.float32)
            T, T_norm, ok = np.zeros((m, 0), np.float32), np.ones(m, np.float32), np.ones(m, bool)
        pts = pts[ok]
        n = len(pts)
        if n == 0:
            return 0
        three = np.empty((n, 3, 2), np.float64)
        three[:, 0] = pts
        three[:, 1] = pts + (1.0, 0.0)
        three[:, 2] = pts + (0.0, 1.0)
        xy = self.camera.undistort_points(three.reshape(-1, 2)).reshape(n, 3, 2)
        anchor = homography_transform(H_cur2ref, xy)
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._next_id += n
        born = self._frame_no - (self.cfg.probation_frames if reference else 0)
        new = _Features(ids, pts.reshape(-1, 1, 2).astype(np.float32), xy[:, 0].copy(), anchor,
                        G[ok], b0[ok], T[ok], T_norm[ok], np.full(n, born, np.int64),
                        np.tile(np.eye(2, dtype=np.float32), (n, 1, 1)))
        self._feat = self._feat.concat(new)
        return n

    def _inside(self, p: np.ndarray) -> np.ndarray:
        x0, y0, x1, y1 = self._bounds
        return (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)

    def _sample(self, img: np.ndarray, c: np.ndarray, J: np.ndarray | None) -> np.ndarray:
        """Patches (n, P*P) float32 of ``img`` at centres c (n, 2) through local maps J (n,2,2).

        Sample k of patch i is at c_i + J_i g_k (g_k the patch grid): one GEMM builds the
        (P*P, n) remap map of all patches, one cv2.remap samples them (bilinear).
        """
        n = len(c)
        M = self._M if self._M.shape[0] == n else np.empty((n, 2, 3), np.float32)
        self._M = M
        if J is None:
            M[:, :, :2] = np.eye(2, dtype=np.float32)
        else:
            M[:, :, :2] = J
        M[:, :, 2] = c
        # (the map as one row: each sample depends on its own coordinates only, and remap
        # runs ~8 % faster on a 1 x (P*P n) map than on a (P*P) x n one, same output)
        m = (self._gridh @ M.reshape(2 * n, 3).T).reshape(1, -1, 2)
        s = cv2.remap(img, m, None, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE).reshape(-1, n)
        # (C order: s.T.astype kept the transposed layout, and the refinement's products on
        # it cost ~8 us more per frame)
        return np.ascontiguousarray(s.T, dtype=np.float32)

    def _templates(self, proc: np.ndarray, pts: np.ndarray):
        """Birth templates for the inverse-compositional refinement."""
        # one (P+2) x (P+2) sample per feature: the patch and its central differences
        n, p = len(pts), self._patch
        c = pts.astype(np.float32)
        m = (c[:, None, :] + self._grid_border[None]).astype(np.float32)
        big = cv2.remap(proc, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        big = big.reshape(n, p + 2, p + 2).astype(np.float32)
        T = np.ascontiguousarray(big[:, 1:-1, 1:-1]).reshape(n, -1)
        gx = (0.5 * (big[:, 1:-1, 2:] - big[:, 1:-1, :-2])).reshape(n, -1)
        gy = (0.5 * (big[:, 2:, 1:-1] - big[:, :-2, 1:-1])).reshape(n, -1)
        T -= T.mean(1, keepdims=True)
        gx -= gx.mean(1, keepdims=True)
        gy -= gy.mean(1, keepdims=True)
        a, b, d = (gx * gx).sum(1), (gx * gy).sum(1), (gy * gy).sum(1)
        det = a * d - b * b
        # smallest eigenvalue per pixel of the patch's structure tensor
        lam = 0.5 * (a + d - np.sqrt(np.maximum((a - d) ** 2 + 4 * b * b, 0))) / T.shape[1]
        ok = (lam > _MIN_PATCH_EIGEN) & (det > 0)
        det = np.where(ok, det, 1.0)
        inv = np.stack([np.stack([d, -b], 1), np.stack([-b, a], 1)], 1) / det[:, None, None]
        grad = np.stack([gx, gy], 1)                                   # (n, 2, P*P)
        G = np.matmul(inv.astype(np.float32), grad)                    # (n, 2, P*P)
        b0 = np.matmul(G, T[:, :, None])[:, :, 0]
        T_norm = np.sqrt((T * T).sum(1))
        return G, b0, T, T_norm, ok

    def _fit(self, f: _Features, cur_xy: np.ndarray, params: Any,
             threshold_px: float) -> tuple[np.ndarray | None, np.ndarray]:
        """RANSAC homography reference -> current of normalized points; (H, inlier mask).

        Only features past their probation vote (unless fewer than ``tracker.min_features``
        are): replenished features, e.g. corners on the edge of an occluder that does not
        move with the scene, must not outvote the established ones. Every feature is then
        classified by its reprojection error against the model.
        """
        n = f.n
        if n < 4:
            return None, np.zeros(n, bool)
        ref_xy = f.anchor[:, 0]
        # (the usual frame: every feature past its probation, one call to know it)
        if int(f.born.max()) <= self._frame_no - self.cfg.probation_frames:
            voters, nv = None, n
        else:
            voters = (self._frame_no - f.born) >= self.cfg.probation_frames
            nv = int(voters.sum())
        if nv == n or nv < max(4, self.cfg.min_features):
            H, mask = cv2.findHomography(ref_xy, cur_xy, params)
            if H is None or mask is None or not np.isfinite(H).all():
                return None, np.zeros(n, bool)
            if nv == n or H is None:
                return H, mask.ravel().astype(bool)
        else:
            H, mask = cv2.findHomography(ref_xy[voters], cur_xy[voters], params)
            if H is None or not np.isfinite(H).all():
                return None, np.zeros(n, bool)
        err = homography_transform(H, ref_xy) - cur_xy
        return H, np.hypot(err[:, 0], err[:, 1]) * self._f_proc <= threshold_px

    def _track(self, proc: np.ndarray, times: StageTimes) -> tuple[np.ndarray | None, int, int]:
        cfg = self.cfg
        f = self._feat
        t0 = time.perf_counter()
        p0 = f.pts
        q, good = self._flow(proc, p0)
        t1 = time.perf_counter()
        times.flow_ms = (t1 - t0) * 1e3
        # (nothing dropped, the usual case: no copies)
        if not good.all():
            f = f.keep(good)
            q = q[good]
        if self._patch:
            # refine every LK track against its birth patch, through the local warps of the
            # previous frame's homography turned by this frame's image rotation and scale (only
            # the patch shape depends on them; the translation comes from LK)
            A = np.eye(2) if self._motion is None else self._motion[:, :2]
            c, ncc = self._refine(proc, f, q, self._H_ref2cur, A)
            ok = (ncc >= cfg.min_ncc) & self._inside(c)
            if not ok.all():
                f = f.keep(ok)
                c = c[ok]
            t2 = time.perf_counter()
            times.refine_ms = (t2 - t1) * 1e3
            # (float64 once: the homography fit and the features' state both take it)
            xy = self.camera.undistort_points(c).astype(np.float64)
            H, inl = self._fit(f, xy, self._usac_fine, cfg.refine_threshold_px)
            times.model_ms = (time.perf_counter() - t2) * 1e3
        else:
            inside = self._inside(q)
            f = f.keep(inside)
            c = q = q[inside]
            xy = self.camera.undistort_points(q).astype(np.float64)
            H, inl = self._fit(f, xy, self._usac, cfg.ransac_threshold_px)
            times.model_ms = (time.perf_counter() - t1) * 1e3
        if H is None:
            f.pts = c.reshape(-1, 1, 2).astype(np.float32)
            f.xy = xy
            self._feat = f
            self._motion = None               # no model this frame: search afresh next frame
            return None, 0, 0
        if inl.all():
            # (the usual frame: this frame's own arrays become the state, no copies)
            f.pts = c.reshape(-1, 1, 2).astype(np.float32, copy=False)
            f.xy = xy
        else:
            f = f.keep(inl)
            f.pts = c[inl].reshape(-1, 1, 2).astype(np.float32, copy=False)   # (c[inl]: a copy)
            f.xy = xy[inl]
        self._feat = f
        self._H_ref2cur = H
        n_inl = f.n
        n_new = 0
        if n_inl >= cfg.min_features and f.n < cfg.redetect_below:
            t5 = time.perf_counter()
            if not self._locked:
                self._rebase_to_current()     # keep the floating reference near the view
            n_new = self._replenish(proc)
            times.replenish_ms = (time.perf_counter() - t5) * 1e3
        return self._H_ref2cur, n_inl, n_new

    def _flow(self, proc: np.ndarray, p0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """LK from the previous frame with the forward-backward check: the tracked positions
        (n, 2) float32 of p0 (n, 1, 2) and which of them passed (n,) bool. Updates the
        frame-to-frame motion estimate ``_motion`` from the passed tracks.

        With ``tracker.predict`` and a motion estimate, LK starts where the last frame's
        motion carries each feature (constant velocity) and searches only
        ``tracker.predicted_levels`` levels: the usual residual motion of a stabilised view
        is a pixel or two, and each pyramid level skipped saves its resampling and
        per-point iterations (0 instead of 3 levels: the flow stage 0.33 -> 0.19 ms here). Tracks that
        fail there (a jerk, an occlusion edge) are searched again from their old positions
        on the full ``tracker.pyramid_levels``, so the trackable motion is that of the full
        pyramid either way.
        """
        motion = self._motion if self.cfg.predict and self._predictable else None
        self._predictable = True
        if motion is None:
            q, good = self._lk_pass(proc, p0, None, self._lk_fw)
        else:
            init = cv2.transform(p0, motion)                  # (n, 1, 2) float32
            # (a copy: OpenCV writes the result into the initial positions it is given)
            q, good = self._lk_pass(proc, p0, init.copy(), self._lk_predicted)
            init = init.reshape(-1, 2)
            if not good.all():
                # the lost ones (an occlusion edge, a feature leaving the image, or a jerk) are
                # searched again from their old positions on the full pyramid
                kept, lost = np.flatnonzero(good), np.flatnonzero(~good)
                q_l, good_l = self._lk_pass(proc, p0[lost], None, self._lk_fw)
                q[lost], good[lost] = q_l, good_l
                self.retracks += 1
                if self._prediction_was_off(p0[lost].reshape(-1, 2)[good_l], q_l[good_l],
                                            init[lost][good_l]):
                    # a jerk: the re-found tracks moved elsewhere than predicted, so the
                    # predicted pass's survivors may be wrong but self-consistent (LK stuck at
                    # the prediction, its backward check started at the answer): they are
                    # searched again too, and the jerk is no velocity to carry on
                    q[kept], good[kept] = self._lk_pass(proc, p0[kept], None, self._lk_fw)
                    self._predictable = False
        if good.all():                # (no copies of the usual case's arrays)
            self._motion = similarity_2x3(p0.reshape(-1, 2), q, self.cfg.ransac_threshold_px)
        else:
            self._motion = similarity_2x3(p0.reshape(-1, 2)[good], q[good],
                                          self.cfg.ransac_threshold_px)
        return q, good

    def _prediction_was_off(self, p_from: np.ndarray, q_found: np.ndarray,
                            predicted: np.ndarray) -> bool:
        """Whether the tracks the full search re-found (from p_from (n, 2) to q_found (n, 2))
        moved together, elsewhere than ``predicted`` (n, 2): a jerk. The evidence must be a
        common motion (a RANSAC similarity of at least _JERK_MIN_TRACKS of them) whose
        inliers lie, in the median, more than ``tracker.fb_threshold_px`` from their
        predictions. A few incoherent ones (tracks an occluder hides, matched anywhere) are
        no evidence: the prediction holds."""
        if len(q_found) < _JERK_MIN_TRACKS:
            return False
        M = similarity_2x3(p_from, q_found, self.cfg.ransac_threshold_px)
        if M is None:
            return False
        inl = np.abs(p_from @ M[:, :2].T + M[:, 2] - q_found).max(1) <= self.cfg.ransac_threshold_px
        if np.count_nonzero(inl) < max(_JERK_MIN_TRACKS, len(q_found) // 2):
            return False
        off = np.abs(q_found[inl] - predicted[inl]).max(1)
        return float(np.median(off)) > self.cfg.fb_threshold_px

    def _lk_pass(self, proc: np.ndarray, p0: np.ndarray, init: np.ndarray | None,
                 params: dict) -> tuple[np.ndarray, np.ndarray]:
        """One LK forward pass (``params``, from ``init`` when given) and its backward check on
        the base level, started at the original positions: a correct forward track leaves
        nothing to search for, a wrong one does not converge back."""
        if p0.size == 0:
            # (all predicted tracks lost after a jerk: nothing kept to search again) OpenCV
            # returns None for no points, and the backward pass would raise on it
            return np.zeros((0, 2), np.float32), np.zeros(0, bool)
        prev = self._prev
        if init is not None and params["maxLevel"] == 0:
            # A base-level pass (the predicted one) on the images cropped to the tracks' box:
            # each LK call computes the derivatives and a bordered copy of the whole image
            # given, about half its cost at 320x240 for 100 points, and only the windows are
            # ever read. The margin keeps each window (with its bilinear and derivative
            # neighbours) inside the crop, so the maths is the full image's. The forward pass
            # keeps the origin (its results are the tracks, bit for bit the full image's: a
            # shift would change LK's float32 round-off, and the closed loop amplifies that);
            # the backward pass, whose result only decides the check, is cropped on all
            # sides. A track that leaves the crop is lost, and searched again on the full
            # pyramid as a lost one is (see _flow).
            x0, y0, w0, h0 = cv2.boundingRect(p0)
            x1, y1, w1, h1 = cv2.boundingRect(init)
            m = self._crop_margin
            xb = min(max(x0 + w0, x1 + w1) + m, proc.shape[1])
            yb = min(max(y0 + h0, y1 + h1) + m, proc.shape[0])
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev[:yb, :xb], proc[:yb, :xb], p0, init,
                                                 **params)
            xa, ya = max(min(x0, x1) - m, 0), max(min(y0, y1) - m, 0)
            off = np.array((xa, ya), np.float32)
            pc = p0 - off
            pb, st_b, _ = cv2.calcOpticalFlowPyrLK(proc[ya:yb, xa:xb], prev[ya:yb, xa:xb],
                                                   p1 - off, pc.copy(), **self._lk_bw)
            pb -= pc
        else:
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, proc, p0, init, **params)
            pb, st_b, _ = cv2.calcOpticalFlowPyrLK(proc, prev, p1, p0.copy(), **self._lk_bw)
            pb -= p0
        fb = np.abs(pb, out=pb).reshape(-1, 2).max(1)
        good = (st.ravel() == 1) & (st_b.ravel() == 1) & (fb < self.cfg.fb_threshold_px)
        return p1.reshape(-1, 2), good

    def _refine(self, proc: np.ndarray, f: _Features, q: np.ndarray, H: np.ndarray,
                A: np.ndarray):
        """Inverse-compositional translation refinement of all features of ``f`` from q.

        The local map birth patch -> current image of feature i is ``A J_i``: J_i (kept in
        ``f.J``) maps birth-patch pixels to the previous frame, A (2x2) is the frame-to-frame
        image rotation and scale. Every ``_J_REFRESH_FRAMES`` frames J_i is recomputed from the
        homography H of the previous frame (undistort, birth -> reference, H, distort: finite
        differences of three points per feature), in between it is carried along by A.
        Updates ``f.J``; returns (refined centres (n, 2) processing pixels, NCC with the birth
        patch (n,)).
        """
        n = f.n
        if n == 0:
            return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
        if self._frame_no % _J_REFRESH_FRAMES == 0:
            a = homography_transform(H, f.anchor.reshape(-1, 2))
            pa = self.camera.project(a).reshape(n, 3, 2)
            J = np.empty((n, 2, 2), np.float32)
            J[:, :, 0] = pa[:, 1] - pa[:, 0]          # d px_prev / d px_birth, x column
            J[:, :, 1] = pa[:, 2] - pa[:, 0]
        else:
            J = f.J
        J = np.matmul(A.astype(np.float32), J)
        f.J = J
        c = q.astype(np.float32, copy=False)     # (q: this frame's own array, refined in place)
        for _ in range(self.cfg.refine_iterations):
            S = self._sample(proc, c, J)
            d = np.matmul(f.G, S[:, :, None])[:, :, 0] - f.b0   # step in birth-patch pixels
            c -= np.einsum("nij,nj->ni", J, d)      # J d (the matmul's bits, 5.4 -> 3.5 us)
        # NCC of the last sampled patch (before its final, sub-pixel step); T is zero-mean.
        # (The row sums by einsum: 10 -> 7 us against S.sum(1) here; the samples are whole
        # grey levels, remap of uint8, so the sum is exact in float32 in any order.)
        m = S.shape[1]
        ssum = np.einsum("ij->i", S)
        var = np.einsum("ij,ij->i", S, S) - ssum * ssum / m
        ncc = np.einsum("ij,ij->i", S, f.T) / np.maximum(np.sqrt(np.maximum(var, 0)) * f.T_norm,
                                                          1e-6)
        return c, ncc

    def _mapping_for_new(self) -> np.ndarray:
        """Reference -> current map that gives new features their desired positions.

        The frame's homography, unless the rotation-and-zoom model explains the features as
        well (RMS within ``_MODEL_SELECT_MARGIN_PX``): then that one, whose 4 degrees of
        freedom extrapolate to image parts without features (e.g. just uncovered after an
        occlusion) where the 8 of a homography amplify the measurement noise ~20x.
        """
        f, H = self._feat, self._H_ref2cur
        if f.n < 8:
            return H
        err = homography_transform(H, f.anchor[:, 0]) - f.xy
        rms_h = float(np.sqrt((err ** 2).sum(1).mean()))
        try:
            M, rms_m = fit_rotation_zoom(f.anchor[:, 0], f.xy, H)
        except np.linalg.LinAlgError:
            return H
        if (rms_m - rms_h) * self._f_proc <= _MODEL_SELECT_MARGIN_PX:
            return M
        return H

    def _replenish(self, proc: np.ndarray) -> int:
        f = self._feat
        want = self.det_cfg.max_corners - f.n
        if want <= 0:
            return 0
        pts = self.detector.detect(proc, want, f.pts.reshape(-1, 2))
        if len(pts) == 0:
            return 0
        return self._add(proc, pts, np.linalg.inv(self._mapping_for_new()))

    def _rebase(self) -> TrackResult:
        if self._prev is None or self._last is None:
            raise LockError("no frame tracked yet; call update() first")
        f = self._feat
        proc = self._prev
        if f.n < self.det_cfg.min_acquire:
            # too few features (e.g. lost): detect a fresh set in the current frame; on
            # failure everything stays as it was (the old reference is not dropped silently)
            saved = (self._feat, self._next_id)
            self._feat = _Features.empty(self._patch ** 2)
            pts = self.detector.detect(proc, self.det_cfg.max_corners)
            if len(pts):
                self._add(proc, pts, np.eye(3), reference=True)
            f = self._feat
            if f.n < self.det_cfg.min_acquire:
                self._feat, self._next_id = saved
                raise LockError(f"{f.n} features in the detection region, need "
                                f"detector.min_acquire = {self.det_cfg.min_acquire}")
        else:
            self._rebase_to_current()
            f.born[:] = self._frame_no - self.cfg.probation_frames   # all define the reference
        self._H_ref2cur = np.eye(3)
        last = self._last
        return self._result(last.index, last.t_capture_s, np.eye(3), f.n, 0, False,
                            StageTimes())

    def _rebase_to_current(self) -> None:
        """Reference := the current view: anchors mapped through ref -> cur and centred on the
        measured positions, so every desired position becomes the current one."""
        f = self._feat
        a = homography_transform(self._H_ref2cur, f.anchor.reshape(-1, 2)).reshape(-1, 3, 2)
        f.anchor = a - a[:, :1] + f.xy[:, None, :]
        self._H_ref2cur = np.eye(3)

    def _replace_last(self, res: TrackResult) -> TrackResult:
        res = dataclasses.replace(res, locked=True, locks=self._locks, relocks=self._relocks)
        self._last = res
        return res

    def _result(self, index: int, t_cap: float, H_ref2cur: np.ndarray | None, n_inl: int,
                n_new: int, lost: bool, times: StageTimes) -> TrackResult:
        f = self._feat
        p = f.pts.reshape(-1, 2)
        H = None
        if H_ref2cur is not None:
            # (cv2.invert: the same LU inverse as np.linalg.inv at a fifth of the call cost)
            ok, H = cv2.invert(H_ref2cur, flags=cv2.DECOMP_LU)
            H = H / H[2, 2] if ok and H[2, 2] != 0 else None
        return TrackResult(index=index, t_capture_s=t_cap, ids=f.ids.copy(), xy_norm=f.xy.copy(),
                           xy_desired_norm=f.anchor[:, 0].copy(), px=self.down.to_capture(p),
                           H_cur_to_ref=H, n_inliers=int(n_inl), n_new=int(n_new),
                           locked=self._locked, lost=bool(lost), locks=self._locks,
                           relocks=self._relocks, times=times)
