"""Touch on the console (issue 18, item 1): evdev event streams replayed into the app.

The streams in touch_streams/ are in evtest's format (see make_streams.py there): a
resistive single-touch panel mounted swapped and mirrored, and a capacitive multitouch one.
Each is fed through the real parser, contact tracker, mapping and mouse-event delivery into
the running Textual app; the assertions are on what the controller receives.
"""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import pytest

from fake_controller import FakeController, make_telemetry
from gimbal_vbac.config import TouchTransformConfig, UiConfig, load_config
from gimbal_vbac.telemetry import Command, CommandKind, State
from gimbal_vbac.tui import touch as t
from gimbal_vbac.tui.app import GimbalApp
from gimbal_vbac.tui.screens import ConfirmStopScreen, MenuScreen
from gimbal_vbac.tui.widgets import PreviewView

STREAMS = Path(__file__).resolve().parent / "touch_streams"
SIZE = (60, 20)
REPO = Path(__file__).resolve().parents[2]

# How each panel is set up in the config (what the calibration would write)
PANELS = {
    "ads7846": dict(multitouch=False, x_range=(0.0, 4095.0), y_range=(0.0, 4095.0),
                    ui=UiConfig(touch="on", touch_range=(200.0, 3900.0, 200.0, 3900.0),
                                touch_transform=TouchTransformConfig(swap_xy=True, flip_x=True))),
    "ft5x06": dict(multitouch=True, x_range=(0.0, 479.0), y_range=(0.0, 319.0),
                   ui=UiConfig(touch="on")),
}


class ReplaySource:
    """A TouchSource whose events come from a queue the test fills from a recording."""

    def __init__(self, name: str, multitouch: bool, x_range, y_range):
        self.name = f"replay {name}"
        self.multitouch, self.x_range, self.y_range = multitouch, x_range, y_range
        self.queue: asyncio.Queue = asyncio.Queue()
        self.closed = False

    def play(self, stream: str) -> int:
        events = t.parse_evtest((STREAMS / f"{stream}.evtest").read_text())
        for _time, type_, code, value in events:
            self.queue.put_nowait((type_, code, value))
        return len(events)

    async def events(self):
        while True:
            yield await self.queue.get()

    def close(self) -> None:
        self.closed = True


def app_with(panel: str, state=State.IDLE, **tel):
    p = PANELS[panel]
    src = ReplaySource(panel, p["multitouch"], p["x_range"], p["y_range"])
    fake = FakeController(make_telemetry(state, **tel))
    return GimbalApp(fake, touch_source=src, touch_ui=p["ui"]), fake, src


async def settle(pilot, src=None, rounds: int = 30) -> None:
    app = pilot.app
    for _ in range(rounds):
        await pilot.pause(0.02)
        await app.workers.wait_for_complete()
        if (src is None or src.queue.empty()) and not any(w.is_running for w in app.workers):
            break
    await pilot.pause(0.25)         # past a button's press animation


@pytest.mark.parametrize("panel", list(PANELS))
@pytest.mark.parametrize("button, expect", [
    ("hold", Command(CommandKind.HOLD)),
    ("reacquire", Command(CommandKind.REACQUIRE)),
    ("home", Command(CommandKind.HOME)),
    ("mode", Command(CommandKind.SET_MODE, {"mode": "centre"})),
    ("stop", ConfirmStopScreen),
    ("menu", MenuScreen),
])
@pytest.mark.parametrize("size", [(60, 20), (100, 30)], ids=["60x20", "100x30"])
async def test_a_tap_on_each_main_button_fires_its_action(panel, button, expect, size):
    """The same recorded tap (a place on the glass) hits the same button at either size."""
    app, fake, src = app_with(panel)
    async with app.run_test(size=size) as pilot:
        await pilot.pause()
        assert app.touch is not None and app.touch.source is src
        assert src.play(f"{panel}_tap_{button}") > 5
        await settle(pilot, src)
        assert app.touch.contacts >= 2                     # down, (jitter moves,) up
        if isinstance(expect, Command):
            assert fake.commands == [expect]
        else:
            assert isinstance(app.screen, expect) and fake.commands == []
    assert src.closed


@pytest.mark.parametrize("panel", list(PANELS))
async def test_a_drag_on_the_preview_selects_that_box_as_the_target(panel):
    app, fake, src = app_with(panel, State.HOLD)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        prev = app.main_screen.query_one(PreviewView)
        src.play(f"{panel}_drag_preview")
        await settle(pilot, src)
        assert len(fake.commands) == 1, fake.commands
        cmd = fake.commands[0]
        assert cmd.kind is CommandKind.SELECT_TARGET           # (it switches to centre itself)
        # the box spans the cells the drag started and ended on (38, 5) -> (50, 12)
        ox, oy = prev.region.x, prev.region.y
        a = prev.cell_to_image_px(38 - ox, 5 - oy)
        b = prev.cell_to_image_px(50 - ox, 12 - oy)
        want = [a[0] * 2, a[1] * 2, b[0] * 2, b[1] * 2]         # processing -> capture px
        got = cmd.args["rect_px"]
        assert all(abs(g - w) <= 24 for g, w in zip(got, want)), (got, want)
        assert got[2] - got[0] > 150 and got[3] - got[1] > 100
        assert fake.snap.mode == "centre"


async def test_a_second_finger_does_not_move_the_pointer():
    app, fake, src = app_with("ft5x06")
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        src.play("ft5x06_two_fingers")
        await settle(pilot, src)
        assert fake.commands == [Command(CommandKind.HOLD)]     # not Stop under finger two


def test_contact_tracker_single_touch_and_dropped_events():
    tr = t.ContactTracker(multitouch=False)
    assert tr.feed(t.EV_KEY, t.BTN_TOUCH, 1) == []
    tr.feed(t.EV_ABS, t.ABS_X, 100)
    tr.feed(t.EV_ABS, t.ABS_Y, 200)
    assert tr.feed(t.EV_SYN, t.SYN_REPORT, 0) == [t.Contact("down", 100, 200)]
    tr.feed(t.EV_ABS, t.ABS_X, 110)
    assert tr.feed(t.EV_SYN, t.SYN_REPORT, 0) == [t.Contact("move", 110, 200)]
    assert tr.feed(t.EV_SYN, t.SYN_REPORT, 0) == []             # nothing changed
    # the kernel dropped events: whatever happened, the contact is lifted
    assert tr.feed(t.EV_SYN, t.SYN_DROPPED, 0) == [t.Contact("up", 110, 200)]


def test_contact_tracker_waits_for_a_position():
    tr = t.ContactTracker(multitouch=True)
    tr.feed(t.EV_ABS, t.ABS_MT_TRACKING_ID, 5)
    assert tr.feed(t.EV_SYN, t.SYN_REPORT, 0) == []             # touched, no position yet
    tr.feed(t.EV_ABS, t.ABS_MT_POSITION_X, 10)
    tr.feed(t.EV_ABS, t.ABS_MT_POSITION_Y, 20)
    assert tr.feed(t.EV_SYN, t.SYN_REPORT, 0) == [t.Contact("down", 10, 20)]


@pytest.mark.parametrize("transform, corner", [
    (TouchTransformConfig(), (0.0, 0.0)),
    (TouchTransformConfig(swap_xy=True), (0.0, 0.0)),
    (TouchTransformConfig(flip_x=True), (1.0, 0.0)),
    (TouchTransformConfig(flip_y=True), (0.0, 1.0)),
    (TouchTransformConfig(rotate_deg=90), (1.0, 0.0)),
    (TouchTransformConfig(rotate_deg=180), (1.0, 1.0)),
    (TouchTransformConfig(rotate_deg=270), (0.0, 1.0)),
])
def test_mapping_of_the_panels_origin(transform, corner):
    m = t.TouchMapping((0, 1000), (0, 500), transform)
    assert m.to_unit(0, 0) == corner
    assert m.to_cell(0, 0, 60, 20) == (min(int(corner[0] * 60), 59), min(int(corner[1] * 20), 19))
    assert m.to_unit(500, 250) == (0.5, 0.5)                   # the centre stays
    assert m.to_unit(-50, 900) == m.to_unit(0, 500)            # clamped to the screen


def corner_taps(panel: str, cols=SIZE[0], rows=SIZE[1]):
    """Where the calibration's four targets are and what the ads7846 panel reports there."""
    from gimbal_vbac.tui.touch_calibrate import INSET_CELLS
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_streams", STREAMS / "make_streams.py")
    ms = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ms)
    i = INSET_CELLS
    cells = [(i, i - 1), (cols - 1 - i, i - 1), (cols - 1 - i, rows - i), (i, rows - i)]
    targets = [((x + 0.5) / cols, (y + 0.5) / rows) for x, y in cells]
    return cells, targets, [ms.ads_raw(u, v) for u, v in targets]


def test_calibration_finds_the_swap_the_mirror_and_the_range():
    _cells, targets, taps = corner_taps("ads7846")
    transform, rng = t.calibrate(taps, targets, (0, 4095), (0, 4095))
    assert transform == TouchTransformConfig(swap_xy=True, flip_x=True, flip_y=False)
    assert all(abs(a - b) < 2 for a, b in zip(rng, (200, 3900, 200, 3900))), rng
    m = t.TouchMapping(rng[:2], rng[2:], transform)
    for (x, y), (u, v) in zip(taps, targets):
        mu, mv = m.to_unit(x, y)
        assert abs(mu - u) < 1e-3 and abs(mv - v) < 1e-3


@pytest.mark.parametrize("taps, fragment", [
    ([(1000, 1000)] * 4, "barely move"),
    ([(300, 300), (3800, 350), (3800, 3800), (2000, 2000)], "do not line up"),
])
def test_calibration_refuses_taps_that_are_not_the_corners(taps, fragment):
    _c, targets, _t = corner_taps("ads7846")
    with pytest.raises(t.TouchCalibrationError, match=fragment):
        t.calibrate(taps, targets, (0, 4095), (0, 4095))


async def test_the_calibration_screen_measures_applies_and_saves(tmp_path):
    from gimbal_vbac.tui.touch_calibrate import TouchCalibrationScreen
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text(f"calibration:\n  file: {REPO / 'calib' / 'sim_640x480.yaml'}  # cam\n")
    src = ReplaySource("ads7846", False, (0.0, 4095.0), (0.0, 4095.0))
    fake = FakeController(make_telemetry(State.IDLE))
    app = GimbalApp(fake, touch_source=src, touch_ui=UiConfig(touch="on"),
                    config_path=cfg_file)
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause()
        app.action_calibrate_touch()
        await pilot.pause()
        scr = app.screen
        assert isinstance(scr, TouchCalibrationScreen)
        assert "top-left corner (1 of 4)" in scr.status_text
        cells, _targets, taps = corner_taps("ads7846")
        assert scr.target_cells() == cells
        for n, (x, y) in enumerate(taps):
            for type_, code, value in ((t.EV_KEY, t.BTN_TOUCH, 1), (t.EV_ABS, t.ABS_X, x),
                                       (t.EV_ABS, t.ABS_Y, y), (t.EV_SYN, t.SYN_REPORT, 0),
                                       (t.EV_KEY, t.BTN_TOUCH, 0), (t.EV_SYN, t.SYN_REPORT, 0)):
                src.queue.put_nowait((type_, code, value))
            await settle(pilot, src)
        assert fake.commands == []                    # raw taps, no mouse events meanwhile
        assert "Applied: swap_xy True, flip_x True, flip_y False" in scr.status_text
        assert app.touch.raw_listener is None
        # the new mapping is live: a tap on the Save button (by touch) saves it
        save = scr.query_one("#cal-save")
        col, row = save.region.x + save.region.width // 2, save.region.y + 1
        m = app.touch.mapping
        raw = [(rx, ry) for rx in range(0, 4096, 5) for ry in (2000,)
               if m.to_cell(rx, ry, *SIZE)[1] == row][:1]
        assert raw, "a raw y for the Save button's row"
        rx = raw[0][0]
        ry = next(v for v in range(0, 4096, 5) if m.to_cell(rx, v, *SIZE) == (col, row))
        for ev in ((t.EV_KEY, t.BTN_TOUCH, 1), (t.EV_ABS, t.ABS_X, rx), (t.EV_ABS, t.ABS_Y, ry),
                   (t.EV_SYN, t.SYN_REPORT, 0), (t.EV_KEY, t.BTN_TOUCH, 0),
                   (t.EV_SYN, t.SYN_REPORT, 0)):
            src.queue.put_nowait(ev)
        await settle(pilot, src)
        await app.workers.wait_for_complete()
        await pilot.pause(0.2)
        assert f"saved to {cfg_file}" in scr.status_text, scr.status_text
    ui = load_config(cfg_file).ui
    assert ui.touch_transform == TouchTransformConfig(swap_xy=True, flip_x=True)
    assert all(abs(a - b) < 2 for a, b in zip(ui.touch_range, (200, 3900, 200, 3900)))
    assert "# cam" in cfg_file.read_text()            # the rest of the file kept


class FakeDev:
    def __init__(self, path, name, caps, props=()):
        self.path, self.name, self._caps, self._props = path, name, caps, props
        self.closed = False

    def capabilities(self, absinfo=False):
        return self._caps

    def input_props(self):
        return list(self._props)

    def close(self):
        self.closed = True


def fake_devices():
    mouse = FakeDev("/dev/input/event0", "USB Mouse", {t.EV_KEY: [272], 2: [0, 1]})
    pad = FakeDev("/dev/input/event1", "Touchpad", {t.EV_ABS: [t.ABS_X, t.ABS_Y, t.ABS_MT_POSITION_X,
                                                                t.ABS_MT_POSITION_Y],
                                                     t.EV_KEY: [t.BTN_TOUCH]})
    ads = FakeDev("/dev/input/event2", "ADS7846 Touchscreen", {t.EV_ABS: [t.ABS_X, t.ABS_Y, 24],
                                                               t.EV_KEY: [t.BTN_TOUCH]})
    ft = FakeDev("/dev/input/event3", "generic ft5x06 (79)",
                 {t.EV_ABS: [t.ABS_X, t.ABS_Y, t.ABS_MT_SLOT, t.ABS_MT_POSITION_X,
                             t.ABS_MT_POSITION_Y, t.ABS_MT_TRACKING_ID], t.EV_KEY: [t.BTN_TOUCH]},
                 props=[t.INPUT_PROP_DIRECT])
    return {d.path: d for d in (mouse, pad, ads, ft)}


def test_find_touch_device_by_capabilities_and_by_name():
    devs = fake_devices()
    pick = t.find_touch_device(None, list_devices=lambda: list(devs), open_device=devs.get)
    assert pick is devs["/dev/input/event3"]          # direct multitouch beats the touchpad
    assert all(d.closed for p, d in devs.items() if p != "/dev/input/event3")
    devs = fake_devices()
    pick = t.find_touch_device("ads7846", list_devices=lambda: list(devs), open_device=devs.get)
    assert pick is devs["/dev/input/event2"]
    devs = fake_devices()
    assert t.find_touch_device("nothing", list_devices=lambda: list(devs),
                               open_device=devs.get) is None


def test_find_touch_device_without_permission_says_so():
    def deny(path):
        raise PermissionError(13, "Permission denied")
    with pytest.raises(PermissionError, match="group 'input'"):
        t.find_touch_device(None, list_devices=lambda: ["/dev/input/event0"], open_device=deny)


def test_touch_is_read_on_the_console_only_by_default():
    assert t.touch_wanted(UiConfig(), {"TERM": "linux"})
    assert not t.touch_wanted(UiConfig(), {"TERM": "xterm-256color"})
    assert not t.touch_wanted(UiConfig(touch="on"), {"TEXTUAL_DRIVER": "textual.drivers.web_driver:WebDriver"})
    assert t.touch_wanted(UiConfig(touch="on"), {"TERM": "xterm"})
    assert not t.touch_wanted(UiConfig(touch="off"), {"TERM": "linux"})


def test_parse_evtest_names_a_bad_line():
    with pytest.raises(ValueError, match="evtest line 2"):
        t.parse_evtest("# x\nEvent: time 1.0, type 3 (EV_ABS), code x (ABS_X), value 4\n")


@pytest.mark.skipif(not os.path.exists("/dev/uinput"),
                    reason="/dev/uinput is absent on this machine (no uinput kernel module)")
async def test_a_uinput_touchscreen_is_found_and_its_taps_press_buttons():
    pytest.importorskip("evdev")
    from evdev import AbsInfo, UInput, ecodes as e
    caps = {e.EV_KEY: [e.BTN_TOUCH],
            e.EV_ABS: [(e.ABS_X, AbsInfo(0, 0, 479, 0, 0, 0)), (e.ABS_Y, AbsInfo(0, 0, 319, 0, 0, 0)),
                       (e.ABS_MT_SLOT, AbsInfo(0, 0, 9, 0, 0, 0)),
                       (e.ABS_MT_TRACKING_ID, AbsInfo(0, 0, 65535, 0, 0, 0)),
                       (e.ABS_MT_POSITION_X, AbsInfo(0, 0, 479, 0, 0, 0)),
                       (e.ABS_MT_POSITION_Y, AbsInfo(0, 0, 319, 0, 0, 0))]}
    with UInput(caps, name="gimbal-vbac test touchscreen", input_props=[e.INPUT_PROP_DIRECT]) as ui:
        await asyncio.sleep(0.5)                      # udev creates the node
        dev = t.find_touch_device("gimbal-vbac test touchscreen")
        assert dev is not None
        src = t.EvdevSource(dev)
        fake = FakeController(make_telemetry(State.IDLE))
        app = GimbalApp(fake, touch_source=src, touch_ui=UiConfig(touch="on"))
        async with app.run_test(size=SIZE) as pilot:
            await pilot.pause()
            for _time, type_, code, value in t.parse_evtest(
                    (STREAMS / "ft5x06_tap_home.evtest").read_text()):
                ui.write(type_, code, value)
            await settle(pilot)
            await pilot.pause(0.5)
            assert fake.commands == [Command(CommandKind.HOME)]
