"""Frame sources: V4L2 grab thread against a fake capture, replay of folders and videos, factory."""

import asyncio
import dataclasses
import itertools
import logging
import queue
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from gimbal_vbac.camera import sources
from gimbal_vbac.config import CameraConfig, parse_config
from gimbal_vbac.camera.frames import FrameSource, SourceError
from gimbal_vbac.camera.sources import ReplaySource, V4L2Source, make_source, register_source, to_grey

REPO = Path(__file__).resolve().parents[2]
SIM_CALIB = str(REPO / "calib" / "sim_640x480.yaml")
W, H = 64, 48


def wait_until(pred, timeout=3.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.002)
    return pred()


class FakeDevice:
    """The device behind the fake captures: a script of what read() returns, shared by reopens.

    Script items: ("frame", value) a W x H frame filled with value; ("yuyv", value) a raw
    (H, W, 2) frame; ("fail",) read returns (False, None); ("raise",) read raises OSError.
    An empty script stalls read() (as a camera that stops delivering), until ``unplugged``.
    """

    def __init__(self):
        self.script: queue.Queue = queue.Queue()
        self.opens = 0
        self.fail_opens = 0
        self.sets: dict[int, float] = {}
        self.grant: dict[int, float] = {}
        self.released = 0
        self.unplugged = False

    def push(self, *items):
        for it in items:
            self.script.put(it)

    def factory(self, device, api):
        assert api == cv2.CAP_V4L2
        self.opens += 1
        ok = self.fail_opens <= 0
        self.fail_opens -= 1
        return FakeCapture(self, ok)


class FakeCapture:
    def __init__(self, dev: FakeDevice, opened: bool):
        self.dev = dev
        self.opened = opened

    def isOpened(self):
        return self.opened

    def read(self):
        while True:
            try:
                item = self.dev.script.get(timeout=0.05)
                break
            except queue.Empty:
                if self.dev.unplugged:
                    return False, None
        if item[0] == "frame":
            return True, np.full((H, W), item[1], np.uint8)
        if item[0] == "yuyv":
            raw = np.zeros((H, W, 2), np.uint8)
            raw[:, :, 0] = item[1]
            raw[:, :, 1] = 128
            return True, raw
        if item[0] == "raise":
            raise OSError("VIDIOC_DQBUF: No such device")
        return False, None

    def set(self, prop, value):
        self.dev.sets[prop] = value
        return True

    def get(self, prop):
        return self.dev.grant.get(prop, self.dev.sets.get(prop, 0.0))

    def release(self):
        self.dev.released += 1
        self.opened = False


def camera_cfg(**kw):
    base = dict(device="/dev/fake", width=W, height=H, fps=45.0, pixel_format="GREY",
                reopen_backoff_min_s=0.01, reopen_backoff_max_s=0.04)
    base.update(kw)
    return CameraConfig(**base)


@pytest.fixture
def dev():
    return FakeDevice()


@pytest.fixture
def started(dev):
    made = []

    def make(cfg=None, **kw):
        clock = itertools.count(100.0, 0.5)
        src = V4L2Source(cfg or camera_cfg(), capture_factory=dev.factory,
                         clock=lambda: next(clock), **kw)
        src.start()
        made.append(src)
        return src
    yield make
    dev.unplugged = True
    for s in made:
        s.stop()


def test_v4l2_is_a_frame_source(started):
    assert isinstance(started(), FrameSource)


def test_newest_frame_only_and_drops_counted(dev, started):
    src = started()
    dev.push(*[("frame", v) for v in range(5)])
    assert wait_until(lambda: src.stats.captured == 5)
    f = src.read(1.0)
    assert f.index == 4 and f.image[0, 0] == 4 and f.image.shape == (H, W)
    assert f.t_capture_s == 102.0                     # the 5th reading of the injected clock
    assert (src.stats.dropped, src.stats.delivered) == (4, 1)
    assert src.read(0.05) is None                     # nothing newer: no stale frame again
    dev.push(("frame", 9))
    g = src.read(1.0)
    assert (g.index, g.image[0, 0]) == (5, 9) and g.t_capture_s > f.t_capture_s
    assert (src.stats.captured, src.stats.delivered, src.stats.dropped) == (6, 2, 4)
    assert src.stats.errors == 0 and src.state == "running"


def test_read_wakes_on_new_frame(dev, started):
    src = started()
    got = []
    t = threading.Thread(target=lambda: got.append(src.read(2.0)))
    t.start()
    time.sleep(0.05)
    dev.push(("frame", 7))
    t.join(3)
    assert got and got[0].image[0, 0] == 7


def test_aread_wakes_the_loop_on_new_frame_times_out_and_ends_on_stop(dev, started):
    """The loop-side read: a frame put while the loop awaits arrives (newest only, drops
    counted as for read()); a timeout gives None; stop() ends a pending aread at once; a
    cancelled aread leaves no waiter behind."""
    src = started()

    async def scenario():
        loop = asyncio.get_running_loop()
        pending = asyncio.ensure_future(src.aread(2.0))
        await asyncio.sleep(0.05)
        assert not pending.done()
        dev.push(("frame", 7))
        f = await asyncio.wait_for(pending, 3.0)
        assert f.image[0, 0] == 7 and f.index == 0

        dev.push(("frame", 1), ("frame", 2))          # both before the read: newest only
        assert await loop.run_in_executor(None, wait_until, lambda: src.stats.captured == 3)
        g = await src.aread(1.0)
        assert (g.index, g.image[0, 0]) == (2, 2) and src.stats.dropped == 1

        t0 = time.monotonic()
        assert await src.aread(0.05) is None           # nothing newer: timeout
        assert 0.04 <= time.monotonic() - t0 < 1.0

        cancelled = asyncio.ensure_future(src.aread(5.0))
        await asyncio.sleep(0.01)
        cancelled.cancel()
        with pytest.raises(asyncio.CancelledError):
            await cancelled
        assert src._slot._waiters == []

        waiting = asyncio.ensure_future(src.aread(5.0))
        await asyncio.sleep(0.01)
        dev.unplugged = True                           # (so that stop() joins the grab thread fast)
        src.stop()
        assert await asyncio.wait_for(waiting, 0.5) is None

    asyncio.run(scenario())


def test_settings_asked_and_grant_logged(dev, started, caplog):
    from fake_v4l2 import FakeV4L2Node
    node = FakeV4L2Node()
    dev.grant[cv2.CAP_PROP_FPS] = 30.0
    with caplog.at_level(logging.INFO, logger="gimbal_vbac.camera"):
        src = started(camera_cfg(pixel_format="YUYV", auto_exposure="manual", exposure_us=5000.0),
                      controls_factory=node.controls)
    assert dev.sets[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"YUYV")
    assert (dev.sets[cv2.CAP_PROP_FRAME_WIDTH], dev.sets[cv2.CAP_PROP_FRAME_HEIGHT]) == (W, H)
    assert dev.sets[cv2.CAP_PROP_FPS] == 45.0
    # exposure through the V4L2 controls, never OpenCV's CAP_PROP_AUTO_EXPOSURE / EXPOSURE
    assert cv2.CAP_PROP_AUTO_EXPOSURE not in dev.sets and cv2.CAP_PROP_EXPOSURE not in dev.sets
    assert node.paths == ["/dev/fake"] and node.values["exposure_auto"] == 1
    assert node.values["exposure_absolute"] == 50                 # 100 us units
    assert src.granted["fps"] == 30.0 and src.granted["fourcc"] == "YUYV"
    assert src.granted["exposure_us"] == 5000.0 and src.granted["auto_exposure"] == "manual"
    warn = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("asked" in m and "fps=45.0" in m and "fps=30.0" in m for m in warn), warn


def test_raw_yuyv_frames_give_the_y_plane(dev, started):
    src = started(camera_cfg(pixel_format="YUYV"))
    dev.push(("yuyv", 77))
    f = src.read(2.0)
    assert f.image.shape == (H, W) and f.image.flags.c_contiguous and f.image[3, 5] == 77


def test_vanished_device_reopened_with_backoff(dev, started):
    waits = []

    def fake_wait(s):
        waits.append(s)
        return False
    src = started(wait=fake_wait)
    dev.push(("frame", 1))
    assert src.read(2.0).index == 0
    dev.fail_opens = 3                                  # the device is gone for 3 attempts
    dev.push(("fail",))
    assert wait_until(lambda: src.stats.reopens == 1)
    assert waits == [0.01, 0.02, 0.04, 0.04]            # doubling, capped at the maximum
    assert src.reopen_attempts == 4 and dev.opens == 5 and dev.released >= 1
    assert src.stats.errors == 1 + 3                    # the failed read, the failed reopens
    dev.push(("frame", 2))
    f = src.read(2.0)
    assert (f.index, f.image[0, 0]) == (1, 2) and src.state == "running"
    # after a good frame the back-off starts again from the minimum
    waits.clear()
    dev.push(("raise",))
    assert wait_until(lambda: src.stats.reopens == 2)
    assert waits == [0.01]
    assert "OSError" in src.last_error


def test_stall_is_not_an_error(dev, started):
    src = started()
    assert src.read(0.1) is None
    assert src.stats.errors == 0 and src.state == "running"
    dev.push(("frame", 3))
    assert src.read(2.0).image[0, 0] == 3


def test_start_fails_with_one_line_when_device_missing(dev):
    dev.fail_opens = 1
    src = V4L2Source(camera_cfg(device="/dev/nope"), capture_factory=dev.factory)
    with pytest.raises(SourceError) as exc:
        src.start()
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("camera.device: cannot open V4L2 device '/dev/nope'")


def test_stop_is_idempotent_and_read_after_stop_returns_none(dev):
    src = V4L2Source(camera_cfg(device="0"), capture_factory=dev.factory)
    assert src.device == 0                              # index given as a string
    src.start()
    dev.unplugged = True
    src.stop()
    src.stop()
    assert src.state == "stopped" and src.read(0.5) is None


# ------------------------------------------------------------------------------- to_grey

def test_to_grey_variants():
    grey = np.arange(48 * 64, dtype=np.uint32).reshape(48, 64).astype(np.uint8)
    assert to_grey(grey) is not None and np.array_equal(to_grey(grey), grey)
    bgr = np.dstack([grey, grey, grey])
    assert np.array_equal(to_grey(bgr), grey)
    yuyv = np.dstack([grey, np.full_like(grey, 128)])
    assert np.array_equal(to_grey(yuyv), grey)
    flat = np.full((48, 64), 90, np.uint8)
    ok, jpg = cv2.imencode(".jpg", flat)
    dec = to_grey(jpg.reshape(1, -1), size=(64, 48))
    assert dec.shape == (48, 64) and abs(int(dec.mean()) - 90) <= 2
    with pytest.raises(ValueError, match="expected an 8-bit frame"):
        to_grey(grey.astype(np.float32))
    with pytest.raises(ValueError, match="got shape"):
        to_grey(np.zeros((4, 4, 5), np.uint8))


# ------------------------------------------------------------------------------- replay

def _folder(tmp_path, n=5):
    d = tmp_path / "imgs"
    d.mkdir()
    for i in range(n):
        img = np.full((H, W, 3), 10 * i % 250, np.uint8)    # colour files become grey
        cv2.imwrite(str(d / f"f{i:03d}.png"), img)
    (d / "notes.txt").write_text("not an image")
    return d


def test_replay_image_folder(tmp_path):
    d = _folder(tmp_path)
    (d / "f002b.png").write_bytes(b"broken")               # unreadable: counted and skipped
    cv2.imwrite(str(d / "f003b.png"), np.zeros((10, 10), np.uint8))   # wrong size: skipped
    src = ReplaySource(d, default_fps=20.0)
    src.start()
    assert src.size == (W, H)
    frames = []
    while (f := src.read()) is not None:
        frames.append(f)
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert [int(f.image[0, 0]) for f in frames] == [0, 10, 20, 30, 40]
    assert [f.t_capture_s for f in frames] == [0.0, 0.05, 0.1, 0.15, 0.2]
    assert all(f.image.ndim == 2 for f in frames)
    assert src.finished and src.read() is None
    assert (src.stats.delivered, src.stats.dropped, src.stats.errors) == (5, 0, 2)
    src.stop()


def test_replay_video_written_with_videowriter(tmp_path):
    p = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (W, H), isColor=False)
    assert vw.isOpened()
    for i in range(12):
        vw.write(np.full((H, W), 20 * i, np.uint8))
    vw.release()
    src = ReplaySource(p)
    src.start()
    assert src.fps == 25.0 and src.size == (W, H)
    vals = []
    while (f := src.read()) is not None:
        assert f.image.shape == (H, W) and f.image.dtype == np.uint8
        vals.append(float(f.image.mean()))
    assert len(vals) == 12
    np.testing.assert_allclose(vals, [20 * i for i in range(12)], atol=3)
    src.stop()


def test_replay_loop(tmp_path):
    src = ReplaySource(_folder(tmp_path, 3), loop=True)
    src.start()
    vals = [int(src.read().image[0, 0]) for _ in range(7)]
    assert vals == [0, 10, 20, 0, 10, 20, 0] and not src.finished
    src.stop()


def test_replay_realtime_drops_what_the_reader_misses(tmp_path):
    src = ReplaySource(_folder(tmp_path, 30), fps=200.0, realtime=True)
    src.start()
    got = []
    while (f := src.read(0.5)) is not None:
        got.append(f.index)
        time.sleep(0.02)
    src.stop()
    assert got == sorted(set(got)) and len(got) < 30
    st = src.stats
    assert st.captured == 30 and st.dropped > 0
    assert st.captured - st.delivered - st.dropped in (0, 1)   # at most the last one unread


@pytest.mark.parametrize("what,expected", [("missing", "not found"), ("empty", "no images"),
                                           ("garbage", "cannot open as a video file")])
def test_replay_errors(tmp_path, what, expected):
    p = tmp_path / what
    if what == "empty":
        p.mkdir()
    elif what == "garbage":
        p = tmp_path / "garbage.avi"
        p.write_bytes(b"\x00" * 100)
    with pytest.raises(SourceError) as exc:
        ReplaySource(p).start()
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("camera.replay_path: ") and expected in msg, msg


# ------------------------------------------------------------------------------- factory

def _config(**camera):
    return parse_config({"calibration": {"file": SIM_CALIB}, "camera": camera})


def test_make_source_v4l2_and_replay(tmp_path):
    v = make_source(_config(source="v4l2", device="/dev/video3"))
    assert isinstance(v, V4L2Source) and v.device == "/dev/video3"
    d = _folder(tmp_path, 2)
    r = make_source(_config(source="replay", replay_path=str(d), fps=30))
    assert isinstance(r, ReplaySource) and r.fps == 30.0 and not r.realtime
    r.start()
    assert r.read().index == 0
    r.stop()


def test_make_source_sim_extension_point(monkeypatch):
    # camera/ knows nothing of the simulator: 'sim' exists only once gimbal_vbac.sim has
    # registered it (importing that package does).
    monkeypatch.setattr(sources, "_FACTORIES",
                        {k: v for k, v in sources._FACTORIES.items() if k != "sim"})
    with pytest.raises(SourceError) as exc:
        make_source(_config(source="sim"))
    assert "camera.source: expected one of 'v4l2', 'replay', got 'sim'" in str(exc.value)
    made = []
    register_source("sim", lambda cfg: made.append(cfg) or "a sim source")
    assert make_source(_config(source="sim")) == "a sim source" and len(made) == 1
    import gimbal_vbac.sim  # noqa: F401  (registered at its first import)
    import importlib
    importlib.reload(gimbal_vbac.sim)
    assert sources._FACTORIES["sim"] is gimbal_vbac.sim._sim_source


def test_make_source_unknown_name():
    cfg = _config()
    cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, source="gopro"))
    with pytest.raises(SourceError, match="camera.source: expected one of 'v4l2', 'replay'"):
        make_source(cfg)
