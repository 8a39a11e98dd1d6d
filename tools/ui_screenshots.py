#!/usr/bin/env python3
"""The screenshots in docs/ui.md: the jog and gains screens at the touchscreen's 60x20, and
the web view in headless Chromium (Debian's /usr/bin/chromium, Playwright).

Fixed telemetry (tests/fake_controller.py), so the pictures change only when the UI does.
Textual renders SVG; Chromium turns it into PNG.

    python tools/ui_screenshots.py [--out docs]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests"), str(REPO / "tests" / "tui")]

from fake_controller import FEEDFORWARD_PARAMS, FakeController, make_telemetry  # noqa: E402
from gimbal_vbac.telemetry import State  # noqa: E402
from gimbal_vbac.tui.app import GimbalApp  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars"]


def telemetry():
    return make_telemetry(State.IDLE, law="feedforward", law_params=FEEDFORWARD_PARAMS,
                          message="jogging (not holding)")


async def svg_of(screen: str, size=(60, 20)) -> str:
    app = GimbalApp(FakeController(telemetry()), config_path="/etc/gimbal-vbac/config.yaml")
    async with app.run_test(size=size) as pilot:
        await pilot.pause()
        {"jog": app.action_jog, "gains": app.action_settings}[screen]()
        await pilot.pause(0.3)
        return app.export_screenshot(title=f"gimbal-vbac: {screen} (60x20)")


def svg_to_png(svg: str, out: Path, width: int = 800, height: int = 520) -> None:
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "s.svg"
        f.write_text(svg)
        subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={d}/profile",
                        f"--window-size={width},{height}", f"--screenshot={out}", f.as_uri()],
                       check=True, capture_output=True, timeout=60)


def web_png(out: Path) -> None:
    from playwright.sync_api import sync_playwright
    from test_web import ControllerThread, free_port
    with tempfile.TemporaryDirectory() as d:
        ctl = ControllerThread(Path(d) / "c.sock")
        port = free_port()
        proc = subprocess.Popen([sys.executable, "-m", "gimbal_vbac", "web", "--port", str(port),
                                 "--socket", str(ctl.sock)], cwd=REPO,
                                env=dict(os.environ, PYTHONPATH=str(REPO)),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            url = f"http://127.0.0.1:{port}/?fontsize=15"
            for _ in range(150):
                try:
                    urllib.request.urlopen(url, timeout=1)
                    break
                except OSError:
                    time.sleep(0.2)
            with sync_playwright() as p:
                b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
                page = b.new_page(viewport={"width": 900, "height": 560})
                page.goto(url)
                page.wait_for_timeout(6000)          # the UI process starts and attaches
                page.screenshot(path=str(out))
                b.close()
        finally:
            proc.terminate()
            proc.wait(10)
            ctl.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "docs"))
    a = ap.parse_args()
    out = Path(a.out)
    for screen in ("jog", "gains"):
        svg_to_png(asyncio.run(svg_of(screen)), out / f"ui_{screen}.png")
        print(out / f"ui_{screen}.png")
    web_png(out / "ui_web.png")
    print(out / "ui_web.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
