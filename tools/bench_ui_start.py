#!/usr/bin/env python3
"""Time to the UI's first frame, and whose output reaches the terminal (issue 18, item 4).

Runs ``gimbal-vbac sim --realtime --tui`` on a real pseudo-terminal (60x20, its controlling
terminal, TERM=xterm-256color) and reads what the terminal shows:

  first_frame_s   start -> the first frame ("STARTING": the splash of gimbal_vbac/tui/splash.py)
  textual_s       start -> the Textual UI's own first frame (its STARTING status line)
  live_s          start -> the first live state (IDLE/ACQUIRE/HOLD) on the status line
  log_lines       controller log lines that reached the terminal (must be 0)

With --stderr-to FILE the sim's stderr is redirected (``2>FILE``): the UI must still draw on
the terminal (it opens /dev/tty), and the log goes to that file. Figures are wall-clock on
this machine (2 cores, shared): no assertion here; the tests check the order and the log.

    python tools/bench_ui_start.py [--duration 12] [--stderr-to FILE] [--json]
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import pty
import re
import select
import signal
import struct
import sys
import termios
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LIVE = re.compile(rb" (IDLE|ACQUIRE|HOLD|RECOVER) ")
# a line of our console log format: "2026-01-01 12:00:00.123 INFO    gimbal_vbac...."
LOG_LINE = re.compile(rb"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3} (DEBUG|INFO|WARNING|ERROR)")


def run(duration_s: float, stderr_to: str | None = None, state_home: str | None = None,
        cols: int = 60, rows: int = 20, timeout_s: float = 90.0) -> dict:
    argv = [sys.executable, "-m", "gimbal_vbac", "sim", "--realtime", "--tui", "--motion",
            "still", "--duration", f"{duration_s:g}"]
    env = dict(os.environ, TERM="xterm-256color", COLUMNS=str(cols), LINES=str(rows),
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if state_home:
        env["XDG_STATE_HOME"] = state_home
    t0 = time.monotonic()
    pid, fd = pty.fork()
    if pid == 0:                                     # child: the pty is its terminal
        fcntl.ioctl(0, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
        if stderr_to:
            f = os.open(stderr_to, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(f, 2)
        os.chdir(REPO)
        os.execvpe(argv[0], argv, env)
    out = b""
    first = live = textual = None
    deadline = t0 + timeout_s
    status = None
    while time.monotonic() < deadline:
        r, _, _ = select.select([fd], [], [], 0.05)
        if r:
            try:
                chunk = os.read(fd, 65536)
            except OSError:
                break
            if not chunk:
                break
            out += chunk
            now = time.monotonic() - t0
            if first is None and (b"STARTING" in out or LIVE.search(out)):
                first = now
            if textual is None and b"waiting for the controller at" in out:
                textual = now
            if live is None and LIVE.search(out):
                live = now
        done, st = os.waitpid(pid, os.WNOHANG)
        if done:
            status = st
            break
    if status is None:
        os.kill(pid, signal.SIGTERM)
        status = os.waitpid(pid, 0)[1]
    return {"first_frame_s": first, "textual_s": textual, "live_s": live, "exit_status": os.waitstatus_to_exitcode(status),
            "log_lines": len(LOG_LINE.findall(out)), "terminal_bytes": len(out),
            "saw_starting": b"STARTING" in out, "output": out}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--stderr-to", metavar="FILE")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    res = run(a.duration, a.stderr_to)
    res.pop("output")
    if a.json:
        print(json.dumps(res))
    else:
        f = lambda x: "n/a" if x is None else f"{x:.2f} s"   # noqa: E731
        print(f"first frame {f(res['first_frame_s'])}, Textual's first frame "
              f"{f(res['textual_s'])}, live state {f(res['live_s'])}, "
              f"log lines on the terminal {res['log_lines']}, exit {res['exit_status']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
