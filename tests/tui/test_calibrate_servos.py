"""Pilot tests of the servo calibration screen (tui/calibrate_servos.py) at 60x20 against the
simulated firmware (serial.port sim://): jog, mark, flip, sweep, save -- the config's servos
section written with the rest of the file kept, the firmware's calibration set and saved to
its EEPROM; reached from the operator UI too."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import yaml

from fake_controller import FakeController, make_telemetry
from gimbal_vbac.config import SIM_CONFIG, load_config
from gimbal_vbac.link.units import calibration_from_config
from gimbal_vbac.sim.firmware import SimulatedFirmware
from gimbal_vbac.telemetry import State
from gimbal_vbac.tui.app import GimbalApp
from gimbal_vbac.tui.calibrate_servos import CalibrateServosApp, CalibrateServosScreen, ServoBench
from gimbal_vbac.tui.servo_config_edit import edit_servos_text

REPO = Path(__file__).resolve().parents[2]
SIZE = (60, 20)


@pytest.fixture
def config_file(tmp_path) -> Path:
    """configs/sim.yaml (sim:// port) with a block-style servos section and comments."""
    text = SIM_CONFIG.read_text().replace("../calib/", str(REPO / "calib") + "/")
    text += ("\nservos:   # the three servos\n"
             "  - {name: yaw, min_pulse_us: 600, max_pulse_us: 2400, center_pulse_us: 1500}\n"
             "  - name: pitch          # block style\n"
             "    zero_offset_deg: 90\n"
             "  - {name: roll}\n")
    p = tmp_path / "sim.yaml"
    p.write_text(text)
    return p


async def until(pilot, cond, timeout_s=5.0):
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError("condition not met in time")
        await pilot.pause(0.02)


def firmware(screen: CalibrateServosScreen) -> SimulatedFirmware:
    return screen.bench.link.in_process_peer


async def test_jog_mark_flip_save_writes_config_and_firmware(config_file):
    before = config_file.read_text()
    app = CalibrateServosApp(ServoBench(load_config(config_file)), str(config_file))
    async with app.run_test(size=SIZE) as pilot:
        screen = app.screen
        assert isinstance(screen, CalibrateServosScreen)
        await until(pilot, lambda: screen.bench.connected)
        fw = firmware(screen)
        await pilot.click("#servo-1")                    # pitch
        assert screen.selected == 1
        for _ in range(3):
            await pilot.click("#jogm50")                 # -150 us
        await pilot.click("#jogp1")
        await until(pilot, lambda: abs(fw.pulses_us[1] - 1351.0) < 0.01)
        await pilot.click("#mark-min")
        for _ in range(4):
            await pilot.click("#jogp50")
        await pilot.press("up")                          # +10 us
        await until(pilot, lambda: abs(fw.pulses_us[1] - 1561.0) < 0.01)
        await pilot.click("#mark-max")
        for _ in range(5):
            await pilot.click("#jogm10")
        await pilot.press("left")                        # -1 us
        await pilot.click("#mark-centre")
        await pilot.click("#flip")
        assert "pulse  1510.0 us" in screen.readout_text
        assert "min 1351  centre 1510  max 1561" in screen.readout_text
        assert fw.pulses_us[0] == 1500.0 and fw.pulses_us[2] == 1500.0   # the others held
        await pilot.click("#save")
        await until(pilot, lambda: "EEPROM" in screen.status_text or "-error" in
                    screen.query_one("#cal-status").classes)
        assert screen.status_text == f"saved to {config_file} and to the firmware's EEPROM"
        cfg = load_config(config_file)
        s = cfg.servos[1]
        assert (s.min_pulse_us, s.center_pulse_us, s.max_pulse_us, s.direction) == \
            (1351.0, 1510.0, 1561.0, -1)
        assert cfg.servos[0] == load_config(SIM_CONFIG).servos[0]
        text = config_file.read_text()
        # only the servos' values changed: comments and the rest of the file are kept
        assert text.startswith(before.split("servos:")[0])
        assert "# block style" in text and "# the three servos" in text
        assert fw.calibrations[1] == calibration_from_config(s)
        rebooted = SimulatedFirmware(eeprom=bytes(fw.eeprom))
        assert rebooted.calibrations[1] == calibration_from_config(s)
        # the jogs go on through the new calibration: +10 us is +10 us on the wire
        await pilot.press("up")
        await until(pilot, lambda: abs(fw.pulses_us[1] - 1520.0) < 0.01)
        await pilot.click("#back")
        await until(pilot, lambda: not app.is_running, 5.0)


async def test_an_inconsistent_mark_is_refused_and_nothing_written(config_file):
    before = config_file.read_text()
    app = CalibrateServosApp(ServoBench(load_config(config_file)), str(config_file))
    async with app.run_test(size=SIZE) as pilot:
        screen = app.screen
        await until(pilot, lambda: screen.bench.connected)
        for _ in range(3):
            await pilot.click("#jogm50")                 # 1350 us
        await pilot.click("#mark-max")                   # max below the centre (1500)
        await pilot.press("ctrl+s")
        await until(pilot, lambda: "-error" in screen.query_one("#cal-status").classes)
        assert screen.status_text.endswith("servos[0].center_pulse_us: expected min_pulse_us < "
                                           "center_pulse_us < max_pulse_us, got 600 / 1500 / "
                                           "1350")
        assert config_file.read_text() == before
        fw = firmware(screen)
        assert fw.calibrations[0].max_ticks == fw.caps.max_ticks     # still the working one


async def test_sweep_reaches_both_marks_and_ends_at_the_centre(config_file):
    app = CalibrateServosApp(ServoBench(load_config(config_file)), str(config_file))
    async with app.run_test(size=SIZE) as pilot:
        screen = app.screen
        await until(pilot, lambda: screen.bench.connected)
        fw = firmware(screen)
        # the pulse after every servo period, as the firmware computes it (on a loaded
        # machine the in-process firmware runs its periods late and in bursts: sampled on
        # the wall clock, two or three periods' steps can fall between two samples)
        per_period = []
        period_update = fw._period_update

        def recording(start_ms):
            period_update(start_ms)
            per_period.append(fw.pulses_us[2])
        fw._period_update = recording
        screen.marks[2].min_us, screen.marks[2].max_us = 1400.0, 1600.0
        await pilot.press("3")
        await pilot.click("#sweep")
        t0 = time.monotonic()
        while "sweep done" not in screen.status_text and time.monotonic() - t0 < 10:
            await pilot.pause(0.01)
        assert "roll: sweep done, at the centre 1500 us" == screen.status_text
        assert min(per_period) == 1400.0 and max(per_period) == 1600.0
        assert fw.pulses_us[2] == 1500.0
        # slewed, not jumped: at most 300 us/s in 20 ms periods, 6 us a period
        steps = [abs(b - a) for a, b in zip(per_period, per_period[1:])]
        assert max(steps) <= 6.0 + 1e-9, max(steps)
        assert sum(s > 0 for s in steps) >= (100 + 200 + 100) / 6.0 - 1   # it moved by slewing


async def test_reached_from_the_operator_ui(config_file):
    fake = FakeController(make_telemetry(State.IDLE))
    app = GimbalApp(fake, config_path=str(config_file))
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        await pilot.press("c")
        screen = app.screen
        assert isinstance(screen, CalibrateServosScreen) and not screen.standalone
        await until(pilot, lambda: screen.bench.connected)
        await pilot.press("escape")
        await until(pilot, lambda: app.screen is app.main_screen)
        assert not screen.bench.connected and app.is_running


async def test_a_busy_port_says_so(config_file, tmp_path):
    text = config_file.read_text().replace("port: sim://", f"port: {tmp_path / 'nothing'}")
    config_file.write_text(text)
    app = CalibrateServosApp(ServoBench(load_config(config_file)), str(config_file))
    async with app.run_test(size=SIZE) as pilot:
        screen = app.screen
        await until(pilot, lambda: "-error" in screen.query_one("#cal-status").classes)
        assert screen.status_text.startswith("servo link: ")
        assert "stop it first" in screen.status_text
        await pilot.click("#jogp10")
        assert screen.status_text == "no servo link"


def test_servo_edit_keeps_layout_inserts_missing_keys_and_appends_a_section():
    text = ("# top\nservos:\n  - {name: yaw}\n  - name: pitch   # keep\n    us_per_deg: 10\n"
            "  - {name: roll, direction: 1}\n")
    out = edit_servos_text(text, {0: {"min_pulse_us": 700.0}, 1: {"us_per_deg": 12.5},
                                  2: {"direction": -1}})
    assert out == ("# top\nservos:\n  - {name: yaw, min_pulse_us: 700.0}\n  - name: pitch   "
                   "# keep\n    us_per_deg: 12.5\n  - {name: roll, direction: -1}\n")
    appended = edit_servos_text("calibration: {file: x}\n", {1: {"direction": -1}})
    data = yaml.safe_load(appended)
    assert data["servos"][1]["direction"] == -1 and data["servos"][1]["zero_offset_deg"] == 90.0
    assert data["servos"][0]["name"] == "yaw" and len(data["servos"]) == 3
