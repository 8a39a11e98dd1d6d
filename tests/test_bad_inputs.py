"""The corpus of bad files and flags of issue 16: each is one line on stderr naming the file,
key or field, exit status 2, and never a traceback.

Every case runs the real command line in a subprocess (``gimbal-vbac config check``,
``gimbal-vbac sim``, ``tools/plot_run.py``), as a user would meet it.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SIM_CAL = ROOT / "calib" / "sim_640x480.yaml"

# a valid OpenCV FileStorage calibration, with {fx}, {cx}, {k1}, {w}, {h} to spoil
CAL_TEMPLATE = """%YAML:1.0
---
image_width: {w}
image_height: {h}
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ {fx}, 0., {cx}, 0., 540., 240., 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ {k1}, 0.1, 0., 0., 0. ]
"""
GOOD = dict(w=640, h=480, fx="540.", cx="320.", k1="-0.1")

ROS_RECTIFIED = """image_width: 640
image_height: 480
camera_name: cam
camera_matrix: {rows: 3, cols: 3, data: [540, 0, 320, 0, 540, 240, 0, 0, 1]}
distortion_model: plumb_bob
distortion_coefficients: {rows: 1, cols: 5, data: [-0.1, 0.1, 0, 0, 0]}
rectification_matrix: {rows: 3, cols: 3, data: [0.99, -0.14, 0, 0.14, 0.99, 0, 0, 0, 1]}
projection_matrix: {rows: 3, cols: 4, data: [540, 0, 320, 0, 0, 540, 240, 0, 0, 0, 1, 0]}
"""


def cal(tmp_path: Path, name: str = "cal.yaml", **spoil) -> Path:
    p = tmp_path / name
    p.write_text(CAL_TEMPLATE.format(**{**GOOD, **spoil}))
    return p


def config_for(tmp_path: Path, calibration: Path | str, extra: str = "") -> Path:
    p = tmp_path / "config.yaml"
    p.write_text(f"calibration: {{file: {calibration}}}\ncamera: {{source: sim}}\n{extra}")
    return p


def run(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("OPENCV_LOG_LEVEL", None)
    return subprocess.run(list(args), capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=120)


def gimbal(*args: str) -> subprocess.CompletedProcess:
    return run(sys.executable, "-m", "gimbal_vbac", *args)


def png_header_only_big(path: Path, width: int, height: int) -> None:
    """A real, valid 8-bit grey PNG of width x height zeros, written row by row (the file
    is ~0.4 MB for 20000 x 20000; decoded it would be 400 MB)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + \
            struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    comp = zlib.compressobj(9)
    row = b"\x00" * (width + 1)
    idat = b"".join(comp.compress(row) for _ in range(height)) + comp.flush()
    path.write_bytes(b"\x89PNG\r\n\x1a\n"
                     + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
                     + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def recorded_run(tmp_path: Path, **spoil) -> Path:
    """A run directory like write_run's, with a field or the header spoilt."""
    d = tmp_path / "run"
    d.mkdir()
    n = 20
    arrays = {"t_s": np.arange(n) / 45.0, "true_error_deg": np.zeros(n, np.float32),
              "error_deg": np.zeros(n, np.float32), "state": np.zeros(n, np.int8),
              "q_cmd_deg": np.zeros((n, 3), np.float32), "q_dot_deg_s": np.zeros((n, 3), np.float32)}
    header = {"report": {}, "config": {}, "state_names": ["IDLE"]}
    arrays.update(spoil.get("arrays", {}))
    header = spoil.get("header", header)
    np.savez_compressed(d / "records.npz", **arrays)
    (d / "header.json").write_text(json.dumps(header))
    if spoil.get("truncate"):
        data = (d / "records.npz").read_bytes()
        (d / "records.npz").write_bytes(data[: len(data) // 2])
    return d


def assert_one_line_exit_2(p: subprocess.CompletedProcess, *fragments: str) -> None:
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr and "[ WARN" not in p.stderr, p.stderr[-2000:]
    assert len(lines) == 1, p.stderr
    for f in fragments:
        assert f in lines[0], (f, lines[0])


# ------------------------------------------------------------------------- config files

@pytest.mark.parametrize("digits", [400, 5000])
def test_config_huge_integers(tmp_path, digits):
    p = tmp_path / "c.yaml"
    p.write_text(f"calibration: {{file: {SIM_CAL}}}\ncamera:\n  fps: {'9' * digits}\n")
    assert_one_line_exit_2(gimbal("config", "check", str(p)), str(p), "line 3",
                           f"an integer of {digits} digits; expected at most 20")


def test_config_list_as_a_key(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text(f"calibration: {{file: {SIM_CAL}}}\n[1, 2]: 3\n")
    assert_one_line_exit_2(gimbal("config", "check", str(p)), str(p), "line 2",
                           "a list as a key; expected a name")


def test_config_dev_zero():
    assert_one_line_exit_2(gimbal("config", "check", "/dev/zero"),
                           "/dev/zero: expected a regular YAML file, got a device")


def test_config_calibration_file_is_a_directory(tmp_path):
    p = config_for(tmp_path, tmp_path)
    assert_one_line_exit_2(gimbal("config", "check", str(p)), str(p), "calibration.file",
                           "expected a file, got a directory")


def test_config_gain_beyond_the_stability_bound(tmp_path):
    p = config_for(tmp_path, SIM_CAL, "control: {gain: {lambda0: 1000, lambda_inf: 3}}\n")
    assert_one_line_exit_2(gimbal("config", "check", str(p)), "control.gain.lambda0",
                           "expected a value <= 11.25")


def test_config_pid_kp_beyond_the_stability_bound(tmp_path):
    p = config_for(tmp_path, SIM_CAL, "control: {law: pid, pid: {kp: 50}}\n")
    assert_one_line_exit_2(gimbal("config", "check", str(p)), "control.pid.kp",
                           "expected a value <= 11.25 (kp / camera.fps")


# ------------------------------------------------------------------------- calibrations

@pytest.mark.parametrize("spoil, fragments", [
    ({"w": "9" * 400}, ["line 3", "an integer of 400 digits"]),
    ({"fx": "1" + "0" * 5000}, ["line 9", "an integer of 5001 digits"]),
    ({"fx": "1e-300"}, ["camera_matrix: expected fx = data[0] in [6.4, 64000]", "got 1e-300"]),
    ({"k1": "1e30"}, ["distortion_coefficients.data[0]: expected a value within [-100, 100]"]),
    ({"cx": "1e9"}, ["camera_matrix: expected cx = data[2] inside the image, in [0, 640]"]),
    ({"w": 1, "h": 1, "fx": "0.5", "cx": "0.5"},
     ["image_width/image_height: expected at least 64x48 pixels, got 1x1"]),
])
@pytest.mark.parametrize("command", ["check", "sim"])
def test_bad_calibrations(tmp_path, spoil, fragments, command):
    c = cal(tmp_path, **spoil)
    p = config_for(tmp_path, c)
    if command == "check":
        r = gimbal("config", "check", str(p))
    else:
        r = gimbal("sim", "--config", str(p), "--duration", "0.5", "--quiet")
    assert_one_line_exit_2(r, str(c), *fragments)


def test_ros_rectification_is_accepted_with_a_warning(tmp_path):
    c = tmp_path / "ros.yaml"
    c.write_text(ROS_RECTIFIED)
    r = gimbal("config", "check", str(config_for(tmp_path, c)))
    assert r.returncode == 0, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "rectification_matrix: not the identity; ignored" in lines[0]
    assert str(c) in lines[0]


# ------------------------------------------------------------------------- sim flags

def test_sim_report_is_a_directory(tmp_path):
    assert_one_line_exit_2(gimbal("sim", "--duration", "60", "--report", str(tmp_path)),
                           "--report:", "is a directory; expected a file name")


def test_sim_record_is_a_file(tmp_path):
    f = tmp_path / "f.txt"
    f.write_text("x")
    assert_one_line_exit_2(gimbal("sim", "--duration", "60", "--record", str(f)),
                           "--record:", "exists and is not a directory")


def test_sim_record_under_a_file(tmp_path):
    f = tmp_path / "f.txt"
    f.write_text("x")
    assert_one_line_exit_2(gimbal("sim", "--duration", "60", "--record", str(f / "sub")),
                           "--record:", "is not a directory")


def test_sim_scene_over_the_pixel_limit(tmp_path):
    big = tmp_path / "big.png"
    png_header_only_big(big, 20000, 20000)
    assert big.stat().st_size < 2_000_000
    r = gimbal("sim", "--duration", "0.5", "--scene", str(big))
    assert_one_line_exit_2(r, str(big), "image of 20000x20000 pixels (400 MP); expected at "
                                        "most 50 MP (refused before decoding)")


def test_sim_scene_not_an_image(tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 30)
    assert_one_line_exit_2(gimbal("sim", "--duration", "0.5", "--scene", str(bad)), str(bad))


# ------------------------------------------------------------------------- plot_run

PLOT = str(ROOT / "tools" / "plot_run.py")


@pytest.mark.parametrize("spoil, fragments", [
    ({"header": [1, 2, 3]}, ["header.json: expected a JSON object, got list"]),
    ({"header": {"report": [1]}}, ["header.json: report: expected a JSON object, got list"]),
    ({"arrays": {"q_cmd_deg": np.zeros(20, np.float32)}},
     ["records.npz: q_cmd_deg: expected shape (20, 3)", "got (20,)"]),
    ({"arrays": {"t_s": np.zeros((20, 2))}}, ["records.npz: t_s: expected a 1-D array"]),
    ({"truncate": True}, ["unreadable run: records.npz (BadZipFile"]),
])
def test_plot_run_bad_runs(tmp_path, spoil, fragments):
    d = recorded_run(tmp_path, **spoil)
    assert_one_line_exit_2(run(sys.executable, PLOT, str(d)), str(d), *fragments)
