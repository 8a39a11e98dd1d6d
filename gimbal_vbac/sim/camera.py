"""The simulated camera: renders the scene through K and lens distortion, on a virtual clock
(deterministic, for tests and the default simulation) or in real time (a FrameSource thread).

Rendering (``Renderer.render_pose``)
------------------------------------
Once, at construction: the undistorted normalized ray (x_n, y_n, 1) of every pixel centre of
the *distorted* image (cv2.undistortPoints iterated to convergence, then checked by
re-projecting with cv2.projectPoints; ``CameraRays.inverse_map_error_px`` is the worst
round-trip error, ~1e-5 px). Per frame: for a camera at o_w with orientation R_wc every
wall of the scene cube (see scene.py) is a plane, so pixel -> texture coordinates is one
3x3 homography per wall applied to those rays (cv2.perspectiveTransform), and the texture is
sampled with cv2.remap (bilinear, BORDER_REFLECT = mirror tiling). When the view spans more
than one wall, each pixel takes the wall its ray hits first (largest (n.d)/(D - n.o), a
linear function of the ray, so the seams are straight lines in the undistorted image).

Time and latency (``VirtualCamera``, ``SimCamera``)
---------------------------------------------------
Frame k is exposed at ``t_exposure = k / fps`` (the middle of the exposure; without motion
blur the image is the world at exactly that instant; with blur it averages
``BLUR_SUBSAMPLES`` renders evenly spread over ``[t_exposure - T_e/2, t_exposure + T_e/2]``,
T_e = camera.exposure_us, or half a frame period when that is null). It is handed to the
controller ``latency_s = sim.latency_frames / fps`` later::

    Frame.t_capture_s = t_exposure + latency_s

so a frame stamped t shows the world (base and true servo angles) at t - latency_s, exactly
like a real camera whose driver stamps frames when it hands them over. Newest frame only:
a frame superseded by a newer delivered one before anyone read it is counted as dropped
(and, on the virtual clock, never rendered).

Sensor noise: additive Gaussian, sigma = ``sim.noise_sigma`` grey levels, rounded and
saturated to uint8. For speed the samples come from a seeded pool of 4 frames' worth of
N(0, sigma^2) values read at a per-frame offset hashed from (seed, frame index): every pixel
is independent of its neighbours, and of the same pixel in other frames in all but the
rare case of two offsets lying within one frame of each other (the frames still differ
then). No global RNG is touched.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Optional

import cv2
import numpy as np

from ..camera.frames import Frame, SourceError, SourceStats
from .scene import WALLS, Scene

__all__ = ["CameraRays", "Renderer", "NoisePool", "VirtualCamera", "SimCamera", "CameraTiming",
           "load_calibration_file", "BLUR_SUBSAMPLES"]

#: Renders averaged for one motion-blurred frame.
BLUR_SUBSAMPLES = 5

# A wall whose hit score on some sample ray is within this fraction of the best wall's is
# treated as possibly visible (the sample rays are 8-32 px apart, the score changes by far
# less than this between them).
_WALL_MARGIN = 0.1
_EPS_T = 1e-9  # s, tolerance when comparing virtual times computed from frame indices


def load_calibration_file(path: str, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(K (3, 3), dist (n,)) of a calibration file, K scaled to width x height.

    Uses gimbal_vbac.camera.model (OpenCV FileStorage or ROS camera_info YAML; fx, cx scaled
    by the width ratio and fy, cy by the height ratio, docs/vision.md) when present,
    else reads OpenCV FileStorage directly with the same scaling. Raises ValueError (one
    line naming the file).
    """
    try:
        from ..camera.model import load_calibration
    except ImportError:  # pragma: no cover - camera.model is part of the package
        load_calibration = None
    if load_calibration is not None:
        cam = load_calibration(path)
        if (cam.width, cam.height) != (width, height):
            cam = cam.scaled_to(width, height)
        return np.array(cam.K, float), np.array(cam.dist, float).ravel()
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise ValueError(f"{path}: cannot open calibration file")
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        cw = fs.getNode("image_width").real()
        ch = fs.getNode("image_height").real()
    finally:
        fs.release()
    if K is None or K.shape != (3, 3):
        raise ValueError(f"{path}: calibration has no 3x3 camera_matrix")
    if not (cw > 0 and ch > 0):
        raise ValueError(f"{path}: calibration has no image_width/image_height")
    K = K.astype(float)
    K[0, :] *= width / cw
    K[1, :] *= height / ch
    return K, (np.zeros(0) if dist is None else dist.astype(float).ravel())

@functools.lru_cache(maxsize=4)
def _pixel_rays(K: tuple, dist: tuple, width: int, height: int) -> tuple[np.ndarray, float]:
    """Undistorted normalized rays (H*W, 1, 2) float64 of every pixel centre, and the worst
    pixel round-trip error (px) of the inversion. Cached (read-only result): the inversion
    of 300k points takes a few hundred ms."""
    Km = np.array(K, float).reshape(3, 3)
    dm = np.array(dist, float)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    pix = np.stack([xs, ys], -1).reshape(-1, 1, 2)

    def project(xy):
        pts = np.column_stack([xy, np.ones(len(xy))])
        return cv2.projectPoints(pts, np.zeros(3), np.zeros(3), Km, dm)[0].reshape(-1, 2)

    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    norm = cv2.undistortPoints(pix, Km, dm, criteria=crit).astype(np.float64)
    # Newton polish against the forward model (any OpenCV distortion model), then check.
    for _ in range(3):
        err = project(norm[:, 0]) - pix[:, 0]
        if np.abs(err).max() < 1e-6:
            break
        h = 1e-6
        jx = (project(norm[:, 0] + [h, 0]) - pix[:, 0] - err) / h
        jy = (project(norm[:, 0] + [0, h]) - pix[:, 0] - err) / h
        det = jx[:, 0] * jy[:, 1] - jy[:, 0] * jx[:, 1]
        norm[:, 0, 0] -= (jy[:, 1] * err[:, 0] - jy[:, 0] * err[:, 1]) / det
        norm[:, 0, 1] -= (-jx[:, 1] * err[:, 0] + jx[:, 0] * err[:, 1]) / det
    err = float(np.abs(project(norm[:, 0]) - pix[:, 0]).max())
    norm.setflags(write=False)
    return norm, err


@dataclass
class CameraRays:
    """Pinhole + OpenCV distortion of the simulated camera, with per-pixel rays.

    K: (3, 3) px; dist: OpenCV distortion coefficients; width, height: px.
    """

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        self.K = np.asarray(self.K, float)
        self.dist = np.asarray(self.dist, float).ravel()
        H, W = self.height, self.width
        norm, self.inverse_map_error_px = _pixel_rays(tuple(self.K.ravel()), tuple(self.dist),
                                                      W, H)
        if not self.inverse_map_error_px < 1e-3:
            raise ValueError(f"camera model: the lens distortion cannot be inverted over the "
                             f"image (round-trip error {self.inverse_map_error_px:.3g} px)")
        #: (H*W, 1, 2) float32 undistorted normalized ray of every pixel centre.
        self.rays_xy = np.ascontiguousarray(norm.astype(np.float32))
        self.xn = np.ascontiguousarray(self.rays_xy[:, 0, 0].reshape(H, W))
        self.yn = np.ascontiguousarray(self.rays_xy[:, 0, 1].reshape(H, W))
        # Sample rays for deciding which walls are visible: the border every 8 px (linear
        # functions of the ray take their extremes on the border) and a 32 px interior grid.
        bx = np.r_[np.arange(0, W, 8), W - 1]
        by = np.r_[np.arange(0, H, 8), H - 1]
        border = np.concatenate([np.stack([bx, np.zeros_like(bx)], -1),
                                 np.stack([bx, np.full_like(bx, H - 1)], -1),
                                 np.stack([np.zeros_like(by), by], -1),
                                 np.stack([np.full_like(by, W - 1), by], -1)])
        gx, gy = np.meshgrid(np.arange(16, W, 32), np.arange(16, H, 32))
        grid = np.stack([gx.ravel(), gy.ravel()], -1)
        samp = np.concatenate([border, grid])
        xy = norm[samp[:, 1] * W + samp[:, 0], 0]
        #: (n, 3) homogeneous sample rays (x_n, y_n, 1).
        self.sample_rays = np.column_stack([xy, np.ones(len(xy))])
        bxy = norm[border[:, 1] * W + border[:, 0], 0]
        #: Bounding box of the image in undistorted normalized coordinates (x0, y0, x1, y1).
        self.norm_bounds = (bxy[:, 0].min(), bxy[:, 1].min(), bxy[:, 0].max(), bxy[:, 1].max())

    @classmethod
    def from_calibration(cls, path: str, width: int, height: int) -> "CameraRays":
        """Rays of the calibrated camera at width x height (K scaled to that size)."""
        K, dist = load_calibration_file(path, width, height)
        return cls(K, dist, width, height)

    def project_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalized (N, 2) -> distorted pixel (N, 2) coordinates."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        pts = np.column_stack([xy, np.ones(len(xy))])
        px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
        return px.reshape(-1, 2)

    def project_camera(self, X_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3) m -> (pixels (N, 2), visible (N,) bool).

        visible: in front of the camera and inside the image, judged on the undistorted
        normalized coordinates (so points far outside the field of view, where the
        distortion polynomial folds back, are not reported as visible).
        """
        X = np.asarray(X_c, np.float64).reshape(-1, 3)
        z = X[:, 2]
        front = z > 1e-9
        xy = X[:, :2] / np.where(front, z, 1.0)[:, None]
        x0, y0, x1, y1 = self.norm_bounds
        inside = front & (xy[:, 0] >= x0 - 0.05) & (xy[:, 0] <= x1 + 0.05) \
            & (xy[:, 1] >= y0 - 0.05) & (xy[:, 1] <= y1 + 0.05)
        px = np.full((len(X), 2), np.nan)
        if inside.any():
            px[inside] = self.project_normalized(xy[inside])
        vis = inside & (px[:, 0] >= -0.5) & (px[:, 0] <= self.width - 0.5) \
            & (px[:, 1] >= -0.5) & (px[:, 1] <= self.height - 0.5)
        vis &= np.isfinite(px).all(1)
        return px, vis


class Renderer:
    """Renders the scene cube through a CameraRays (see the module docstring)."""

    def __init__(self, camera: CameraRays, scene: Scene):
        self.camera = camera
        self.scene = scene
        self._offsets = scene.wall_offsets_px()
        self._n = np.array([w[1] for w in WALLS])
        self._u = np.array([w[2] for w in WALLS])
        self._v = np.array([w[3] for w in WALLS])
        #: Walls used by the last render (indices into scene.WALLS).
        self.last_walls: tuple[int, ...] = ()

    def _check_inside(self, o_w: np.ndarray) -> np.ndarray:
        o = np.asarray(o_w, float).reshape(3)
        if not np.all(np.abs(o) < self.scene.half_size_m):
            raise ValueError(f"camera centre {o} is outside the scene cube of half size "
                             f"{self.scene.half_size_m} m")
        return o

    def wall_homography(self, wall: int, R_wc: np.ndarray, o_w: np.ndarray) -> np.ndarray:
        """3x3 map from the homogeneous ray (x_n, y_n, 1) to homogeneous texture (col, row)."""
        n, u, v = self._n[wall], self._u[wall], self._v[wall]
        D, s = self.scene.half_size_m, self.scene.metres_per_px
        oc, orow = self._offsets[wall]
        dist = D - n @ o_w
        A = np.stack([((u @ o_w) * n + dist * u) / s + oc * n,
                      ((v @ o_w) * n + dist * v) / s + orow * n,
                      n])
        return A @ R_wc

    def wall_scores(self, R_wc: np.ndarray, o_w: np.ndarray) -> np.ndarray:
        """(6, 3) rows c_i with c_i . (x_n, y_n, 1) = 1 / (distance along the ray to wall i)."""
        denom = self.scene.half_size_m - self._n @ o_w
        return (self._n @ R_wc) / denom[:, None]

    def texture_map(self, R_wc: np.ndarray, o_w: np.ndarray) -> np.ndarray:
        """(H, W, 2) float32 texture coordinates of every pixel (the cv2.remap map)."""
        cam = self.camera
        R_wc = np.asarray(R_wc, float)
        o = self._check_inside(o_w)
        C = self.wall_scores(R_wc, o)
        g = cam.sample_rays @ C.T                    # (n_samples, 6)
        best = g.max(1, keepdims=True)
        near = (g >= (1 - _WALL_MARGIN) * best) & (g > 0)
        walls = tuple(int(i) for i in np.flatnonzero(near.any(0)))
        self.last_walls = walls
        H, W = cam.height, cam.width
        if len(walls) == 1:
            Hm = self.wall_homography(walls[0], R_wc, o)
            return cv2.perspectiveTransform(cam.rays_xy, Hm).reshape(H, W, 2)
        # Several walls: each pixel takes the wall its ray meets first (the largest score);
        # a running maximum with masked copies is several times faster than np.argmax.
        a, b, c = C[walls[0]]
        best = cv2.addWeighted(cam.xn, float(a), cam.yn, float(b), float(c))
        out = cv2.perspectiveTransform(cam.rays_xy, self.wall_homography(walls[0], R_wc, o))
        out = out.reshape(H, W, 2)
        for i in walls[1:]:
            a, b, c = C[i]
            score = cv2.addWeighted(cam.xn, float(a), cam.yn, float(b), float(c))
            mask = cv2.compare(score, best, cv2.CMP_GT)
            if not cv2.countNonZero(mask):
                continue
            mk = cv2.perspectiveTransform(cam.rays_xy, self.wall_homography(i, R_wc, o))
            cv2.copyTo(mk.reshape(H, W, 2), mask, out)
            cv2.max(best, score, dst=best)
        return out

    def render_pose(self, R_wc: np.ndarray, o_w: np.ndarray) -> np.ndarray:
        """Noise-free uint8 (H, W) image of a camera at o_w (m, world) with orientation R_wc."""
        mp = self.texture_map(R_wc, o_w)
        return cv2.remap(self.scene.texture, mp, None, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT)

    def project_world(self, X_w: np.ndarray, R_wc: np.ndarray, o_w: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> (pixels (N, 2), visible (N,)) for the camera pose.

        Ground truth: a point on a wall renders at exactly this pixel (up to the bilinear
        sampling of the texture). Occlusion is not checked (nothing occludes inside the cube).
        """
        X = np.asarray(X_w, float).reshape(-1, 3)
        X_c = (X - np.asarray(o_w, float).reshape(1, 3)) @ np.asarray(R_wc, float)
        return self.camera.project_camera(X_c)


class NoisePool:
    """Seeded Gaussian sensor noise added to uint8 frames (see the module docstring)."""

    POOL_FRAMES = 4

    def __init__(self, seed: int, sigma: float, shape: tuple[int, int]):
        self.sigma = float(sigma)
        self.shape = tuple(shape)
        self.seed = int(seed)
        n = shape[0] * shape[1]
        self._n = n
        if self.sigma > 0:
            rng = np.random.default_rng([self.seed, 0x4E53])  # 'NS': noise stream
            self._pool = rng.standard_normal(n * (self.POOL_FRAMES + 1), dtype=np.float32)
            self._pool *= np.float32(self.sigma)
        else:
            self._pool = None

    def offset(self, key: int) -> int:
        """Pool offset for a frame key (SplitMix64 hash of seed and key)."""
        z = (self.seed * 0x9E3779B97F4A7C15 + (key + 1) * 0xBF58476D1CE4E5B9) & (2**64 - 1)
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & (2**64 - 1)
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & (2**64 - 1)
        z ^= z >> 31
        return int(z % (self._n * self.POOL_FRAMES))

    def noise(self, key: int) -> Optional[np.ndarray]:
        """float32 (H, W) noise of frame ``key`` (a view into the pool), None if sigma == 0."""
        if self._pool is None:
            return None
        o = self.offset(key)
        return self._pool[o:o + self._n].reshape(self.shape)

    def apply(self, image: np.ndarray, key: int) -> np.ndarray:
        """image (uint8, or float32 grey levels) + noise, rounded and saturated to uint8."""
        nz = self.noise(key)
        if nz is None:
            if image.dtype == np.uint8:
                return image
            return np.clip(np.rint(image), 0, 255).astype(np.uint8)
        return cv2.add(image, nz, dtype=cv2.CV_8U)


JointState = Callable[[float], np.ndarray]


class CameraTiming:
    """When each frame reaches the controller, which frames are lost, and the exposure's
    brightness, as the plant's camera does it (deterministic for a seed).

    Frame k is exposed at k / fps and stamped ``latency_s`` + jitter (normal, sigma
    ``jitter_s``, truncated at 3 sigma) later, plus one frame period when it comes late;
    stamps never go backwards (the driver delivers in order). Drops come in bursts of 1-5
    frames with the plant's overall fraction. Auto exposure: about once a second the
    brightness gain steps by up to ``exposure_step`` (relative), within [0.7, 1.3]. Drawn
    frame by frame in index order (the cameras expose in order), from one seeded stream.
    """

    AE_STEPS_PER_S = 1.0
    BURST_MEAN = 3.0            # frames per drop burst (uniform 1-5)

    def __init__(self, plant, fps: float, seed: int):
        self.plant = plant
        self.fps = float(fps)
        self._rng = np.random.default_rng([int(seed), 0x4354])   # 'CT': camera timing stream
        self._k = -1
        self._last_capture = -math.inf
        self._drop_left = 0
        self._gain = 1.0
        # A burst (mean BURST_MEAN frames) starts only on a frame outside one: with start
        # probability a the dropped share is a B / (a B + 1 - a); a solves it for the plant's
        # fraction f (a ~ f / B while f is small).
        f = plant.drop_fraction
        self._burst_start = f / (self.BURST_MEAN * (1.0 - f) + f)
        self._trivial = (plant.jitter_s == 0 and plant.late_fraction == 0
                         and plant.drop_fraction == 0 and plant.exposure_step == 0)

    def next(self, k: int) -> tuple[float, bool, float]:
        """(t_capture_s, dropped, brightness gain) of frame k (called for k = 0, 1, 2, ...)."""
        if k != self._k + 1:
            raise ValueError(f"frame timings are drawn in order: expected frame {self._k + 1}, "
                             f"got {k}")
        self._k = k
        p = self.plant
        t = k / self.fps + p.latency_s
        if self._trivial:
            return t, False, 1.0
        rng = self._rng
        jitter, late, drop_start, ae, ae_step, burst = rng.random(6)
        if p.jitter_s > 0:
            t += p.jitter_s * float(np.clip(rng.standard_normal(), -3.0, 3.0))
        if late < p.late_fraction:
            t += 1.0 / self.fps
        t = max(t, self._last_capture + 1e-6, k / self.fps)
        self._last_capture = t
        dropped = False
        if self._drop_left > 0:
            self._drop_left -= 1
            dropped = True
        elif drop_start < self._burst_start:
            self._drop_left = int(burst * 5)          # this frame and 0-4 more
            dropped = True
        if p.exposure_step > 0 and ae < self.AE_STEPS_PER_S / self.fps:
            self._gain = float(np.clip(self._gain * (1.0 + p.exposure_step * (2 * ae_step - 1)),
                                       0.7, 1.3))
        return t, dropped, self._gain


@dataclass
class _Exposure:
    index: int
    t_exposure_s: float
    t_capture_s: float
    q_samples: list  # [(t_s, q_rad (3,))]: one, or BLUR_SUBSAMPLES with motion blur
    gain: float = 1.0   # brightness (auto exposure)


class VirtualCamera:
    """The simulated camera on a virtual clock: deterministic, as fast as the machine allows.

    ``world``: a SimWorld. Drive it with the simulation time; ``joint_state(t_s)`` returns
    the true joint angles (rad) at t_s (e.g. ``ServoPhysics.q_at``)::

        frame = cam.advance(t_now_s, servos.q_at)   # Frame or None

    Every frame whose exposure time is <= t_now is exposed (joint angles sampled then);
    the newest frame whose ``t_capture_s`` <= t_now is returned once (rendered lazily, so
    frames dropped unread cost nothing). ``unplugged = True`` simulates a vanished device:
    frames exposed meanwhile are lost and ``advance`` raises SourceError.
    """

    def __init__(self, world):
        self.world = world
        self.fps = float(world.fps)
        self.latency_s = float(world.latency_s)
        self.stats = SourceStats()
        self.unplugged = False
        self._next_index = 0
        self._pending: deque[_Exposure] = deque()
        self._last_index = -1
        self.timing = CameraTiming(world.plant.camera, self.fps, world.seed)
        self._next_timing = self.timing.next(0)

    @property
    def size(self) -> tuple[int, int]:
        return self.world.camera.width, self.world.camera.height

    def unplug(self) -> None:
        """Simulate a vanished device from now on (see the class docstring); the frames it
        had exposed but not delivered are lost with it."""
        self.unplugged = True
        self.stats.dropped += len(self._pending)
        self._pending.clear()

    def replug(self) -> None:
        self.unplugged = False

    def exposure_time(self, index: int) -> float:
        """Mid-exposure time of frame ``index`` (s)."""
        return index / self.fps

    def next_capture_time(self) -> float:
        """t_capture_s of the next frame that can still be delivered (s): the oldest exposed
        one waiting, else the next exposure's (after an unplug the frames between are gone)."""
        if self._pending:
            return self._pending[0].t_capture_s
        return self._next_timing[0]

    def advance(self, t_now_s: float, joint_state: JointState) -> Optional[Frame]:
        while self.exposure_time(self._next_index) <= t_now_s + _EPS_T:
            k = self._next_index
            t_capture, lost, gain = self._next_timing
            self._next_index += 1
            self._next_timing = self.timing.next(self._next_index)
            if self.unplugged:
                continue
            if lost:
                self.stats.dropped += 1
                continue
            self._pending.append(_Exposure(k, self.exposure_time(k), t_capture,
                                           self.world.joint_samples(self.exposure_time(k),
                                                                    joint_state), gain))
            self.stats.captured += 1
        if self.unplugged:
            self.stats.errors += 1
            raise SourceError("simulated camera unplugged")
        newest = None
        while self._pending and self._pending[0].t_capture_s <= t_now_s + _EPS_T:
            if newest is not None:
                self.stats.dropped += 1
            newest = self._pending.popleft()
        if newest is None:
            return None
        self._last_index = newest.index
        self.stats.delivered += 1
        img = self.world.render_samples(newest.q_samples, newest.index, gain=newest.gain)
        return Frame(img, newest.t_capture_s, newest.index)


class SimCamera:
    """The simulated camera in real time: a FrameSource (camera/frames.py) for demos and the UI.

    A thread exposes frame k at wall time ``t0 + k / fps`` (t0 = clock() at start(); the
    simulation time of the exposure is k / fps), renders it with the true joint angles
    ``joint_state(t_sim_s)``, and publishes it ``latency_s`` later with
    ``t_capture_s = t0 + k / fps + latency_s`` on ``clock`` (time.monotonic by default).
    Newest frame only. ``sim_time(t_mono)`` converts a clock reading to simulation time.
    ``joint_state`` may be replaced while running (e.g. by the app once its simulated
    servos exist).
    ``unplug()`` / ``replug()`` simulate a vanished device (read() and start() raise
    SourceError while unplugged; frames resume after replug).
    """

    def __init__(self, world, joint_state: JointState, clock: Callable[[], float] = time.monotonic):
        self.world = world
        self.joint_state = joint_state
        self.clock = clock
        self.fps = float(world.fps)
        self.latency_s = float(world.latency_s)
        self._stats = SourceStats()
        self._cond = threading.Condition()
        self._slot: Optional[Frame] = None
        self._last_read = -1
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._unplugged = False
        self._failure: Optional[str] = None
        self._started_once = False
        self._next_k = 0
        self.t0: Optional[float] = None

    @property
    def stats(self) -> SourceStats:
        return self._stats

    @property
    def size(self) -> tuple[int, int]:
        return self.world.camera.width, self.world.camera.height

    def sim_time(self, t_clock: float) -> float:
        """Simulation time (s) of a reading of ``clock``."""
        return t_clock - (self.t0 if self.t0 is not None else t_clock)

    def start(self) -> None:
        if self._unplugged:
            raise SourceError("simulated camera unplugged")
        if self._thread is not None and self._thread.is_alive():
            return
        if self._started_once:
            self._stats.reopens += 1
        self._failure = None
        self._started_once = True
        if self.t0 is None:
            self.t0 = self.clock()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-camera", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def unplug(self) -> None:
        with self._cond:
            self._unplugged = True
            self._stats.errors += 1
            self._cond.notify_all()

    def replug(self) -> None:
        with self._cond:
            self._unplugged = False

    def read(self, timeout_s: float | None = None) -> Frame | None:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._unplugged:
                    raise SourceError("simulated camera unplugged")
                if self._failure:
                    raise SourceError(self._failure)
                if self._slot is not None and self._slot.index > self._last_read:
                    f = self._slot
                    self._last_read = f.index
                    self._stats.delivered += 1
                    return f
                if self._stop.is_set():
                    return None
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def _publish(self, frame: Frame) -> None:
        with self._cond:
            if self._slot is not None and self._slot.index > self._last_read:
                self._stats.dropped += 1
            self._slot = frame
            self._cond.notify_all()

    def _run(self) -> None:
        T = 1.0 / self.fps
        # First start: frame 0 at t0. After a restart: the next frame due from now on.
        k = max(self._next_k, math.ceil(self.sim_time(self.clock()) * self.fps - _EPS_T)) \
            if self._next_k else 0
        pending: deque[tuple[float, Frame]] = deque()  # (publish time on clock, frame)
        while not self._stop.is_set():
            t_expose = self.t0 + k * T
            t_next = min(t_expose, pending[0][0]) if pending else t_expose
            wait = t_next - self.clock()
            if wait > 0:
                self._stop.wait(wait)
                continue
            while pending and pending[0][0] <= self.clock():
                self._publish(pending.popleft()[1])
            if self.clock() >= t_expose:
                t_sim = k * T
                if not self._unplugged:
                    try:
                        samples = self.world.joint_samples(t_sim, self.joint_state)
                        img = self.world.render_samples(samples, k)
                    except Exception as exc:  # reported by read(), not lost with the thread
                        with self._cond:
                            self._stats.errors += 1
                            self._failure = f"simulated camera failed: {exc!r}"
                            self._cond.notify_all()
                        return
                    self._stats.captured += 1
                    pending.append((t_expose + self.latency_s, Frame(img, t_expose + self.latency_s, k)))
                k += 1
                self._next_k = k
                # Fell behind (slow machine, debugger): skip frames rather than queue them;
                # they count as dropped (gaps in Frame.index).
                behind = math.floor((self.clock() - self.t0) * self.fps) - k
                if behind > 0:
                    self._stats.dropped += behind
                    k += behind
