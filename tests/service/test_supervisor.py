"""The frozen-camera detector by value: synthetic frames with known answers."""

import math

import numpy as np

from gimbal_vbac.service.supervisor import FreezeDetector

FPS = 45.0


def feed(det, centroid_of, q_of, n=45, image_of=None):
    """Frames at 45 fps; returns the first frame time it calls frozen, or None."""
    rng = np.random.default_rng(0)
    for k in range(n):
        t = k / FPS
        img = image_of(k) if image_of else rng.integers(0, 255, (480, 640), dtype=np.uint8)
        if det.observe(t, img, q_of(t), centroid_of(t)):
            return t
    return None


def test_a_repeated_buffer_is_frozen_after_the_window():
    img = np.full((480, 640), 7, np.uint8)
    det = FreezeDetector(window_s=0.2)
    t = feed(det, lambda t: None, lambda t: np.zeros(3), image_of=lambda k: img)
    # the second frame starts the run of equal images; 0.2 s later: frame 10 (0.222 s)
    assert t is not None and 0.2 <= t <= 0.2 + 2 / FPS, t
    assert "same image" in det.reason


def test_features_standing_still_while_the_servos_move_are_frozen():
    det = FreezeDetector(window_s=0.2, min_motion_rad=math.radians(1.5))
    still = np.array([320.0, 240.0])
    t = feed(det, lambda t: still, lambda t: np.full(3, math.radians(20.0) * t))  # 20 deg/s
    assert t is not None and t <= 0.2 + 3 / FPS and "did not move" in det.reason


def test_a_live_centroid_that_returns_to_its_place_is_not_frozen():
    """A hold loop's centroid oscillates by about a pixel; every 0.2 s it is back within
    0.01 px of where it was (a 5 Hz oscillation), while the servos move: not frozen (it was,
    when only the window's two ends were compared)."""
    det = FreezeDetector(window_s=0.2)
    centroid = lambda t: np.array([320.0 + math.sin(2 * math.pi * 5.0 * t), 240.0])  # noqa: E731
    assert feed(det, centroid, lambda t: np.full(3, math.radians(20.0) * t), n=200) is None


def test_no_servo_motion_no_motion_fault():
    det = FreezeDetector(window_s=0.2)
    still = np.array([320.0, 240.0])
    assert feed(det, lambda t: still, lambda t: np.zeros(3), n=90) is None


def test_two_frames_across_a_gap_are_not_a_window():
    """Frames 0.3 s apart (a stalled host): the centroid happens to be where it was and the
    servos moved; two frames are not a window of stillness (MIN_FRAMES)."""
    det = FreezeDetector(window_s=0.2)
    rng = np.random.default_rng(1)
    img = lambda: rng.integers(0, 255, (480, 640), dtype=np.uint8)  # noqa: E731
    c = np.array([320.0, 240.0])
    assert not det.observe(0.0, img(), np.zeros(3), c)
    assert not det.observe(0.3, img(), np.full(3, math.radians(5.0)), c + 0.01)
