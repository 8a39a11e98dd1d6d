"""V4L2 camera controls (issue 18, item 7) against a fake node behind the real ioctl structs."""

from __future__ import annotations

import logging

import pytest

from fake_v4l2 import FakeV4L2Node
from gimbal_vbac.camera import v4l2_controls as v
from gimbal_vbac.camera.v4l2_controls import apply_camera_controls, device_path
from gimbal_vbac.config import CameraConfig, ConfigError, parse_config


def test_ioctl_numbers_are_the_kernel_ones():
    # linux/videodev2.h on x86_64 and arm64 (struct sizes 68 and 8 bytes)
    assert (v.VIDIOC_QUERYCTRL, v.VIDIOC_G_CTRL, v.VIDIOC_S_CTRL) == \
        (0xC0445624, 0xC008561B, 0xC008561C)
    assert (v.CID_EXPOSURE_AUTO, v.CID_EXPOSURE_ABSOLUTE, v.CID_GAIN,
            v.CID_POWER_LINE_FREQUENCY, v.CID_EXPOSURE_AUTO_PRIORITY) == \
        (0x009A0901, 0x009A0902, 0x00980913, 0x00980918, 0x009A0903)


def test_keep_touches_nothing():
    node = FakeV4L2Node()
    node.values["exposure_auto"] = 1          # what `v4l2-ctl -c exposure_auto=1` left
    node.values["exposure_absolute"] = 120
    assert apply_camera_controls(CameraConfig(), node.controls("/dev/video0")) == {}
    assert node.writes == []
    assert node.values["exposure_auto"] == 1 and node.values["exposure_absolute"] == 120


def test_manual_exposure_gain_power_line_and_frame_rate():
    node = FakeV4L2Node()
    cfg = CameraConfig(auto_exposure="manual", exposure_us=8000.0, gain=32, power_line_hz=50,
                       constant_frame_rate=True)
    got = apply_camera_controls(cfg, node.controls("/dev/video0"))
    # the mode before the time (a manual time is refused under auto exposure)
    assert node.writes == [("exposure_auto", 1), ("exposure_absolute", 80), ("gain", 32),
                           ("exposure_auto_priority", 0), ("power_line_frequency", 1)]
    assert got == {"auto_exposure": "manual", "exposure_us": 8000.0, "gain": 32,
                   "constant_frame_rate": True, "power_line_hz": 50}


def test_aperture_priority_and_60_hz():
    node = FakeV4L2Node()
    node.values["exposure_auto"] = 1
    cfg = CameraConfig(auto_exposure="aperture_priority", power_line_hz=60,
                       constant_frame_rate=False)
    got = apply_camera_controls(cfg, node.controls("/dev/video0"))
    assert node.values["exposure_auto"] == 3 and node.values["power_line_frequency"] == 2
    assert node.values["exposure_auto_priority"] == 1
    assert got["auto_exposure"] == "aperture_priority" and got["power_line_hz"] == 60


def test_missing_refused_and_clamped_controls_warn_and_go_on(caplog):
    spec = {k: d for k, d in FakeV4L2Node().spec.items() if k != "power_line_frequency"}
    node = FakeV4L2Node(spec, refuse={"gain"})
    cfg = CameraConfig(auto_exposure="manual", exposure_us=500000.0, gain=10, power_line_hz=50)
    with caplog.at_level(logging.WARNING, logger="gimbal_vbac.camera"):
        got = apply_camera_controls(cfg, node.controls("/dev/video2"))
    msgs = [r.getMessage() for r in caplog.records]
    assert any("camera.power_line_hz: the driver has no such control" in m for m in msgs), msgs
    assert any("camera.gain: the driver refused gain = 10" in m for m in msgs), msgs
    assert any("camera.exposure_us: 500000 is outside the driver's range" in m
               and "using 204700" in m for m in msgs), msgs
    assert node.values["exposure_absolute"] == 2047          # clamped to the maximum
    assert got == {"auto_exposure": "manual", "exposure_us": 204700.0}


def test_device_index_is_its_node():
    assert device_path("0") == "/dev/video0" and device_path(2) == "/dev/video2"
    assert device_path("/dev/gimbal-camera") == "/dev/gimbal-camera"


def test_nothing_to_set_does_not_open_the_node():
    from gimbal_vbac.camera.sources import V4L2Source
    node = FakeV4L2Node()
    src = V4L2Source(CameraConfig(device="3"), controls_factory=node.controls)
    assert src._apply_controls() == {} and node.paths == []
    src = V4L2Source(CameraConfig(device="3", gain=4), controls_factory=node.controls)
    assert src._apply_controls() == {"gain": 4} and node.paths == ["/dev/video3"]
    assert node.closed == 1


def test_unopenable_node_warns(caplog):
    from gimbal_vbac.camera.sources import V4L2Source

    def fail(path):
        raise PermissionError(13, "Permission denied")
    src = V4L2Source(CameraConfig(device="/dev/video9", gain=4), controls_factory=fail)
    with caplog.at_level(logging.WARNING, logger="gimbal_vbac.camera"):
        assert src._apply_controls() == {}
    assert "cannot open /dev/video9 for its controls (Permission denied)" in caplog.text


@pytest.mark.parametrize("camera, message", [
    ({"exposure_us": 5000}, "camera.exposure_us: expected null unless camera.auto_exposure is 'manual'"),
    ({"auto_exposure": "manual"}, "camera.exposure_us: expected an exposure time with camera.auto_exposure 'manual', got null"),
    ({"power_line_hz": 55}, "camera.power_line_hz: expected one of 0, 50, 60, got 55"),
    ({"auto_exposure": "auto"}, "camera.auto_exposure: expected one of 'keep', 'manual', 'aperture_priority', got 'auto'"),
])
def test_config_checks(camera, message):
    with pytest.raises(ConfigError) as e:
        parse_config({"calibration": {"file": __file__}, "camera": camera}, "x.yaml")
    assert any(message in line for line in e.value.errors), e.value.errors
