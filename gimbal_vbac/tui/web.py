"""``gimbal-vbac web``: the same touchscreen UI in a browser, served by textual-serve.

Each browser tab gets its own UI process (``python -m gimbal_vbac.tui``, Textual's web
driver), attached to the controller through the control socket -- the Unix socket, or the
loopback TCP listener with ``telemetry.tcp_token`` (passed in the environment, never on a
command line) -- exactly as the console UI is. Nothing runs in the controller's process.

The page is textual-serve's, without its web font (the board may have no internet), with
URLs built from the request's own Host (a phone reaches the board by its address, whatever
``--host`` was). Anyone who can open the page can command the gimbal: on any address but
loopback a page token is required (``--token``, or one is generated and printed with the
URL); the page and its websocket check it.
"""

from __future__ import annotations

import argparse
import hmac
import ipaddress
import os
import secrets
import shlex
import sys
from pathlib import Path
from typing import Any

from ..errors import EXIT_OK, EXIT_USAGE

__all__ = ["add_cli", "ui_command", "make_server"]

TEMPLATES = Path(__file__).resolve().parent / "web_templates"
DEFAULT_PORT = 8018
# The UI process waits this long for the controller (a tab opened while it restarts).
UI_WAIT_S = 30.0


def ui_command(*, socket_path: str | None, tcp: str | None, config_path: str | None) -> str:
    """The shell command textual-serve runs per browser tab (textual-serve uses a shell)."""
    argv = [sys.executable, "-m", "gimbal_vbac.tui", "--wait", f"{UI_WAIT_S:g}"]
    if tcp:
        argv += ["--tcp", tcp]
    elif socket_path:
        argv += ["--socket", socket_path]
    if config_path:
        argv += ["--config", config_path]
    return " ".join(shlex.quote(a) for a in argv)


def _is_loopback(host: str) -> bool:
    if host in ("localhost", ""):
        return host == "localhost"
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def make_server(command: str, host: str, port: int, token: str | None, title: str):
    """A textual-serve Server with our template, request-relative URLs and the page token."""
    import aiohttp_jinja2
    from aiohttp import web
    from textual_serve.server import Server, to_int

    class GimbalServer(Server):
        def __init__(self) -> None:
            super().__init__(command, host=host, port=port, title=title,
                             templates_path=str(TEMPLATES))

        def _check_token(self, request: web.Request) -> None:
            if token is None:
                return
            got = request.query.get("token", "")
            if not hmac.compare_digest(got.encode(), token.encode()):
                raise web.HTTPForbidden(text="gimbal-vbac web: this page needs its token "
                                             "(?token=..., printed when the server started)")

        @aiohttp_jinja2.template("app_index.html")
        async def handle_index(self, request: web.Request) -> dict[str, Any]:
            self._check_token(request)
            origin = f"{request.scheme}://{request.host}"
            ws = ("wss" if request.scheme == "https" else "ws") + f"://{request.host}" + \
                str(request.app.router["websocket"].url_for())
            if token is not None:
                ws += f"?token={token}"
            static = origin + str(request.app.router["static"].url_for(filename="/")).rstrip("/") + "/"
            return {"font_size": to_int(request.query.get("fontsize", "16"), 16),
                    "app_websocket_url": ws, "config": {"static": {"url": static}},
                    "application": {"name": self.title}, "ping_url": ""}

        async def handle_websocket(self, request: web.Request):
            self._check_token(request)
            return await super().handle_websocket(request)

        async def on_startup(self, app) -> None:
            url = f"http://{host if host not in ('0.0.0.0', '::') else '<this-board>'}:{port}/"
            if token is not None:
                url += f"?token={token}"
            print(f"gimbal-vbac web: serving the UI on {url}", flush=True)

    return GimbalServer()


def add_cli(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "web", help="the touchscreen UI in a browser (textual-serve)",
        description="Serve the UI to browsers (a phone, a laptop): each tab runs the UI "
                    "attached to the running controller through its control socket.")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; 0.0.0.0 for the network, "
                        "which requires the page token)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT})")
    p.add_argument("--config", metavar="FILE",
                   help="config file: the control socket (telemetry.socket_path, or tcp_port "
                        "with tcp_token), where gains are saved")
    p.add_argument("--socket", metavar="PATH", help="control socket (overrides --config)")
    p.add_argument("--tcp", action="store_true",
                   help="attach over 127.0.0.1:telemetry.tcp_port with telemetry.tcp_token "
                        "(from --config) instead of the Unix socket")
    p.add_argument("--token", metavar="TOKEN",
                   help="page token (default: none on loopback, a random one otherwise; "
                        f"also ${'GIMBAL_VBAC_WEB_TOKEN'})")
    p.set_defaults(func=_cmd_web)
    return p


def _cmd_web(args: argparse.Namespace) -> int:
    from ..config import ConfigError, TelemetryConfig, load_config
    from . import TOKEN_ENV
    if not 0 < args.port < 65536:
        print(f"gimbal-vbac web: --port: expected 1..65535, got {args.port}", file=sys.stderr)
        return EXIT_USAGE
    tcfg = TelemetryConfig()
    if args.config:
        try:
            tcfg = load_config(args.config).telemetry
        except ConfigError as exc:
            for line in exc.errors:
                print(line, file=sys.stderr)
            return EXIT_USAGE
    tcp = None
    if args.tcp:
        if not tcfg.tcp_port or not tcfg.tcp_token:
            print("gimbal-vbac web: --tcp: needs telemetry.tcp_port and telemetry.tcp_token "
                  "in --config", file=sys.stderr)
            return EXIT_USAGE
        tcp = f"127.0.0.1:{tcfg.tcp_port}"
        os.environ[TOKEN_ENV] = tcfg.tcp_token        # inherited by the UI processes only
    try:
        import textual_serve  # noqa: F401
    except ImportError:
        print("gimbal-vbac web: textual-serve is not installed (pip install textual-serve)",
              file=sys.stderr)
        return EXIT_USAGE
    token = args.token or os.environ.get("GIMBAL_VBAC_WEB_TOKEN") or None
    if token is None and not _is_loopback(args.host):
        token = secrets.token_urlsafe(12)
    command = ui_command(socket_path=args.socket or tcfg.socket_path, tcp=tcp,
                         config_path=args.config)
    server = make_server(command, args.host, args.port, token, "gimbal-vbac")
    server.serve()
    return EXIT_OK
