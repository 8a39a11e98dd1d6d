"""`gimbal-vbac web` in a real headless Chromium (Debian's, driven by Playwright): the page
shows the controller's state and loop rate, and a click on the Mode button changes the
controller's mode (issue 18, item 5).

xterm.js draws on a canvas, so the page's text is read from what the page's websocket
received, put through a VT100 emulator (pyte) at the terminal size the page asked for; the
click is a real mouse click on the canvas at the Mode button's cell.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from fake_controller import FakeController, make_telemetry
from gimbal_vbac.config import TelemetryConfig
from gimbal_vbac.service.socket_server import ControlServer
from gimbal_vbac.telemetry import CommandKind, State

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ControllerThread:
    """A FakeController behind a real ControlServer, in its own event loop thread."""

    def __init__(self, sock: Path):
        self.fake = FakeController(make_telemetry(State.HOLD))
        self.loop = asyncio.new_event_loop()
        self.ready = threading.Event()
        self.sock = sock
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        assert self.ready.wait(10)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)

        async def main():
            self.stop = asyncio.Event()
            async with ControlServer(self.fake, TelemetryConfig(socket_path=str(self.sock))):
                self.ready.set()
                await self.stop.wait()
        self.loop.run_until_complete(main())

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.stop.set)
        self.thread.join(5)


@pytest.fixture
def web(tmp_path):
    ctl = ControllerThread(tmp_path / "c.sock")
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "gimbal_vbac", "web", "--port", str(port),
                             "--socket", str(ctl.sock)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}/"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(url, timeout=1).read()
            break
        except (urllib.error.URLError, ConnectionError, OSError):
            time.sleep(0.2)
    else:
        proc.kill()
        pytest.fail("gimbal-vbac web did not answer: " + (proc.stdout.read() or ""))
    yield url, ctl
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
    ctl.close()


def test_the_page_has_no_external_resources_and_a_token_guards_the_network(web, tmp_path):
    url, _ctl = web
    html = urllib.request.urlopen(url, timeout=5).read().decode()
    assert "googleapis" not in html and 'data-session-websocket-url="ws://127.0.0.1:' in html
    # on the network the page needs its token
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "gimbal_vbac", "web", "--host", "0.0.0.0",
                             "--port", str(port), "--token", "s3cret"], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        code = None
        while time.monotonic() < deadline and code is None:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=1)
                code = 200
            except urllib.error.HTTPError as exc:
                code = exc.code
            except (urllib.error.URLError, OSError):
                time.sleep(0.2)
        assert code == 403
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/?token=s3cret", timeout=5).read()
        assert b"token=s3cret" in page             # the websocket URL carries it
    finally:
        proc.terminate()
        proc.wait(10)


def test_browser_shows_hold_and_loop_rate_and_a_click_changes_the_mode(web, tmp_path):
    import pyte
    from playwright.sync_api import sync_playwright
    assert os.path.exists(CHROMIUM), "Debian's chromium (installed by .ci/run)"
    url, ctl = web
    state: dict = {"size": None, "frames": []}

    def on_ws(ws):
        ws.on("framesent", lambda payload: state["frames"].append(("sent", payload)))
        ws.on("framereceived", lambda payload: state["frames"].append(("recv", payload)))

    def screen_text() -> list[str]:
        size = None
        for kind, payload in state["frames"]:
            if kind == "sent" and isinstance(payload, str) and payload.startswith('["resize"'):
                size = json.loads(payload)[1]
        if size is None:
            return []
        scr = pyte.Screen(size["width"], size["height"])
        stream = pyte.ByteStream(scr)
        for kind, payload in state["frames"]:
            if kind == "recv" and isinstance(payload, bytes):
                stream.feed(payload)
        state["size"] = size
        return scr.display

    def wait_for(pred, timeout=30.0) -> list[str]:
        deadline = time.monotonic() + timeout
        lines: list[str] = []
        while time.monotonic() < deadline:
            page.wait_for_timeout(200)
            lines = screen_text()
            if lines and pred("\n".join(lines)):
                return lines
        raise AssertionError("page never showed it; screen:\n" + "\n".join(lines))

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS,
                                    headless=True)
        page = browser.new_page(viewport={"width": 1000, "height": 640})
        page.on("websocket", on_ws)
        page.goto(url)
        lines = wait_for(lambda s: " HOLD " in s and "44.9 Hz" in s)
        page.screenshot(path=str(tmp_path / "web.png"))
        # the Mode button: its cell on the emulated screen -> a pixel on the canvas
        row = next(i for i, line in enumerate(lines) if " Mode " in line and "Stop" in line)
        col = lines[row].index(" Mode ") + 3
        box = page.locator(".xterm-screen").bounding_box()
        cw, ch = box["width"] / state["size"]["width"], box["height"] / state["size"]["height"]
        page.mouse.click(box["x"] + (col + 0.5) * cw, box["y"] + (row + 0.5) * ch)
        wait_for(lambda s: "mode centre" in s)
        browser.close()
    modes = [c.args.get("mode") for c in ctl.fake.commands if c.kind is CommandKind.SET_MODE]
    assert modes == ["centre"]
    assert ctl.fake.snap.mode == "centre"
    assert (tmp_path / "web.png").stat().st_size > 10_000
