"""Touchscreen UI (Textual): ``gimbal-vbac tui`` and the in-process runners for ``--tui``.

- :func:`add_cli` registers the ``tui`` subcommand (attach to a running controller through the
  control socket; exit 1 with a clear message when none is running).
- :func:`run_tui` runs the UI in the calling (main) thread for a controller in this process;
  give ``controller_loop`` when the controller runs its own event loop in another thread (the
  recommended set-up: the UI's rendering then never runs inside the control loop's event loop).
- :func:`run_tui_async` runs the UI inside the current event loop, next to the controller.

Textual is imported lazily, so registering the subcommand costs the CLI nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import EXIT_FAILURE, EXIT_OK, EXIT_USAGE

if TYPE_CHECKING:
    from ..telemetry import Command, CommandResult, ControllerHandle, Telemetry
    from .app import GimbalApp

# (telemetry, numpy, Textual: imported where used, so `python -m gimbal_vbac.tui` can draw its
# first frame before the heavy imports)

__all__ = ["add_cli", "run_tui", "run_tui_async", "LoopBridge"]



class LoopBridge:
    """A :class:`ControllerHandle` for a controller whose event loop runs in another thread.

    ``snapshot()`` only reads a reference (the controller replaces its immutable snapshot);
    ``command()`` runs the controller's coroutine in the controller's loop and awaits the result
    from the UI's loop.
    """

    def __init__(self, handle: ControllerHandle, loop: asyncio.AbstractEventLoop):
        self._handle = handle
        self._loop = loop

    @property
    def connected(self) -> bool:
        """False once the controller's loop has stopped."""
        return self._loop.is_running()

    def snapshot(self) -> Telemetry:
        return self._handle.snapshot()

    async def command(self, cmd: Command) -> CommandResult:
        from ..telemetry import CommandResult
        if not self._loop.is_running():
            return CommandResult(False, "the controller is not running")
        fut = asyncio.run_coroutine_threadsafe(self._handle.command(cmd), self._loop)
        return await asyncio.wrap_future(fut)


class _EventLogHandler(logging.Handler):
    """Log records of the package go to the UI's log view (from any thread)."""

    def __init__(self, app: "GimbalApp", loop: asyncio.AbstractEventLoop):
        super().__init__(logging.INFO)
        self._app, self._loop = app, loop
        self.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            line = self.format(record)
            self._loop.call_soon_threadsafe(self._app.add_event, line)
        except RuntimeError:   # loop closed: the UI is gone
            pass


def _make_app(handle: ControllerHandle, config_path, refresh_hz, **kw) -> "GimbalApp":
    from .app import GimbalApp
    return GimbalApp(handle, config_path=config_path, refresh_hz=refresh_hz, **kw)


def open_touch(ui) -> tuple[object | None, str]:
    """The touchscreen to read for ``ui`` (a UiConfig), or None, and one line saying which
    (or why none): shown in the log and on the touch calibration screen."""
    from .touch import EvdevSource, find_touch_device, touch_wanted
    if not touch_wanted(ui):
        return None, f"ui.touch is {ui.touch!r} and this is not the Linux console"
    try:
        dev = find_touch_device(ui.touch_device)
    except ImportError:
        return None, "python-evdev is not installed (pip install evdev)"
    except PermissionError as exc:
        return None, str(exc)
    except OSError as exc:
        return None, f"ui.touch_device {ui.touch_device!r}: {exc.strerror or exc}"
    if dev is None:
        return None, ("no input device named like ui.touch_device "
                      f"{ui.touch_device!r}" if ui.touch_device else
                      "no touchscreen in /dev/input (no device with absolute touch position)")
    return EvdevSource(dev), f"reading {dev.name} ({dev.path})"


async def run_tui_async(handle: ControllerHandle, *, config_path: str | Path | None = None,
                        refresh_hz: float = 10.0, headless: bool = False, ui=None,
                        starting: str = "", log_where: str = "", touch_source=None,
                        on_app=None) -> int:
    """Run the UI in the current event loop until the operator quits; returns 0.

    While it runs, the package's log records go to the UI's log view instead of a terminal
    stream handler (which would write over the screen). ``ui``: the UiConfig (touch input);
    ``touch_source``: a touch source to use instead of looking for one (tests).
    ``on_app(app)``: called with the app before it runs (to attach a controller later).
    """
    from ..config import UiConfig
    ui = ui or UiConfig()
    status = "given"
    if touch_source is None:
        touch_source, status = open_touch(ui)
    app = _make_app(handle, config_path, refresh_hz, starting=starting, log_where=log_where,
                    touch_source=touch_source, touch_ui=ui, touch_status=status)
    if on_app is not None:
        on_app(app)
    handler = _EventLogHandler(app, asyncio.get_running_loop())
    root, pkg = logging.getLogger(), logging.getLogger("gimbal_vbac")
    muted = [h for h in root.handlers + pkg.handlers
             if type(h) is logging.StreamHandler and getattr(h.stream, "isatty", lambda: False)()]
    for h in muted:
        (root if h in root.handlers else pkg).removeHandler(h)
    pkg.addHandler(handler)
    if touch_source is None:
        logging.getLogger(__name__).info("touch: none: %s", status)
    try:
        await app.run_async(headless=headless)
    finally:
        pkg.removeHandler(handler)
        for h in muted:
            root.addHandler(h)
    return EXIT_OK if app.return_code in (None, 0) else EXIT_FAILURE


def run_tui(handle: ControllerHandle, *, config_path: str | Path | None = None,
            controller_loop: asyncio.AbstractEventLoop | None = None,
            refresh_hz: float = 10.0) -> int:
    """Run the UI in this (main) thread, blocking until the operator quits; returns 0.

    ``controller_loop``: the event loop (in another thread) the controller runs in; commands
    are then passed to it thread-safely. Without it the handle must be usable from the UI's
    own loop (e.g. a fake, or a controller that does not need its loop for commands).
    """
    h: ControllerHandle = LoopBridge(handle, controller_loop) if controller_loop else handle
    return asyncio.run(run_tui_async(h, config_path=config_path, refresh_hz=refresh_hz))


# --------------------------------------------------------------------------------------------
# gimbal-vbac tui
# --------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--socket", metavar="PATH",
                   help="control socket (default: telemetry.socket_path of --config, else "
                        "/run/gimbal-vbac/control.sock)")
    p.add_argument("--tcp", metavar="HOST:PORT",
                   help="attach over the controller's loopback TCP listener instead "
                        "(telemetry.tcp_port); the token comes from $GIMBAL_VBAC_TOKEN, else "
                        "telemetry.tcp_token of --config")
    p.add_argument("--config", metavar="FILE",
                   help="config file: socket path, UI refresh rate, touch settings (ui.*); "
                        "gains are saved to the file the controller reports it loaded")
    p.add_argument("--wait", type=float, metavar="S", default=0.0,
                   help="draw at once and wait up to S seconds for the controller to come up "
                        "(showing 'starting…'), instead of exiting 1 when none runs")
    p.add_argument("--log-where", metavar="TEXT", default="",
                   help=argparse.SUPPRESS)   # where the parent process logs (Log screen)


def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register ``tui`` on the CLI's subparsers; its ``func`` returns the exit code."""
    p = subparsers.add_parser(
        "tui", help="touchscreen UI attached to a running controller",
        description="Attach the touchscreen UI to a running controller through its control "
                    "socket. Exit status 1 when no controller is running.")
    add_arguments(p)
    p.set_defaults(func=_cmd_tui)
    return p


TOKEN_ENV = "GIMBAL_VBAC_TOKEN"


def _cmd_tui(args: argparse.Namespace) -> int:
    import os

    from ..config import Config, ConfigError, load_config
    cfg = None
    if args.config:
        try:
            cfg = load_config(args.config)
        except ConfigError as exc:
            for line in exc.errors:
                print(line, file=sys.stderr)
            return EXIT_USAGE
    if args.wait < 0:
        print(f"gimbal-vbac tui: --wait: expected a number of seconds >= 0, got {args.wait:g}",
              file=sys.stderr)
        return EXIT_USAGE
    tcp = None
    if args.tcp:
        host, _, port = args.tcp.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            print(f"gimbal-vbac tui: --tcp: expected HOST:PORT, got {args.tcp!r}", file=sys.stderr)
            return EXIT_USAGE
        token = os.environ.get(TOKEN_ENV) or (cfg.telemetry.tcp_token if cfg else None)
        if not token:
            print(f"gimbal-vbac tui: --tcp: no token (set ${TOKEN_ENV} or telemetry.tcp_token "
                  f"in --config)", file=sys.stderr)
            return EXIT_USAGE
        tcp = (host, int(port), token)
    tcfg = cfg.telemetry if cfg else Config.__dataclass_fields__["telemetry"].default_factory()
    path = args.socket or tcfg.socket_path
    try:
        return asyncio.run(attach(path, config_path=args.config, refresh_hz=tcfg.ui_refresh_hz,
                                  ui=cfg.ui if cfg else None, wait_s=args.wait, tcp=tcp,
                                  log_where=args.log_where))
    except KeyboardInterrupt:
        return 130


class _NotYet:
    """The handle while the controller is not up: nothing to show, every command refused."""

    connected = False

    def __init__(self, where: str):
        from ..telemetry import Telemetry
        self._snap = Telemetry(message=f"starting… waiting for the controller at {where}")

    def snapshot(self) -> Telemetry:
        return self._snap

    async def command(self, cmd: Command) -> CommandResult:
        from ..telemetry import CommandResult
        return CommandResult(False, "the controller is not up yet")


# How often a waiting UI tries to reach a controller that is starting.
WAIT_RETRY_S = 0.2


async def attach(socket_path: str | Path, *, config_path: str | Path | None = None,
                 refresh_hz: float = 10.0, headless: bool = False, ui=None,
                 wait_s: float = 0.0, tcp: tuple[str, int, str] | None = None,
                 log_where: str = "", touch_source=None, on_app=None) -> int:
    """Connect to the controller at ``socket_path`` (or over ``tcp`` = host, port, token) and
    run the UI on it; the exit status.

    ``wait_s`` > 0: the UI draws at once ("starting…") and keeps trying to connect for that
    long, so the screen is never blank while a controller starts. Once attached the UI stays
    up when the controller goes away (a service restart): the client reconnects on its own
    (:class:`~gimbal_vbac.service.socket_client.ReconnectingClient`) and the UI shows the link
    to the controller as down meanwhile. Gains are saved to the config file the controller
    reports (its hello), which wins over ``config_path``. ``on_app(app)``: called with the
    app before it runs (tests)."""
    from ..service.socket_client import ControlClient, ControllerNotRunning, ReconnectingClient

    where = f"{tcp[0]}:{tcp[1]}" if tcp else str(socket_path)

    async def connect() -> ControlClient:
        if tcp is not None:
            return await ControlClient.connect(host=tcp[0], port=tcp[1], token=tcp[2])
        return await ControlClient.connect(socket_path)

    async def subscribe(c: ControlClient) -> float:
        return await c.subscribe(refresh_hz, preview=True)

    async def open_handle() -> tuple[ReconnectingClient, str | None]:
        client = await connect()
        try:
            await subscribe(client)
        except (ConnectionError, ValueError) as exc:
            await client.close()
            raise ConnectionError(f"cannot subscribe to the controller's telemetry: {exc}") from None
        reported = client.server_info.get("config_path")
        return ReconnectingClient(client, connect, subscribe), reported

    def saved_to(reported: str | None) -> str | None:
        if reported and config_path and Path(reported).resolve() != Path(config_path).resolve():
            logging.getLogger(__name__).warning(
                "tui: the controller runs with %s, not %s: gains are saved to %s",
                reported, config_path, reported)
        return reported or (str(config_path) if config_path else None)

    if wait_s <= 0:
        try:
            handle, reported = await open_handle()
        except ControllerNotRunning as exc:
            print(f"gimbal-vbac tui: {exc}; start it with `gimbal-vbac run` (or the "
                  f"gimbal-vbac service)", file=sys.stderr)
            return EXIT_FAILURE
        except ConnectionError as exc:
            print(f"gimbal-vbac tui: cannot attach to the controller: {exc}", file=sys.stderr)
            return EXIT_FAILURE
        try:
            return await run_tui_async(handle, config_path=saved_to(reported),
                                       refresh_hz=refresh_hz, headless=headless, ui=ui,
                                       log_where=log_where, touch_source=touch_source,
                                       on_app=on_app)
        finally:
            await handle.close()

    opened: list = []
    waiting_for = f"waiting for the controller at {where}"

    async def wait_for_controller(app) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + wait_s
        last = ""
        while True:
            try:
                handle, reported = await open_handle()
                break
            except (ConnectionError, OSError) as exc:
                last = str(exc)
            if loop.time() >= deadline:
                app.starting = app.main_screen.starting = \
                    f"no controller after {wait_s:g} s at {where} ({last})"
                return
            await asyncio.sleep(WAIT_RETRY_S)
        opened.append(handle)
        app.set_handle(handle, saved_to(reported))

    tasks: list[asyncio.Task] = []

    def start_waiting(app) -> None:
        tasks.append(asyncio.get_running_loop().create_task(wait_for_controller(app)))
        if on_app is not None:
            on_app(app)

    try:
        return await run_tui_async(_NotYet(where), config_path=config_path, refresh_hz=refresh_hz,
                                   headless=headless, ui=ui, starting=waiting_for,
                                   log_where=log_where, touch_source=touch_source,
                                   on_app=start_waiting)
    finally:
        for t in tasks:
            t.cancel()
        for h in opened:
            await h.close()
