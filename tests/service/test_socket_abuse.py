"""The control socket under attack (issue 16): bounded work, drops, hello deadline, pools.

Each test asserts a structural property that holds however fast the machine is: how many
lines were parsed before a drop, how often the worker yielded, who got a slot. The stall
figures themselves are measured by tools/bench_socket_abuse.py (docs/performance.md).
"""

from __future__ import annotations

import asyncio
import json
import logging
import socket
from pathlib import Path

import pytest

from fake_controller import FakeController, make_telemetry
from gimbal_vbac.config import TelemetryConfig
from gimbal_vbac.service import socket_server
from gimbal_vbac.service.socket_client import ControlClient
from gimbal_vbac.service.socket_server import (ACCEPT_PER_WAKE, ERRORS_IN_A_ROW_MAX,
                                               MALFORMED_MAX, ControlServer)
from gimbal_vbac.telemetry import Command, CommandKind, State
from test_socket import Raw, free_port

HELLO = b'{"v":1,"type":"hello","client":"t"}\n'


def tcfg(tmp_path: Path, **over) -> TelemetryConfig:
    return TelemetryConfig(**{"socket_path": str(tmp_path / "c.sock"), **over})


@pytest.fixture
async def fake():
    fc = FakeController(make_telemetry(State.IDLE))
    task = asyncio.get_running_loop().create_task(fc.run_loop())
    yield fc
    task.cancel()


async def lines_until_eof(raw: Raw, timeout: float = 5.0) -> list[dict]:
    out = []
    while True:
        line = await asyncio.wait_for(raw.reader.readline(), timeout)
        if not line:
            return out
        out.append(json.loads(line))


async def test_a_flood_of_garbage_is_parsed_only_until_the_drop(tmp_path, fake, caplog):
    """One 256 KiB write of "x\\n" lines (131 072 of them): MALFORMED_MAX are parsed and
    answered, then the client is dropped; the rest is never looked at."""
    async with ControlServer(fake, tcfg(tmp_path)) as srv:
        raw = await Raw.open(srv.path)
        errors0 = srv.stats.errors_sent
        await raw.send(b"x\n" * (128 * 1024))
        got = await lines_until_eof(raw)
        assert [m["field"] for m in got] == [None] * (MALFORMED_MAX + 1)
        assert "malformed JSON" in got[0]["message"]
        assert f"{MALFORMED_MAX} lines that are not a JSON object; closing" in got[-1]["message"]
        assert srv.stats.errors_sent - errors0 == MALFORMED_MAX + 1
        assert srv.stats.dropped_malformed == 1 and srv.n_clients == 0
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


async def test_requests_are_handled_in_slices_that_yield(tmp_path, fake, monkeypatch):
    """With a zero slice every request is followed by a yield: 1000 hellos in one write
    interleave with 1000+ iterations of another task, and all are answered in order."""
    monkeypatch.setattr(socket_server, "WORK_SLICE_S", 0.0)
    async with ControlServer(fake, tcfg(tmp_path, client_buffer_bytes=1 << 22)) as srv:
        raw = await Raw.open(srv.path)
        ticks = 0

        async def ticker():
            nonlocal ticks
            while True:
                await asyncio.sleep(0)
                ticks += 1
        t = asyncio.get_running_loop().create_task(ticker())
        n = 1000
        await raw.send(b"".join(b'{"v":1,"type":"hello","id":%d}\n' % i for i in range(n)))
        ids = [(await raw.reply())["id"] for _ in range(n)]
        t.cancel()
        assert ids == list(range(n))
        assert ticks >= n - 1


async def test_blank_lines_cost_slices_not_the_loop(tmp_path, fake, monkeypatch):
    """131 072 blank lines, then a hello: the hello is answered, after many yields."""
    monkeypatch.setattr(socket_server, "WORK_SLICE_S", 0.0)
    async with ControlServer(fake, tcfg(tmp_path)) as srv:
        raw = await Raw.open(srv.path)
        yields = 0
        real_sleep = asyncio.sleep

        async def counting_sleep(delay, *a, **k):
            nonlocal yields
            if delay == 0:
                yields += 1
            return await real_sleep(delay, *a, **k)
        monkeypatch.setattr(socket_server.asyncio, "sleep", counting_sleep)
        await raw.send(b"\n" * 131072 + HELLO)
        assert (await raw.reply(timeout=30))["type"] == "hello"
        assert yields >= 131072 // 2          # a slice ends after every line here
        assert srv.n_clients == 1


async def test_reading_pauses_while_the_queue_is_full(tmp_path, fake):
    """While a command waits for the controller, the client's bytes pile up to
    max_line_bytes and reading pauses (backpressure through the kernel), then resumes."""
    fake.command_delay_s = 0.3
    cfg = tcfg(tmp_path, max_line_bytes=4096)
    async with ControlServer(fake, cfg) as srv:
        raw = await Raw.open(srv.path)
        conn = next(iter(srv._conns))
        await raw.send(json.dumps({"v": 1, "type": "command", "kind": "hold", "id": 1}).encode()
                       + b"\n" + HELLO * 400)          # ~14 kB behind a slow command
        await asyncio.sleep(0.1)
        assert conn.paused and len(conn.buf) - conn.pos > cfg.max_line_bytes
        assert (await raw.reply())["type"] == "result"
        for _ in range(400):
            assert (await raw.reply())["type"] == "hello"
        assert not conn.paused and srv.n_clients == 1


async def test_errors_in_a_row_drop_the_client(tmp_path, fake):
    async with ControlServer(fake, tcfg(tmp_path)) as srv:
        raw = await Raw.open(srv.path)
        bad = json.dumps({"v": 1, "type": "subscribe", "rate_hz": "fast"}).encode() + b"\n"
        await raw.send(bad * (ERRORS_IN_A_ROW_MAX + 50))
        got = await lines_until_eof(raw)
        assert len(got) == ERRORS_IN_A_ROW_MAX + 1
        assert f"{ERRORS_IN_A_ROW_MAX} errors in a row; closing" in got[-1]["message"]


async def test_hostile_json_through_the_socket_is_a_one_line_error(tmp_path, fake, caplog):
    """Nesting, huge integers, an unhashable type: error replies naming the line or field,
    no "internal server error", nothing logged as an error."""
    async with ControlServer(fake, tcfg(tmp_path)) as srv:
        for line, field in ((b"[" * 30000 + b"]" * 30000, None),
                            (b'{"v":1,"type":"subscribe","rate_hz":' + b"9" * 400 + b"}", None),
                            (b'{"v":1,"type":"hello","id":' + b"7" * 5000 + b"}", None),
                            (b'{"v":1,"type":["hello"]}', "type"),
                            (b'{"v":1,"type":"command","kind":"hold","kind":"stop"}', None)):
            raw = await Raw.open(srv.path)
            rep = await raw.ask(line + b"\n")
            assert rep["type"] == "error" and rep["field"] == field, rep
            assert "internal" not in rep["message"]
            raw.close()
        assert fake.commands == []
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


async def test_unauthenticated_tcp_flood_is_dropped_at_the_first_line(tmp_path, fake):
    cfg = tcfg(tmp_path, tcp_port=free_port(), tcp_token="s3cret")
    async with ControlServer(fake, cfg) as srv:
        r, w = await asyncio.open_connection("127.0.0.1", srv.tcp_port)
        w.write(HELLO * 20000)                            # no token, 700 kB
        got = await lines_until_eof(Raw(r, w))
        assert len(got) == 1 and got[0]["field"] == "token"
        assert srv.stats.auth_failures == 1 and srv.stats.errors_sent == 1
        w.close()


async def test_a_unix_client_must_say_hello_first(tmp_path, fake):
    async with ControlServer(fake, tcfg(tmp_path)) as srv:
        raw = await Raw.open(srv.path, hello=False)
        await raw.send({"v": 1, "type": "subscribe", "rate_hz": 5})
        got = await lines_until_eof(raw)
        assert len(got) == 1 and got[0]["field"] == "type"
        assert "expected 'hello' first" in got[0]["message"]
        raw = await Raw.open(srv.path, hello=False)
        got = await (raw.send(b"{oops\n"))
        assert len(await lines_until_eof(raw)) == 1       # malformed before hello: dropped too
        assert srv.stats.auth_failures == 2


async def test_a_silent_client_is_dropped_after_the_hello_timeout(tmp_path, fake, monkeypatch):
    monkeypatch.setattr(socket_server, "HELLO_TIMEOUT_S", 0.2)
    async with ControlServer(fake, tcfg(tmp_path)) as srv:
        idle = await Raw.open(srv.path, hello=False)
        polite = await ControlClient.connect(srv.path)
        got = await lines_until_eof(idle)
        assert len(got) == 1 and "no hello within 0.2 s; closing" in got[0]["message"]
        assert srv.stats.hello_timeouts == 1
        await asyncio.sleep(0.3)
        assert polite.connected and srv.n_clients == 1     # a client that said hello stays
        await polite.close()


async def test_tcp_clients_cannot_take_the_operators_slots(tmp_path, fake):
    """Separate pools: max_clients idle TCP connections leave the Unix socket's pool free."""
    cfg = tcfg(tmp_path, max_clients=2, tcp_port=free_port(), tcp_token="s3cret")
    async with ControlServer(fake, cfg) as srv:
        tcp = [await asyncio.open_connection("127.0.0.1", srv.tcp_port) for _ in range(2)]
        r3, w3 = await asyncio.open_connection("127.0.0.1", srv.tcp_port)
        rep = json.loads(await r3.readline())
        assert "too many clients (max_clients = 2)" in rep["message"]
        ui = [await ControlClient.connect(srv.path) for _ in range(2)]   # both Unix slots
        extra = await Raw.open(srv.path, hello=False)
        assert "too many clients" in (await extra.reply())["message"]
        assert srv.pool_size(tcp=True) == 2 and srv.pool_size(tcp=False) == 2
        assert (await ui[0].command(Command(CommandKind.HOLD))).ok
        for c in ui:
            await c.close()
        for _, w in tcp + [(r3, w3)]:
            w.close()


async def test_rapid_connects_are_never_refused_below_the_limit(tmp_path, fake):
    """A client that connects and closes at once leaves its EOF for a later iteration of the
    loop; with max_clients = 1, each next client must still get in (the pool is swept)."""
    async with ControlServer(fake, tcfg(tmp_path, max_clients=1)) as srv:
        for i in range(100):
            _, w = await asyncio.open_unix_connection(str(srv.path))
            if i % 2:
                w.write(HELLO)                              # its request still unread
            w.close()                                       # gone before the server saw EOF
            c = await ControlClient.connect(srv.path)
            assert c.server_info["type"] == "hello", i
            await c.close()
        assert srv.stats.rejected_full == 0


async def test_a_flooding_client_is_held_to_its_share_of_the_loop(tmp_path, fake, monkeypatch):
    """At a 1 % share (1 ms bursts) a client's 2000 hellos cannot all be answered within
    0.2 s (that would be 200 ms of work, the share allows ~3 ms): its worker sleeps for its
    budget, and it is answered in full afterwards, in order. Waiting for the controller does
    not count against the share."""
    monkeypatch.setattr(socket_server, "WORK_SHARE", 0.01)
    monkeypatch.setattr(socket_server, "WORK_BURST_S", 0.001)
    async with ControlServer(fake, tcfg(tmp_path, client_buffer_bytes=1 << 22)) as srv:
        raw = await Raw.open(srv.path)
        conn = next(iter(srv._conns))
        n = 2000
        await raw.send(b"".join(b'{"v":1,"type":"hello","id":%d}\n' % i for i in range(n)))
        await asyncio.sleep(0.2)
        assert conn.throttled > 0
        got = []
        while True:
            try:
                line = await asyncio.wait_for(raw.reader.readline(), 0.01)
            except asyncio.TimeoutError:
                break
            got.append(json.loads(line)["id"])
        assert 0 < len(got) < n
        rest = [(await raw.reply(timeout=60))["id"] for _ in range(n - len(got))]
        assert got + rest == list(range(n))
        fake.command_delay_s = 0.3                     # 30x the burst, spent waiting
        conn.budget_s = socket_server.WORK_BURST_S
        throttled = conn.throttled
        assert (await raw.ask({"v": 1, "type": "command", "kind": "hold", "id": 1}))["ok"]
        assert conn.budget_s > 0 and conn.throttled == throttled


class LoopCounter:
    """Counts the event loop's callbacks (every Handle run), in all and per iteration of the
    loop: a task yielding with sleep(0) runs once per iteration and marks the count (its own
    steps are not counted)."""

    def __init__(self, monkeypatch):
        self.total = 0
        self.per_iteration_max = 0
        self._mark = 0
        run = asyncio.events.Handle._run

        def counting_run(handle):
            if getattr(handle._callback, "__self__", None) is not self._task:
                self.total += 1
            return run(handle)
        monkeypatch.setattr(asyncio.events.Handle, "_run", counting_run)
        self._task = asyncio.get_running_loop().create_task(self._iterations())

    async def _iterations(self) -> None:
        while True:
            await asyncio.sleep(0)
            self.per_iteration_max = max(self.per_iteration_max, self.total - self._mark)
            self._mark = self.total

    def stop(self) -> None:
        self._task.cancel()


def queue_connections(address, n: int, data: bytes) -> None:
    """n connections that each send ``data`` and hang up, made with blocking sockets while
    the event loop (the server's too) waits: all n sit in the kernel's accept queue at once,
    the worst burst a storm can hand the server."""
    family = socket.AF_INET if isinstance(address, tuple) else socket.AF_UNIX
    for _ in range(n):
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.connect(address)
            if data:
                s.sendall(data)


async def wait_for(cond, timeout: float = 20.0) -> None:
    t_end = asyncio.get_running_loop().time() + timeout
    while not cond():
        assert asyncio.get_running_loop().time() < t_end, "timed out"
        await asyncio.sleep(0.01)


@pytest.mark.parametrize("tcp", [False, True], ids=["unix", "tcp"])
async def test_a_connect_storm_costs_bounded_work_per_connection(tmp_path, fake, monkeypatch,
                                                                 tcp):
    """200 connections queued at once (connect, hello, hang up), with max_clients = 1: each
    is admitted (the full pool is swept of the dead peer before it, never a refusal), the
    listener takes at most ACCEPT_PER_WAKE per iteration of the loop (asyncio's own server
    took 100), a sweep polls at most max_clients descriptors, and the loop runs a bounded
    number of callbacks per connection and per iteration, however many wait."""
    n = 200
    cfg = tcfg(tmp_path, max_clients=1, **({"tcp_port": free_port(), "tcp_token": "s3cret"}
                                            if tcp else {}))
    hello = (b'{"v":1,"type":"hello","client":"storm","token":"s3cret"}\n' if tcp else HELLO)
    async with ControlServer(fake, cfg) as srv:
        count = LoopCounter(monkeypatch)
        queue_connections(srv.listen_addresses[1 if tcp else 0], n, hello)
        await wait_for(lambda: srv.stats.accepted == n and srv.n_clients == 0)
        await asyncio.sleep(0.05)                   # the last connections' closing callbacks
        count.stop()
        st = srv.stats
        assert st.connections == n and st.rejected_full == 0 and st.auth_failures == 0
        assert st.accept_burst_max == ACCEPT_PER_WAKE
        assert st.accept_wakes >= n // ACCEPT_PER_WAKE
        assert st.sweeps <= n and st.sweep_fds <= st.sweeps * cfg.max_clients
        assert st.dead_swept > 0                    # the pool was full: the sweep let them in
        # per connection: accept, transport set-up (2 task steps, connection_made, the
        # reader), the worker's steps, the hello, the EOF, connection_lost: about 12
        assert count.total <= 16 * n, (count.total / n, count.per_iteration_max)
        # per iteration: ACCEPT_PER_WAKE connections' callbacks and the other tasks'
        assert count.per_iteration_max <= 16 * ACCEPT_PER_WAKE + 8, (count.total / n,
                                                                      count.per_iteration_max)


async def test_refusals_in_a_storm_are_logged_as_a_summary(tmp_path, fake, caplog):
    """100 refused connections (the pool is held by one client): one line at the first, one
    summary line with the count when the server closes, not a line each."""
    caplog.set_level(logging.INFO, logger=socket_server.__name__)
    async with ControlServer(fake, tcfg(tmp_path, max_clients=1)) as srv:
        holder = await ControlClient.connect(srv.path)
        queue_connections(str(srv.path), 100, b"")
        await wait_for(lambda: srv.stats.rejected_full == 100)
        await holder.close()
    lines = [r.getMessage() for r in caplog.records if r.name == socket_server.__name__
             and "refused" in r.getMessage()]
    assert lines == ["control socket: unix client refused (too many clients)",
                     lines[-1]], lines
    assert lines[-1].endswith(": 99 x unix client refused (too many clients)"), lines
    assert srv.stats.log_lines == 2
