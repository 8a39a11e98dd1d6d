"""The control socket's server side: newline-delimited JSON over a Unix socket (optionally
loopback TCP), in the controller's event loop (protocol: :mod:`gimbal_vbac.service.requests`,
docs/ui.md).

Any request may carry an ``"id"`` (integer or short string), echoed in its reply. A request that
fails validation gets ``{"v":1,"type":"error","field":"rate_hz","message":"..."}`` and the
connection stays usable, within limits (below).

Nothing a client sends can hold the controller's event loop (issue 16; measured by
tools/bench_socket_abuse.py, docs/performance.md):

* ``data_received`` only appends the bytes to the client's buffer (the transport hands at most
  256 KiB at a time) and pauses reading once more than ``max_line_bytes`` wait unprocessed;
* the client's worker task takes lines from the buffer and handles them for at most
  ``WORK_SLICE_S`` of wall time, then yields to the loop, so a flood costs the loop one slice
  per iteration per client, never a whole chunk of lines; and a client's requests may use at
  most ``WORK_SHARE`` of the wall time (a token bucket of ``WORK_BURST_S``): beyond it its
  worker sleeps, so a flood cannot keep the loop (and the GIL) busy;
* a client is dropped at once on a failed or missing hello (the first request must be a
  hello, with the token on TCP), on a line over ``max_line_bytes``, after ``MALFORMED_MAX``
  lines that are not a JSON object or ``ERRORS_IN_A_ROW_MAX`` errors without a valid request
  between them, and when it has not said hello within ``HELLO_TIMEOUT_S``;
* the Unix socket (the operator, in the socket's group) and the TCP listener have separate
  pools of ``max_clients`` each, so TCP clients can never lock the UI out; a connection whose
  peer has already gone (EOF waiting in the kernel) does not count against the limit;
* a connection costs the loop a bounded amount of work whatever the rate of connects: each
  listener accepts at most ``ACCEPT_PER_WAKE`` connections per iteration of the loop (the
  rest wait in the kernel's queue of ``LISTEN_BACKLOG``, not refused), a full pool is swept
  of dead peers with one ``poll()`` of at most ``max_clients`` descriptors, the hello deadlines
  are one queue with one timer, and refusals and drops are logged as a summary at most every
  ``LOG_SUMMARY_S``, never a line per connection.

The server never waits for a client: output goes into the transport's buffer and a client whose
unsent output exceeds ``telemetry.client_buffer_bytes`` (it does not read) is dropped. Telemetry
is pulled from :meth:`ControllerHandle.snapshot` by the server's own pump task at the clients'
rates, so the control loop does no per-client work at all.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import grp
import hmac
import logging
import os
import select
import socket
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import __version__
from ..config import TelemetryConfig
from ..telemetry import CommandKind, CommandResult, ControllerHandle, Telemetry
from .requests import (COMMAND_TIMEOUT_S, PROTOCOL_VERSION, HelloRequest, RequestError, Subscribe,
                       Unsubscribe, encode, parse_request)

log = logging.getLogger(__name__)

__all__ = ["ControlServer", "ControlSocketError", "ServerStats"]

SERVER_NAME = "gimbal-vbac"
# Wall time a client's worker may spend on its requests before it yields to the event loop.
# 0.5 ms: one parse of a 64 KiB line, or ~25 hello requests; with the 8 clients of both pools
# all flooding, an iteration of the loop carries at most ~4 ms of request work (the 45 Hz
# frame period is 22 ms).
WORK_SLICE_S = 0.0005
# Share of wall time one client's requests may use, with bursts of up to WORK_BURST_S: 5 %
# is ~1000 requests a second, far beyond any UI or tool; eight flooding clients (both pools
# full) still leave the controller 60 % of the loop.
WORK_SHARE = 0.05
WORK_BURST_S = 0.010
# A client must say hello within this after connecting (an idle connection held a slot
# forever before; 2 s is far more than a local client needs and well under the UI's patience).
HELLO_TIMEOUT_S = 2.0
# Lines that are not a JSON object at all (not JSON, not UTF-8, too deep, huge numbers,
# duplicate keys) before the client is dropped: a program that speaks the protocol sends none.
MALFORMED_MAX = 3
# Errors in a row without a valid request between them before the client is dropped (a
# person typing requests by hand makes a few; a fuzzer makes thousands).
ERRORS_IN_A_ROW_MAX = 20
# After close(), how long unsent output (the last error) may take to go out before the
# connection is aborted: a peer that does not read must not keep the socket alive.
CLOSE_LINGER_S = 1.0
# The buffer is compacted (processed bytes dropped) once this many are behind the read point.
_COMPACT_BYTES = 65536
# How long a start-up probe waits for an existing socket to accept: a live server on the same
# machine accepts at once; a stale file refuses at once.
LIVE_PROBE_TIMEOUT_S = 0.5
# Idle wake-up of the pump when no client is subscribed (it is also woken by every subscribe).
PUMP_IDLE_S = 1.0
# Connections one listener accepts per iteration of the event loop. asyncio's own server
# accepts up to its listen backlog (100) in one callback, and each of those connections then
# costs ~10 callbacks (~0.15 ms of CPU) in the next iterations: a burst of rapid connects held
# the loop 24-51 ms (docs/performance.md section 7). Four keep a burst's work under ~1 ms per
# iteration; the listener stays readable, so the rest are taken on the next iterations: 1000
# queued connections were accepted, answered and closed in 0.2 s (~5000/s, the 2-core
# machine under load), far above what a client needs.
ACCEPT_PER_WAKE = 4
# The kernel's queue of connections not yet accepted: clients beyond the per-iteration accepts
# wait there instead of being refused (on the Unix socket a full queue fails the connect).
# Capped by net.core.somaxconn (4096 on current kernels).
LISTEN_BACKLOG = 1024
# After accept() fails (out of file descriptors: EMFILE, ENFILE, ENOBUFS) the listener rests
# this long before it tries again, as asyncio's own server does (trying again at once would
# fail at once: a busy loop, since the listener stays readable).
ACCEPT_RETRY_S = 1.0
# Refusals and drops are logged once, then counted and summed up in one line at most this
# often: a storm of connects must not cost a log line (a write to the journal) each.
LOG_SUMMARY_S = 10.0
# Hello deadlines looked at per timer callback; the rest on the next iteration (call_soon).
HELLO_SWEEP_MAX = 256


class ControlSocketError(Exception):
    """The server cannot start (socket in use, bad group, permissions); one line, for the user."""


@dataclass
class ServerStats:
    """Counters of a :class:`ControlServer`, for tests and for the timing-isolation measurement."""

    connections: int = 0          # connections admitted to a pool, total
    accepted: int = 0             # accept()ed connections (admitted or refused)
    accept_wakes: int = 0         # accept callbacks that took at least one connection
    accept_burst_max: int = 0     # most connections accepted in one callback
    accept_errors: int = 0        # accept() failures (out of descriptors: the listener rests)
    rejected_full: int = 0        # refused because max_clients of their pool were connected
    dropped_slow: int = 0         # dropped because their unsent output exceeded the limit
    auth_failures: int = 0        # dropped for a missing or failed hello (TCP: the token)
    hello_timeouts: int = 0       # dropped for not saying hello within HELLO_TIMEOUT_S
    dropped_malformed: int = 0    # dropped after MALFORMED_MAX / ERRORS_IN_A_ROW_MAX
    dead_swept: int = 0           # connections found closed by their peer when a pool was full
    sweeps: int = 0               # sweeps of a full pool (one poll() each)
    sweep_fds: int = 0            # descriptors polled by those sweeps, total
    log_lines: int = 0            # lines logged about refusals and drops (summaries included)
    errors_sent: int = 0          # error replies
    lines_too_long: int = 0       # request lines over max_line_bytes (the client is dropped)
    commands: int = 0             # commands passed to the controller
    telemetry_sent: int = 0       # telemetry lines written
    publish_calls: int = 0        # publish() passes
    publish_total_s: float = 0.0  # time spent inside publish()
    publish_max_s: float = 0.0    # longest publish() pass


class ClientConnection(asyncio.Protocol):
    """One client: a byte buffer read in bounded slices by its worker, line framing with a
    length limit, requests answered in order, bounded output."""

    def __init__(self, server: "ControlServer", tcp: bool):
        self.server = server
        self.tcp = tcp
        self.said_hello = False
        self.transport: asyncio.Transport | None = None
        self.buf = bytearray()
        self.pos = 0                  # start of the unprocessed bytes in buf
        self.scan = 0                 # where the search for the next b"\n" goes on
        self.data_ready = asyncio.Event()
        self.paused = False
        self.worker: asyncio.Task | None = None
        self.closed = False
        self.client_name = ""
        self.sub: Subscribe | None = None
        self.period_s = 0.0
        self.next_due = 0.0
        self.malformed = 0
        self.errors_in_a_row = 0
        self.peer = "tcp" if tcp else "unix"
        self._linger: asyncio.TimerHandle | None = None   # the abort after CLOSE_LINGER_S
        self.budget_s = WORK_BURST_S          # the token bucket of WORK_SHARE
        self.budget_t = time.perf_counter()
        self.throttled = 0                    # times the worker slept for its budget
        self._awaited_s = 0.0                 # of a slice, time spent awaiting the controller

    # -- asyncio.Protocol --------------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        srv = self.server
        if not srv.serving:               # accepted just before the server closed
            self.closed = True
            transport.abort()
            return
        pool = srv._pools[self.tcp]
        if len(pool) >= srv.cfg.max_clients:
            srv.sweep_dead(self.tcp)
        if len(pool) >= srv.cfg.max_clients:
            srv.stats.rejected_full += 1
            srv.note(f"{self.peer} client refused (too many clients)")
            self.send_error(None, f"too many clients (max_clients = {srv.cfg.max_clients}); "
                                  f"closing")
            self.closed = True
            self._shut()
            return
        srv.stats.connections += 1
        srv._conns.add(self)
        pool.add(self)
        srv._await_hello(self)
        self.worker = asyncio.get_running_loop().create_task(self._work())

    def data_received(self, data: bytes) -> None:
        # O(len(data)): no parsing here. The worker takes the lines in bounded slices.
        if self.closed:
            return
        self.buf += data
        self.data_ready.set()
        if not self.paused and len(self.buf) - self.pos > self.server.cfg.max_line_bytes \
                and self.transport is not None:
            self.paused = True
            self.transport.pause_reading()

    def eof_received(self) -> bool:
        return False                      # the peer closed its side: close ours

    def connection_lost(self, exc: Exception | None) -> None:
        self._forget()
        if self._linger is not None:      # closed in time: no abort to run later
            self._linger.cancel()
            self._linger = None
        if self.worker is not None:
            self.worker.cancel()

    # -- requests ----------------------------------------------------------------------------
    def _next_line(self) -> bytes | None:
        """The next complete line (without its newline), or None until more bytes arrive.
        A line over max_line_bytes drops the client."""
        limit = self.server.cfg.max_line_bytes
        idx = self.buf.find(b"\n", self.scan)
        if idx < 0:
            self.scan = len(self.buf)
            if len(self.buf) - self.pos > limit:
                self._too_long()
            return None
        if idx - self.pos > limit:
            self._too_long()
            return None
        line = bytes(self.buf[self.pos:idx])
        self.pos = self.scan = idx + 1
        return line

    def _compact(self) -> None:
        if self.pos >= _COMPACT_BYTES or (self.pos and self.pos == len(self.buf)):
            del self.buf[:self.pos]
            self.scan -= self.pos
            self.pos = 0
        if self.paused and len(self.buf) - self.pos < self.server.cfg.max_line_bytes // 2 \
                and self.transport is not None and not self.closed:
            self.paused = False
            self.transport.resume_reading()

    async def _work(self) -> None:
        while not self.closed:
            t0 = time.perf_counter()
            self.budget_s = min(WORK_BURST_S, self.budget_s + (t0 - self.budget_t) * WORK_SHARE)
            self.budget_t = t0
            if self.budget_s <= 0.0:          # over its share: wait until the bucket refills
                self.throttled += 1
                await asyncio.sleep(-self.budget_s / WORK_SHARE + 0.001)
                continue
            t_end = t0 + WORK_SLICE_S
            more = False
            while not self.closed:
                line = self._next_line()
                if line is None:
                    break
                if line.strip():
                    try:
                        await self._handle(line)
                    except asyncio.CancelledError:
                        raise
                    except Exception:  # a bug must not kill the connection's worker silently
                        log.exception("control socket: error handling a request")
                        self.send_error(None, "internal server error")
                if time.perf_counter() >= t_end:
                    more = True
                    break
            if self.closed:
                return
            # the slice's own work: waiting for the controller's answer costs the loop nothing
            self.budget_s -= time.perf_counter() - t0 - self._awaited_s
            self._awaited_s = 0.0
            self._compact()
            if more:
                await asyncio.sleep(0)          # the slice is used up: let the loop run
                continue
            self.data_ready.clear()
            await self.data_ready.wait()

    async def _handle(self, line: bytes) -> None:
        srv = self.server
        try:
            req_id, req = parse_request(line, srv.command_config)
        except RequestError as exc:
            self.send_error(exc.field, exc.message, exc.req_id)
            self._count_error(malformed=exc.field is None)
            return
        if not self.said_hello:
            if self.tcp:
                token = srv.cfg.tcp_token or ""
                if not (isinstance(req, HelloRequest) and req.token is not None
                        and hmac.compare_digest(req.token.encode(), token.encode())):
                    self.send_error("token", "a TCP client must first send hello with the token",
                                    req_id)
                    self._drop_unintroduced()
                    return
            elif not isinstance(req, HelloRequest):
                self.send_error("type", "expected 'hello' first (then subscribe or command); "
                                        "closing", req_id)
                self._drop_unintroduced()
                return
            self.said_hello = True        # its entry in the hello queue is skipped
        self.errors_in_a_row = 0
        if isinstance(req, HelloRequest):
            self.client_name = req.client
            self.send({"type": "hello", "id": req_id, "server": SERVER_NAME,
                       "version": __version__, "protocol": PROTOCOL_VERSION,
                       "max_rate_hz": srv.cfg.max_rate_hz,
                       "commands": [k.value for k in CommandKind],
                       "config_path": srv.config_path})
        elif isinstance(req, Subscribe):
            rate = min(req.rate_hz, srv.cfg.max_rate_hz)
            self.sub = dataclasses.replace(req, rate_hz=rate)
            self.period_s = 1.0 / rate
            self.next_due = asyncio.get_running_loop().time()
            self.send({"type": "subscribed", "id": req_id, "rate_hz": rate,
                       "capped": rate < req.rate_hz, "points": req.points,
                       "preview": req.preview})
            srv._wake.set()
        elif isinstance(req, Unsubscribe):
            self.sub = None
            self.send({"type": "unsubscribed", "id": req_id})
        else:
            cmd = req.command
            srv.stats.commands += 1
            t_wait = time.perf_counter()
            try:
                res = await asyncio.wait_for(srv.controller.command(cmd), COMMAND_TIMEOUT_S)
            except asyncio.TimeoutError:
                res = CommandResult(False, f"controller did not answer within "
                                           f"{COMMAND_TIMEOUT_S:g} s")
            except Exception as exc:  # the controller's bug, reported to the operator
                log.exception("control socket: controller raised on %s", cmd.kind.value)
                res = CommandResult(False, f"controller error: {exc}")
            self._awaited_s += time.perf_counter() - t_wait
            reply = {"type": "result", "id": req_id, "kind": cmd.kind.value, "ok": res.ok,
                     "message": res.message}
            if getattr(res, "data", None) is not None:
                reply["data"] = res.data
            self.send(reply)

    def _count_error(self, malformed: bool) -> None:
        if not self.said_hello:           # nothing but a valid hello opens a connection
            self._drop_unintroduced()
            return
        self.errors_in_a_row += 1
        self.malformed += malformed
        if self.malformed >= MALFORMED_MAX or self.errors_in_a_row >= ERRORS_IN_A_ROW_MAX:
            self.server.stats.dropped_malformed += 1
            self.server.note(f"{self.peer} client dropped (malformed requests)")
            what = (f"{self.malformed} lines that are not a JSON object"
                    if self.malformed >= MALFORMED_MAX
                    else f"{self.errors_in_a_row} errors in a row")
            self.send_error(None, f"{what}; closing")
            self.close()

    def _drop_unintroduced(self) -> None:
        self.server.stats.auth_failures += 1
        self.server.note(f"{self.peer} client dropped (no valid hello"
                         + (" with the token)" if self.tcp else ")"))
        self.close()

    def hello_timeout(self) -> None:
        """The hello deadline passed (called by the server's hello queue)."""
        if not self.said_hello and not self.closed:
            self.server.stats.hello_timeouts += 1
            self.server.note(f"{self.peer} client dropped (no hello within "
                             f"{HELLO_TIMEOUT_S:g} s)")
            self.send_error(None, f"no hello within {HELLO_TIMEOUT_S:g} s; closing")
            self.close()

    def _too_long(self) -> None:
        self.server.stats.lines_too_long += 1
        self.server.note(f"{self.peer} client dropped (line too long)")
        self.send_error(None, f"line longer than {self.server.cfg.max_line_bytes} bytes; "
                              f"closing")
        self.close()

    # -- output ------------------------------------------------------------------------------
    def send(self, obj: dict[str, Any]) -> None:
        self.write(encode({"v": PROTOCOL_VERSION, **obj}))

    def send_error(self, field: str | None, message: str, req_id: Any = None) -> None:
        self.server.stats.errors_sent += 1
        self.send({"type": "error", "id": req_id, "field": field, "message": message})

    def write(self, data: bytes) -> None:
        """Queue output without waiting; drop the client if its backlog is over the limit."""
        t = self.transport
        if t is None or self.closed or t.is_closing():
            return
        t.write(data)
        if t.get_write_buffer_size() > self.server.cfg.client_buffer_bytes:
            self.server.stats.dropped_slow += 1
            self.server.note(f"{self.peer} client dropped (not reading its output, over "
                             f"client_buffer_bytes)", logging.WARNING)
            self._forget()
            t.abort()

    def fileno(self) -> int | None:
        """The connection's descriptor while it is open (for the server's sweep)."""
        t = self.transport
        if t is None or self.closed or t.is_closing():
            return None
        tsock = t.get_extra_info("socket")
        return None if tsock is None else tsock.fileno()

    def _forget(self) -> None:
        """Stop everything of this client: no more reading, parsing, telemetry."""
        self.closed = True
        self.server._conns.discard(self)
        self.server._pools[self.tcp].discard(self)
        self.buf = bytearray()
        self.pos = self.scan = 0
        self.data_ready.set()             # the worker wakes up and ends

    def close(self) -> None:
        t = self.transport
        if t is not None and not self.closed:
            self._forget()
            if self.paused:
                self.paused = False
                t.resume_reading()        # drain (and discard) while the last error goes out
            self._shut()

    def _shut(self) -> None:
        """Close the connection so that its last reply arrives: send what is queued and a
        FIN (write_eof), keep reading and discarding (closing with unread input would reset
        the connection, and the peer would lose the reply), and abort after CLOSE_LINGER_S
        if the peer has not closed by then (a peer that closes in time cancels the abort)."""
        t = self.transport
        if t is None or t.is_closing():
            return
        if t.can_write_eof():
            try:
                t.write_eof()
            except OSError:               # the peer is already gone (reset)
                t.abort()
                return
            self._linger = asyncio.get_running_loop().call_later(CLOSE_LINGER_S, t.abort)
        else:
            t.close()


# poll() events of a peer that is gone: it shut its writing side down (POLLRDHUP), hung up or
# reset the connection.
_GONE_EVENTS = getattr(select, "POLLRDHUP", 0) | select.POLLHUP | select.POLLERR


class _Listener:
    """One listening socket served with :meth:`ControlServer._accept` as its reader."""

    def __init__(self, sock: socket.socket, tcp: bool):
        self.sock = sock
        self.tcp = tcp
        self.resting: asyncio.TimerHandle | None = None


class ControlServer:
    """The controller's side of the socket. Runs in the controller's event loop.

    ``async with ControlServer(controller, cfg.telemetry, config_path=...) as srv: ...``, or
    ``await srv.start()`` / ``await srv.close()``. ``start`` raises ControlSocketError with one
    line for the user when the socket cannot be served.
    """

    def __init__(self, controller: ControllerHandle, cfg: TelemetryConfig, *,
                 config_path: str | os.PathLike | None = None, pump: bool = True,
                 command_config: Any = None):
        """``pump=False``: no telemetry task; the owner calls :meth:`publish` itself.
        ``command_config``: the controller's whole Config, for the command limits that depend
        on it (the gain bound on camera.fps); None checks against the defaults (the
        controller checks again with its own config either way)."""
        self.controller = controller
        self.command_config = command_config
        self.pump = pump
        self.cfg = cfg
        self.config_path = str(config_path) if config_path else None
        self.stats = ServerStats()
        self.path = Path(cfg.socket_path)
        self.tcp_port: int | None = None       # the bound TCP port, when listening
        self._conns: set[ClientConnection] = set()
        # the two pools (False: the Unix socket's, True: TCP's), for O(1) admission
        self._pools: dict[bool, set[ClientConnection]] = {False: set(), True: set()}
        self._listeners: list[_Listener] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self.serving = False                    # between start() and close()
        # connections waiting for their hello, in order of their deadline (all have the same
        # timeout, so the order of connecting), and the one timer for the first of them
        self._hello_queue: collections.deque[tuple[float, ClientConnection]] = \
            collections.deque()
        self._hello_timer: asyncio.Handle | None = None
        # the rate-limited log of refusals and drops: what was counted since the last line
        self._log_t = -float("inf")
        self._log_counts: collections.Counter[str] = collections.Counter()
        self._log_level = logging.INFO
        self._log_timer: asyncio.TimerHandle | None = None
        self._pump: asyncio.Task | None = None
        self._wake = asyncio.Event()
        self._inode: int | None = None

    @property
    def n_clients(self) -> int:
        """Connected (accepted) clients."""
        return len(self._conns)

    def pool_size(self, tcp: bool) -> int:
        """Clients of one pool: the Unix socket's (tcp False) or the TCP listener's."""
        return len(self._pools[tcp])

    def sweep_dead(self, tcp: bool) -> int:
        """Close the pool's connections whose peers have already gone (a client that
        connects and closes at once leaves its EOF for a later loop iteration); returns how
        many. Called only when a pool is full, so rapid connects never see a false refusal;
        one ``poll()`` of the pool's (at most ``max_clients``) descriptors, POLLRDHUP telling
        a peer that shut its side even with its last request still unread (Linux)."""
        self.stats.sweeps += 1
        by_fd: dict[int, ClientConnection] = {}
        dead = []
        for c in self._pools[tcp]:
            fd = c.fileno()
            if fd is None:
                dead.append(c)
            else:
                by_fd[fd] = c
        if by_fd:
            p = select.poll()
            for fd in by_fd:
                p.register(fd, _GONE_EVENTS)
            self.stats.sweep_fds += len(by_fd)
            dead += [by_fd[fd] for fd, ev in p.poll(0) if ev & _GONE_EVENTS]
        for c in dead:
            if c.closed:                  # its transport is closing: only the pool forgets it
                self._pools[tcp].discard(c)
            else:
                c.close()
        self.stats.dead_swept += len(dead)
        return len(dead)

    # -- accepting ---------------------------------------------------------------------------
    def _accept(self, lst: _Listener) -> None:
        """The listener is readable: accept at most ACCEPT_PER_WAKE connections (the loop
        calls this again on its next iteration while more wait in the kernel's queue)."""
        loop = self._loop
        assert loop is not None
        n = 0
        while n < ACCEPT_PER_WAKE:
            try:
                conn, _ = lst.sock.accept()
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionAbortedError:       # the peer reset it while it was queued
                continue
            except OSError as exc:        # out of descriptors (EMFILE, ...), or worse
                self.stats.accept_errors += 1
                self.note(f"{'tcp' if lst.tcp else 'unix'} accept failed "
                          f"({exc.strerror or exc}); listener paused for {ACCEPT_RETRY_S:g} s",
                          logging.ERROR)
                loop.remove_reader(lst.sock.fileno())
                lst.resting = loop.call_later(ACCEPT_RETRY_S, self._resume_accept, lst)
                break
            n += 1
            conn.setblocking(False)
            loop.create_task(self._connect(conn, lst.tcp))
        if n:
            self.stats.accepted += n
            self.stats.accept_wakes += 1
            self.stats.accept_burst_max = max(self.stats.accept_burst_max, n)

    def _resume_accept(self, lst: _Listener) -> None:
        lst.resting = None
        if lst in self._listeners and self._loop is not None:
            self._loop.add_reader(lst.sock.fileno(), self._accept, lst)

    async def _connect(self, conn: socket.socket, tcp: bool) -> None:
        """The transport and protocol of an accepted socket (asyncio's public way)."""
        loop = self._loop
        assert loop is not None
        try:
            await loop.connect_accepted_socket(lambda: ClientConnection(self, tcp), conn)
        except OSError:                   # reset before the transport was set up
            conn.close()

    # -- hello deadlines ---------------------------------------------------------------------
    def _await_hello(self, c: ClientConnection) -> None:
        loop = self._loop
        assert loop is not None
        self._hello_queue.append((loop.time() + HELLO_TIMEOUT_S, c))
        if self._hello_timer is None:
            self._hello_timer = loop.call_at(self._hello_queue[0][0], self._hello_due)

    def _hello_due(self) -> None:
        """Drop the clients whose hello deadline passed; entries of clients that said hello
        or are gone are skipped (O(1) each, at most HELLO_SWEEP_MAX per call)."""
        self._hello_timer = None
        loop = self._loop
        if loop is None:
            return
        now = loop.time()
        q = self._hello_queue
        for _ in range(HELLO_SWEEP_MAX):
            if not q or q[0][0] > now:
                break
            _, c = q.popleft()
            c.hello_timeout()
        else:
            if q and q[0][0] <= now:
                self._hello_timer = loop.call_soon(self._hello_due)
                return
        if q:
            self._hello_timer = loop.call_at(q[0][0], self._hello_due)

    # -- the log of refusals and drops -------------------------------------------------------
    def note(self, what: str, level: int = logging.INFO) -> None:
        """Log a refusal or a drop (``what``: "tcp client refused (...)"): the first after a
        quiet LOG_SUMMARY_S at once, the rest counted and summed up in one line LOG_SUMMARY_S
        after the last line."""
        loop = self._loop
        now = loop.time() if loop is not None else time.monotonic()
        if now - self._log_t >= LOG_SUMMARY_S and not self._log_counts:
            self._log_t = now
            self.stats.log_lines += 1
            log.log(level, "control socket: %s", what)
            return
        self._log_counts[what] += 1
        self._log_level = max(self._log_level, level)
        if self._log_timer is None and loop is not None:
            self._log_timer = loop.call_at(self._log_t + LOG_SUMMARY_S, self._log_summary)

    def _log_summary(self) -> None:
        self._log_timer = None
        if not self._log_counts:
            return
        span = (self._loop.time() if self._loop is not None else time.monotonic()) - self._log_t
        self._log_t += span
        self.stats.log_lines += 1
        log.log(self._log_level, "control socket, last %.0f s: %s", span,
                ", ".join(f"{n} x {what}" for what, n in sorted(self._log_counts.items())))
        self._log_counts.clear()
        self._log_level = logging.INFO

    async def __aenter__(self) -> "ControlServer":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def start(self) -> None:
        loop = self._loop = asyncio.get_running_loop()
        gid = self._group_id()
        await self._clear_stale()
        # Our own listening sockets and accept callback rather than loop.create_unix_server /
        # create_server: asyncio's accepts a whole listen backlog per wake-up (see
        # ACCEPT_PER_WAKE); everything after accept() is asyncio's (connect_accepted_socket).
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            usock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                usock.bind(str(self.path))
                usock.listen(LISTEN_BACKLOG)
            except OSError:
                usock.close()
                raise
        except OSError as exc:
            raise ControlSocketError(f"cannot listen on {self.path}: {exc.strerror or exc}") \
                from None
        self._serve(usock, tcp=False)
        try:
            self._inode = os.stat(self.path).st_ino
            os.chmod(self.path, int(self.cfg.socket_mode, 8))
            if gid is not None:
                os.chown(self.path, -1, gid)
        except OSError as exc:
            await self.close()
            raise ControlSocketError(f"cannot set mode {self.cfg.socket_mode} / group "
                                     f"{self.cfg.group!r} on {self.path}: "
                                     f"{exc.strerror or exc} (is this user a member of the "
                                     f"group?)") from None
        if self.cfg.tcp_port:
            try:
                tsock = socket.create_server(("127.0.0.1", self.cfg.tcp_port),
                                             backlog=LISTEN_BACKLOG)
            except OSError as exc:
                await self.close()
                raise ControlSocketError(f"cannot listen on 127.0.0.1:{self.cfg.tcp_port}: "
                                         f"{exc.strerror or exc}") from None
            self._serve(tsock, tcp=True)
            self.tcp_port = tsock.getsockname()[1]
        if self.pump:
            self._pump = loop.create_task(self._run_pump())
        log.info("control socket on %s%s", self.path,
                 f" and 127.0.0.1:{self.tcp_port}" if self.tcp_port else "")

    def _serve(self, sock: socket.socket, tcp: bool) -> None:
        assert self._loop is not None
        self.serving = True
        sock.setblocking(False)
        lst = _Listener(sock, tcp)
        self._listeners.append(lst)
        self._loop.add_reader(sock.fileno(), self._accept, lst)

    @property
    def listen_addresses(self) -> list[Any]:
        """The bound addresses: the socket path, then ("127.0.0.1", port) when listening on
        TCP."""
        return [lst.sock.getsockname() for lst in self._listeners]

    def _group_id(self) -> int | None:
        if not self.cfg.group:
            return None
        try:
            return grp.getgrnam(self.cfg.group).gr_gid
        except KeyError:
            raise ControlSocketError(f"telemetry.group: no such group {self.cfg.group!r} "
                                     f"(create it, or set group: null)") from None

    async def _clear_stale(self) -> None:
        """Remove a socket file left by a dead server; refuse if a live one answers on it."""
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise ControlSocketError(f"{self.path} exists and is not a socket; not touching it")
        try:
            _, writer = await asyncio.wait_for(asyncio.open_unix_connection(str(self.path)),
                                               LIVE_PROBE_TIMEOUT_S)
        except (ConnectionRefusedError, FileNotFoundError):
            log.info("control socket: removing stale %s", self.path)
            self.path.unlink(missing_ok=True)
            return
        except (asyncio.TimeoutError, OSError):
            pass
        else:
            writer.close()
        raise ControlSocketError(f"another controller is already serving {self.path}")

    async def close(self) -> None:
        if self._pump is not None:
            self._pump.cancel()
            try:
                await self._pump
            except asyncio.CancelledError:
                pass
            self._pump = None
        self.serving = False
        for lst in self._listeners:
            if lst.resting is not None:
                lst.resting.cancel()
            else:
                self._loop.remove_reader(lst.sock.fileno())
            lst.sock.close()
        self._listeners.clear()
        for c in list(self._conns):
            c.close()
        if self._hello_timer is not None:
            self._hello_timer.cancel()
            self._hello_timer = None
        self._hello_queue.clear()
        if self._log_timer is not None:
            self._log_timer.cancel()
            self._log_summary()
        try:  # remove our socket file, not one a later server put in its place
            if self._inode is not None and os.stat(self.path).st_ino == self._inode:
                self.path.unlink()
        except FileNotFoundError:
            pass
        self._inode = None

    # -- telemetry ---------------------------------------------------------------------------
    def publish(self, snap: Telemetry | None = None, now: float | None = None) -> int:
        """Send ``snap`` (default: the controller's snapshot) to every subscriber that is due.

        Never waits: each line goes into the client's transport buffer, and a client over its
        buffer limit is dropped. Returns the number of lines written. The pump calls this at the
        subscribers' rates; tests call it directly with an explicit ``now``.
        """
        t0 = asyncio.get_running_loop().time()
        now = t0 if now is None else now
        due = [c for c in self._conns if c.sub is not None and c.said_hello
               and now >= c.next_due]
        if not due:
            return 0
        if snap is None:
            snap = self.controller.snapshot()
        lines: dict[tuple[bool, bool], bytes] = {}
        sent = 0
        for c in due:
            assert c.sub is not None
            key = (c.sub.points, c.sub.preview)
            if key not in lines:
                lines[key] = encode({"v": PROTOCOL_VERSION, "type": "telemetry",
                                     "data": snap.to_json(with_points=key[0],
                                                          with_preview=key[1])})
            c.next_due += c.period_s
            if c.next_due <= now:
                c.next_due = now + c.period_s
            c.write(lines[key])
            sent += 1
        self.stats.telemetry_sent += sent
        dt = asyncio.get_running_loop().time() - t0
        self.stats.publish_calls += 1
        self.stats.publish_total_s += dt
        self.stats.publish_max_s = max(self.stats.publish_max_s, dt)
        return sent

    async def _run_pump(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            subs = [c.next_due for c in self._conns if c.sub is not None]
            delay = max(0.0, min(subs) - loop.time()) if subs else PUMP_IDLE_S
            self._wake.clear()
            try:
                await asyncio.wait_for(self._wake.wait(), delay)
            except asyncio.TimeoutError:
                pass
            try:
                self.publish()
            except Exception:  # e.g. a controller snapshot that cannot be serialised
                log.exception("control socket: publish failed")
                await asyncio.sleep(PUMP_IDLE_S)


# --------------------------------------------------------------------------------------------
# Client
# --------------------------------------------------------------------------------------------
