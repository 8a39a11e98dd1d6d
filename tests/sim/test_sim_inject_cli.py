"""`gimbal-vbac sim --inject KIND@T[+DUR]` from the command line: bad specs are one line and
exit 2; a good one puts the fault in the report's `injected` with when it was noticed."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def sim(*args):
    return subprocess.run([sys.executable, "-m", "gimbal_vbac", "sim", "--quiet", *args],
                          capture_output=True, text=True, cwd=REPO, timeout=600)


@pytest.mark.parametrize("args, fragment", [
    (["--inject", "camera-melt@1"], "--inject: expected KIND@T[+DUR] with KIND one of camera-unplug"),
    (["--inject", "camera-unplug"], "--inject: expected KIND@T[+DUR]"),
    (["--inject", "camera-unplug@soon"], "'camera-unplug@soon': expected T and DUR in simulated seconds"),
    (["--inject", "camera-unplug@-1+1"], "expected T >= 0 and DUR >= 0 s"),
    (["--inject", "camera-freeze@1+0"], "camera-freeze needs a duration > 0 s"),
    (["--inject", "firmware-reset@1+1"], "firmware-reset is an instant, expected firmware-reset@T"),
    (["--duration", "2", "--inject", "serial-unplug@1.5+1"], "ends after the run"),
    (["--realtime", "--inject", "camera-unplug@1+1"], "--inject: the virtual clock only"),
])
def test_bad_inject_specs_are_one_line_and_exit_2(args, fragment):
    r = sim(*args)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert fragment in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_an_injected_unplug_is_reported(tmp_path):
    rp = tmp_path / "r.json"
    r = sim("--motion", "still", "--duration", "3", "--inject", "camera-unplug@1+0.5",
            "--report", str(rp))
    assert r.returncode == 0, r.stderr
    rep = json.loads(rp.read_text())
    (inj,) = rep["injected"]
    assert (inj["kind"], inj["t_s"], inj["dur_s"]) == ("camera-unplug", 1.0, 0.5)
    # noticed by the source's error at once; back in HOLD within the 2 s target of its end
    assert inj["detected_after_s"] is not None and inj["detected_after_s"] <= 0.3
    assert inj["recovered_after_s"] is not None and inj["recovered_after_s"] <= 2.0
    assert rep["camera_faults"] == 1 and rep["final_state"] == "HOLD"
