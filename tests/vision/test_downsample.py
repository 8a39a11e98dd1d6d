"""Capture -> processing size (vision/downsample.py): methods, buffers, pixel maps."""

import cv2
import numpy as np
import pytest

from gimbal_vbac.vision.downsample import Downsampler


def test_downsampler_methods():
    img = np.random.default_rng(0).integers(0, 255, (480, 640), dtype=np.uint8)
    d = Downsampler((640, 480), (320, 240))
    a, b = d(img), d(img)
    assert d.method == "pyrdown" and a is not b and a.shape == (240, 320)
    np.testing.assert_array_equal(a, cv2.pyrDown(img))
    # 'area': an exact half is the 2x2 mean (rounded), pixel i centred at 2i + 0.5
    h = Downsampler((640, 480), (320, 240), "area")
    assert h.method == "resize" and h.pixel_offset == 0.5
    mean = img.reshape(240, 2, 320, 2).astype(float).mean(axis=(1, 3))
    assert np.abs(h(img) - mean).max() <= 0.5
    same = Downsampler((640, 480), (640, 480))
    assert same.method == "none" and same(img) is img
    r = Downsampler((640, 480), (480, 320))
    assert r.method == "resize" and r.pixel_offset == 0.5
    p = np.array([[10.0, 20.0]])
    np.testing.assert_allclose(r.to_processing(r.to_capture(p)), p, atol=1e-5)
    np.testing.assert_allclose(d.to_capture(p), [[20.0, 40.0]])
    np.testing.assert_allclose(h.to_capture(p), [[20.5, 40.5]])
    with pytest.raises(ValueError, match="processing.downsample: expected 'auto' or 'area'"):
        Downsampler((640, 480), (480, 320), "gauss")


def test_to_capture_of_an_exact_half_is_the_general_form_bit_for_bit():
    """to_capture's one-call form for pyrDown's half (and the same size) equals the
    per-coordinate (p + o) s - o, float32 and float64 input alike."""
    p = np.random.default_rng(1).uniform(0, 320, (500, 2))
    for d in (Downsampler((640, 480), (320, 240)), Downsampler((640, 480), (640, 480))):
        for q in (p.astype(np.float32), p):
            general = np.empty(q.shape, np.float32)
            general[:, 0] = (q[:, 0] + d.pixel_offset) * d.sx - d.pixel_offset
            general[:, 1] = (q[:, 1] + d.pixel_offset) * d.sy - d.pixel_offset
            out = d.to_capture(q)
            assert out.dtype == np.float32
            np.testing.assert_array_equal(out, general)
