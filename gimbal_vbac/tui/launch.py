"""Starting the UI in its own process from ``run --tui`` and ``sim --realtime --tui``.

Two rules make the terminal the UI's:

* The UI process gets the terminal itself (``/dev/tty``) as stdin, stdout and stderr --
  Textual draws on stderr, so a ``2>file`` of the parent must not send the UI into the file.
* While the UI draws there, the controller's log must not: it goes to the journal when the
  parent's stderr is the journal, to that file when stderr was redirected, else to a log
  file (``ui.log_file``, default ``$XDG_STATE_HOME/gimbal-vbac/controller.log``), whose path
  the Log screen shows.

The UI is started first, before the controller is built, with ``--wait``: it draws
"starting…" at once and attaches when the control socket appears.

No Textual import here: the controller's process never loads the UI.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path
from typing import IO

from ..config import Config
from ..logsetup import setup_logging, stream_is_journal

__all__ = ["UiProcess", "log_while_ui_owns_terminal", "default_log_file", "START_WAIT_S",
           "start_early", "take_early", "stop_early"]

log = logging.getLogger(__name__)

# How long the UI waits for the controller's socket before saying it did not come up
# (building the simulated world and the first link handshake take a few seconds).
START_WAIT_S = 60.0


def default_log_file(environ=None) -> Path:
    env = os.environ if environ is None else environ
    base = env.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "gimbal-vbac" / "controller.log"


def log_while_ui_owns_terminal(cfg: Config, level: str, *, stderr: IO | None = None,
                               environ=None) -> str:
    """Point the controller's logging away from the terminal the UI draws on; returns where
    it goes, one line for the Log screen."""
    stderr = sys.stderr if stderr is None else stderr
    if stream_is_journal(stderr, environ):
        setup_logging(level, stream=stderr, environ=environ)
        return "the journal (journalctl -u gimbal-vbac)"
    isatty = getattr(stderr, "isatty", lambda: False)
    if not isatty():
        setup_logging(level, stream=stderr, environ=environ)
        name = getattr(stderr, "name", "")
        return f"{name}" if isinstance(name, str) and name.startswith("/") else "stderr (redirected)"
    path = Path(cfg.ui.log_file) if cfg.ui.log_file else default_log_file(environ)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        stream = open(path, "a", encoding="utf-8", buffering=1)    # line-buffered: tail -f
    except OSError as exc:
        # No file: logging stays off the screen anyway (a line over the UI is worse).
        setup_logging("CRITICAL", stream=stderr, environ=environ)
        return f"nowhere: cannot open {path}: {exc.strerror or exc}"
    setup_logging(level, stream=stream, style="console", environ=environ)
    return str(path)


class UiProcess:
    """``python -m gimbal_vbac.tui`` on this terminal, waiting for the controller's socket."""

    def __init__(self, socket_path: str, config_path: str | None, log_where: str,
                 wait_s: float = START_WAIT_S):
        self.args = [sys.executable, "-m", "gimbal_vbac.tui", "--socket", str(socket_path),
                     "--wait", f"{wait_s:g}", "--log-where", log_where]
        if config_path:
            self.args += ["--config", str(config_path)]
        self.proc: subprocess.Popen | None = None
        self._tty: IO | None = None

    def start(self) -> None:
        fds = {}
        try:
            self._tty = open("/dev/tty", "r+b", buffering=0)     # the controlling terminal
            fds = {"stdin": self._tty, "stdout": self._tty, "stderr": self._tty}
        except OSError:
            self._tty = None          # no controlling terminal: the UI inherits our streams
        self.proc = subprocess.Popen(self.args, **fds)

    def stop(self, timeout_s: float = 2.0) -> None:
        proc = self.proc
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if self._tty is not None:
            self._tty.close()
            self._tty = None
        _restore_terminal()


def _restore_terminal() -> None:
    """Leave the alternate screen the splash (or a killed UI) left, show the cursor."""
    try:
        with open("/dev/tty", "w") as tty:
            tty.write("\x1b[?1049l\x1b[?25h")
    except OSError:
        pass

    def wait(self) -> int | None:
        return None if self.proc is None else self.proc.wait()


# ---------------------------------------------------------------------------------------------
# Started before the CLI imports the controller (cli.main): the subcommand takes it over.
# ---------------------------------------------------------------------------------------------

_EARLY: dict = {}


def start_early(argv: list[str]) -> None:
    """For ``sim ... --tui`` and ``run ... --tui``: start the UI (and point the log away from
    the terminal) now, before the subcommands' imports (OpenCV, NumPy, the simulator: seconds
    on a small board). Anything unusual -- help, a config that does not load -- leaves it to
    the subcommand, which then reports the error as usual."""
    if not argv or argv[0] not in ("sim", "run") or "--tui" not in argv or \
            any(a in ("-h", "--help") for a in argv):
        return
    if argv[0] == "sim" and "--realtime" not in argv:
        return
    from .splash import splash
    try:
        with open("/dev/tty", "w") as tty:       # the terminal, even with 2>file
            splash(tty)                           # the first frame, before any import
    except OSError:
        return                                    # no terminal: nothing to start early
    from ..config import DEFAULT_CONFIG, SIM_CONFIG, ConfigError, load_config
    config_path = str(SIM_CONFIG if argv[0] == "sim" else DEFAULT_CONFIG)
    for i, a in enumerate(argv):
        if a == "--config" and i + 1 < len(argv):
            config_path = argv[i + 1]
        elif a.startswith("--config="):
            config_path = a.split("=", 1)[1]
    try:
        cfg = load_config(config_path)
    except ConfigError:
        _restore_terminal()                       # the subcommand prints the error
        return
    level = "WARNING" if argv[0] == "sim" and "--quiet" in argv else cfg.logging.level
    where = log_while_ui_owns_terminal(cfg, level)
    if argv[0] == "sim":
        import tempfile
        sock = os.path.join(tempfile.mkdtemp(prefix="gimbal-vbac-"), "control.sock")
    else:
        sock = cfg.telemetry.socket_path
    ui = UiProcess(sock, config_path, where)
    ui.start()
    _EARLY.update(ui=ui, where=where, command=argv[0])


def take_early(command: str) -> "UiProcess | None":
    """The UI :func:`start_early` started for ``command``, now owned by the caller."""
    if _EARLY.get("command") != command:
        return None
    ui = _EARLY.pop("ui", None)
    _EARLY.clear()
    return ui


def stop_early() -> None:
    """Stop an early UI nobody took over (the subcommand failed before it)."""
    ui = _EARLY.pop("ui", None)
    _EARLY.clear()
    if ui is not None:
        ui.stop()
