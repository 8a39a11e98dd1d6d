"""The benchmark tools refuse bad flags and config files with one line and exit status 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("tool, args, expected", [
    ("bench_step.py", ["--frames", "0"], "argument --frames: expected a positive integer, got '0'"),
    ("bench_step.py", ["--points", "3"],
     "--points: expected at least detector.min_acquire = 8, got 3"),
    ("bench_pipeline.py", ["--frames", "x"],
     "argument --frames: expected a positive integer, got 'x'"),
    ("bench_visp.py", ["--rounds", "0"], "argument --rounds: expected a positive integer, got '0'"),
    ("bench_visp.py", ["--points", "5"],
     "--points: expected at least detector.min_acquire = 8, got 5"),
    ("bench_closed_loop.py", ["--duration", "-2"],
     "argument --duration: expected a number > 0, got '-2'"),
    ("bench_memory.py", ["--every", "inf"], "argument --every: expected a number > 0, got 'inf'"),
    ("bench_ui_isolation.py", ["--duration", "0"],
     "argument --duration: expected a number > 0, got '0'"),
    ("fw_timing.py", ["--frames", "1"], "fw_timing.py: --frames: expected at least 2, got 1"),
    ("fw_timing.py", ["--period-ms", "25"], "fw_timing.py: --period-ms: expected 3..20, got 25"),
    ("fw_timing.py", ["--elf", "/nonexistent/fw.elf"],
     "fw_timing.py: --elf /nonexistent/fw.elf does not exist"),
    ("bench_socket_abuse.py", ["--attack-s", "0"],
     "argument --attack-s: expected a number > 0, got '0'"),
    ("bench_socket_abuse.py", ["--only", "flood,ddos"],
     "argument --only: expected a comma-separated list of flood, blank_lines"),
    ("bench_socket_abuse.py", ["--attack-s", "600"],
     "--attack-s/--settle-s/--warmup-s: expected at most 60 s each"),
    ("bench_socket_abuse.py", ["--attack-s", "4.5"],
     "--attack-s + --settle-s: expected at most 5 s (the stall figure is the controller's "
     "last 5 s), got 5.5"),
    ("bench_socket_abuse.py", ["--profile-stall-ms", "-1"],
     "argument --profile-stall-ms: expected a number > 0, got '-1'"),
    ("loop_profile.py", ["out.json", "--stall-ms", "x", "-m", "json.tool"],
     "loop_profile.py: --stall-ms: expected a number of milliseconds > 0, got 'x'"),
    ("loop_profile.py", ["out.json"],
     "loop_profile.py: expected OUT.json [--stall-ms MS] -m MODULE [ARGS...]"),
    ("bench_robustness.py", ["--plants", "0"], "argument --plants: expected a positive integer, "
                                               "got '0'"),
    ("bench_robustness.py", ["--no-identified", "--duration", "x"],
     "argument --duration: expected a number > 0, got 'x'"),
    ("bench_known_plant.py", ["--plants", "-1"], "argument --plants: expected a positive "
                                                 "integer, got '-1'"),
])
def test_bad_flags(tool, args, expected):
    p = subprocess.run([sys.executable, str(ROOT / "tools" / tool), *args],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert expected in p.stderr and len(p.stderr.strip().splitlines()[-1]) < 200


@pytest.mark.parametrize("tool", ["bench_step.py", "bench_pipeline.py", "bench_visp.py",
                                  "bench_closed_loop.py", "bench_memory.py",
                                  "bench_ui_isolation.py", "bench_socket_abuse.py",
                                  "bench_known_plant.py"])
def test_bad_config_file(tmp_path, tool):
    bad = tmp_path / "bad.yaml"
    bad.write_text("tracker:\n  pyramid_level: 2\n")
    p = subprocess.run([sys.executable, str(ROOT / "tools" / tool), "--config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert f"{bad}: tracker.pyramid_level: unknown key" in p.stderr
    assert "did you mean 'pyramid_levels'" in p.stderr
