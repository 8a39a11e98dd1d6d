"""Control socket over a real Unix socket: validation, rate caps, slow readers, limits, TCP token."""

from __future__ import annotations

import asyncio
import grp
import json
import os
import socket
import stat
import time
from pathlib import Path

import pytest

from fake_controller import FakeController, make_telemetry
from gimbal_vbac.config import TelemetryConfig
from gimbal_vbac.service.commands import RequestError
from gimbal_vbac.service.requests import parse_request
from gimbal_vbac.service.socket_client import ControlClient, ControllerNotRunning, ReconnectingClient
from gimbal_vbac.service.socket_server import ControlServer, ControlSocketError
from gimbal_vbac.telemetry import Command, CommandKind, State


def tcfg(tmp_path: Path, **over) -> TelemetryConfig:
    return TelemetryConfig(**{"socket_path": str(tmp_path / "c.sock"), **over})


class Raw:
    """A line-level client: send raw bytes, read replies (skipping telemetry unless asked)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        self.reader, self.writer = reader, writer

    @classmethod
    async def open(cls, path, hello: bool = True) -> "Raw":
        """Connect; say hello first (the server drops a client that does not) unless told."""
        r, w = await asyncio.open_unix_connection(str(path), limit=1 << 22)
        raw = cls(r, w)
        if hello:
            rep = await raw.ask({"v": 1, "type": "hello", "client": "raw"})
            assert rep["type"] == "hello", rep
        return raw

    async def send(self, data: bytes | dict) -> None:
        if isinstance(data, dict):
            data = json.dumps(data).encode() + b"\n"
        self.writer.write(data)
        await self.writer.drain()

    async def reply(self, telemetry: bool = False, timeout: float = 2.0) -> dict | None:
        while True:
            line = await asyncio.wait_for(self.reader.readline(), timeout)
            if not line:
                return None
            msg = json.loads(line)
            if telemetry or msg["type"] != "telemetry":
                return msg

    async def ask(self, data: bytes | dict) -> dict | None:
        await self.send(data)
        return await self.reply()

    def close(self) -> None:
        self.writer.close()


@pytest.fixture
async def fake():
    fc = FakeController(make_telemetry(State.IDLE))
    task = asyncio.get_running_loop().create_task(fc.run_loop())
    yield fc
    task.cancel()


@pytest.fixture
async def server(tmp_path, fake):
    async with ControlServer(fake, tcfg(tmp_path, max_rate_hz=20.0)) as srv:
        yield srv


HELLO = {"v": 1, "type": "hello", "client": "test"}


async def test_hello_reports_versions_and_cap(server):
    c = await ControlClient.connect(server.path)
    info = c.server_info
    assert info["protocol"] == 1 and info["server"] == "gimbal-vbac" and info["max_rate_hz"] == 20
    assert "set_gains" in info["commands"]
    await c.close()


async def test_subscribe_rate_is_capped_and_paced(tmp_path, fake):
    async with ControlServer(fake, tcfg(tmp_path, max_rate_hz=20.0), pump=False) as srv:
        raw = await Raw.open(srv.path)
        rep = await raw.ask({"v": 1, "type": "subscribe", "rate_hz": 1000, "id": 3})
        assert rep == {"v": 1, "type": "subscribed", "id": 3, "rate_hz": 20.0, "capped": True,
                       "points": True, "preview": False}
        t0 = asyncio.get_running_loop().time()
        sent = sum(srv.publish(now=t0 + i * 0.001) for i in range(1000))  # one simulated second
        assert 20 <= sent <= 21
        got = [await raw.reply(telemetry=True) for _ in range(sent)]
        assert all(m["type"] == "telemetry" for m in got)
        assert got[0]["data"]["state"] == "IDLE" and "points_px" in got[0]["data"]
        assert "preview" not in got[0]["data"]
        raw.close()


async def test_pump_streams_telemetry_and_unsubscribe_stops_it(server):
    c = await ControlClient.connect(server.path)
    assert await c.subscribe(50.0, preview=True) == 20.0
    for _ in range(100):
        if c.telemetry_count >= 3:
            break
        await asyncio.sleep(0.02)
    assert c.telemetry_count >= 3
    snap = c.snapshot()
    assert snap.state is State.IDLE and snap.preview is not None and snap.preview.shape == (60, 80)
    await c.unsubscribe()
    n = c.telemetry_count
    await asyncio.sleep(0.15)
    assert c.telemetry_count <= n + 1   # at most one line already in flight
    await c.close()


async def test_every_command_reaches_the_controller(server, fake):
    c = await ControlClient.connect(server.path)
    with_args = {CommandKind.SET_MODE: {"mode": "centre"},
                 CommandKind.SELECT_TARGET: {"rect_px": [10, 20, 90, 100]},
                 CommandKind.GOTO_VIEW: {"name": "door-1"},
                 CommandKind.DELETE_VIEW: {"name": "door-1"},
                 CommandKind.SET_ATTITUDE: {"yaw_deg": 10, "pitch_deg": -5},
                 CommandKind.SET_FOLLOW: {"yaw": "follow"},
                 CommandKind.SET_FEEDFORWARD: {"correction_gain": 40},
                 CommandKind.SET_PID: {"kp": 2},
                 CommandKind.JOG: {"joint": 1, "delta_deg": -2.5}}
    cmds = [Command(k, with_args.get(k, {})) for k in CommandKind
            if k not in (CommandKind.SET_GAINS, CommandKind.SAVE_VIEW)]
    cmds += [Command(CommandKind.SET_GAINS, {"lambda0": 8, "lambda_inf": 2.5, "slope": 30}),
             Command(CommandKind.SAVE_VIEW, {"name": "door-1"})]
    for cmd in cmds:
        res = await c.command(cmd)
        assert res.ok, res
    assert [x.kind for x in fake.commands] == [x.kind for x in cmds]
    assert fake.commands[-2].args == {"lambda0": 8.0, "lambda_inf": 2.5, "slope": 30.0}
    assert fake.commands[-1].args == {"name": "door-1"}
    assert fake.snap.state is State.HOME   # the last state-changing command
    await c.close()


def cmd(kind, **args) -> dict:
    return {"v": 1, "type": "command", "kind": kind, "args": args}


BAD = [
    (b"{not json", None, "malformed JSON"),
    (b"[1, 2]", None, "expected a JSON object, got a list of 2"),
    ({"type": "hello"}, "v", "missing required key"),
    ({"v": "1", "type": "hello"}, "v", "expected the integer 1, got \"1\""),
    ({"v": 2, "type": "hello"}, "v", "unsupported protocol version 2"),
    ({"v": 1, "type": "subscrbe", "rate_hz": 5}, "type", "did you mean 'subscribe'?"),
    ({"v": 1, "type": "subscribe"}, "rate_hz", "missing required key"),
    ({"v": 1, "type": "subscribe", "rate_hz": "fast"}, "rate_hz", "expected a number > 0, got \"fast\""),
    ({"v": 1, "type": "subscribe", "rate_hz": -1}, "rate_hz", "expected a number > 0, got -1"),
    ({"v": 1, "type": "subscribe", "rate_hz": True}, "rate_hz", "got True"),
    ({"v": 1, "type": "subscribe", "rate_hz": 5, "preview": "yes"}, "preview", "expected true or false"),
    ({"v": 1, "type": "subscribe", "rate_hz": 5, "rat": 1}, "rat", "unknown key"),
    ({"v": 1, "type": "hello", "id": [1]}, "id", "expected an integer or a string"),
    ({"v": 1, "type": "command"}, "kind", "missing required key"),
    (cmd("fly"), "kind", "unknown command \"fly\""),
    (cmd("hold", now=True), "args.now", "'hold' takes none"),
    ({"v": 1, "type": "command", "kind": "hold", "args": [1]}, "args", "expected an object"),
    (cmd("set_gains", lambda0=-1, lambda_inf=1, slope=1), "args.lambda0",
     "expected a number in (0, 1000], got -1"),
    (cmd("set_gains", lambda0="fast", lambda_inf=1, slope=1), "args.lambda0", "got 'fast'"),
    (cmd("set_gains", lambda0=5, lambda_inf=1, slope=2e6), "args.slope", "expected a number in [0, 1e+06]"),
    (cmd("set_gains", lambda0=1, lambda_inf=2, slope=1), "args.lambda_inf",
     "expected a value <= lambda0 = 1, got 2"),
    (cmd("set_gains", lambda0=1, lambda_inf=1), "args.slope", "missing required key"),
    (cmd("set_gains", lambda0=1, lambda_inf=1, slope=1, lamda0=2), "args.lamda0", "did you mean 'lambda0'"),
    (cmd("save_view", name="a b"), "args.name", "expected 1 to 32 characters"),
    (cmd("save_view"), "args.name", "missing required key"),
    (cmd("save_view", name="-x"), "args.name", "starting with a letter"),
    (cmd("goto_view"), "args.name", "missing required key"),
    (cmd("goto_view", name=7), "args.name", "got 7"),
    (cmd("delete_view", name="../x"), "args.name", "expected 1 to 32 characters"),
    (cmd("delete_view", name="a", force=True), "args.force", "unknown key"),
    (cmd("list_views", name="a"), "args.name", "'list_views' takes none"),
    (cmd("set_mode"), "args.mode", "missing required key"),
    (cmd("set_mode", mode="center"), "args.mode", "did you mean 'centre'"),
    (cmd("set_mode", mode=3), "args.mode", "expected one of"),
    (cmd("set_mode", mode="dct", gain=2), "args.gain", "unknown key"),
    (cmd("select_target", rect_px=[1, 2, 3]), "args.rect_px", "expected [x0, y0, x1, y1]"),
    (cmd("select_target", rect_px="all"), "args.rect_px", "expected [x0, y0, x1, y1]"),
    (cmd("select_target", rect_px=[0, 0, "a", 4]), "args.rect_px[2]", "expected a finite number"),
    (cmd("select_target", rect_px=[0, 0, True, 4]), "args.rect_px[2]", "expected a finite number"),
    (cmd("select_target", rect_px=[0, 0, 1e9, 4]), "args.rect_px[2]", "expected a finite number"),
    (cmd("select_target", rect_px=[50, 0, 10, 4]), "args.rect_px", "expected x0 < x1"),
    (cmd("select_target", rect_px=[0, 9, 10, 4]), "args.rect_px", "expected y0 < y1"),
    (cmd("select_target", box=[0, 0, 1, 1]), "args.box", "unknown key"),
]


async def test_bad_requests_get_an_error_naming_the_field_and_the_connection_survives(server, fake):
    raw = await Raw.open(server.path)
    for i, (line, field, fragment) in enumerate(BAD):
        if isinstance(line, dict):
            line = json.dumps({**line, "id": i} if field != "id" else line).encode()
        rep = await raw.ask(line + b"\n")
        assert rep["type"] == "error", (line, rep)
        assert rep["field"] == field, (line, rep)
        assert fragment in rep["message"], (line, rep)
        if field not in (None, "id"):
            assert rep["id"] == i   # replies are matched to the request even when it is bad
        ok = await raw.ask(HELLO)
        assert ok["type"] == "hello", (line, ok)
    assert fake.commands == []                  # nothing invalid reached the controller
    assert server.stats.errors_sent == len(BAD)
    assert server.stats.dropped_malformed == 0   # two malformed lines: under the limit
    raw.close()


def test_mode_command_args_are_normalised():
    _, req = parse_request('{"v":1,"type":"command","kind":"select_target","args":{"rect_px":[1,2,30.5,40]}}')
    assert req.command.args == {"rect_px": (1.0, 2.0, 30.5, 40.0)}
    _, req = parse_request('{"v":1,"type":"command","kind":"select_target"}')
    assert req.command.args == {}
    _, req = parse_request('{"v":1,"type":"command","kind":"set_mode","args":{"mode":"slew"}}')
    assert req.command.args == {"mode": "slew"}
    _, req = parse_request('{"v":1,"type":"command","kind":"goto_view","args":{"name":"door.2"}}')
    assert req.command.args == {"name": "door.2"}


def test_parse_request_is_pure():
    rid, req = parse_request(b'{"v":1,"type":"command","kind":"set_gains","id":"a",'
                             b'"args":{"lambda0":6,"lambda_inf":3,"slope":40}}')
    assert rid == "a" and req.command.args == {"lambda0": 6.0, "lambda_inf": 3.0, "slope": 40.0}
    with pytest.raises(RequestError) as exc:
        parse_request('{"v":1,"type":"subscribe","rate_hz":NaN}')
    assert exc.value.field == "rate_hz"


async def test_oversized_line_drops_the_client(server):
    raw = await Raw.open(server.path)
    limit = server.cfg.max_line_bytes
    # In pieces, so the limit is crossed inside the buffer with no newline yet.
    await raw.send(b'{"v":1,"type":"hello","client":"' + b"x" * (limit // 2))
    await raw.send(b"x" * limit)
    rep = await raw.reply()
    assert rep["type"] == "error" and rep["field"] is None
    assert f"longer than {limit} bytes; closing" in rep["message"]
    assert await raw.reply() is None                      # closed at once
    raw = await Raw.open(server.path)
    await raw.send(b"z" * (limit + 10) + b"\n")           # in one piece, with its newline
    assert "longer than" in (await raw.reply())["message"]
    assert await raw.reply() is None
    assert server.stats.lines_too_long == 2 and server.n_clients == 0


async def test_slow_reader_is_dropped_and_nobody_waits_for_it(tmp_path, fake):
    cfg = tcfg(tmp_path, max_rate_hz=1000.0, client_buffer_bytes=16384)
    async with ControlServer(fake, cfg, pump=False) as srv:
        slow = await Raw.open(srv.path)
        await slow.send({"v": 1, "type": "subscribe", "rate_hz": 1000, "preview": True})
        good = await ControlClient.connect(srv.path)
        await good.subscribe(1000, preview=True)
        ticks0 = fake.ticks
        loop = asyncio.get_running_loop()
        longest = 0.0
        for i in range(1500):
            t0 = time.perf_counter()
            srv.publish(now=loop.time() + i)          # every subscriber is due every call
            longest = max(longest, time.perf_counter() - t0)
            await asyncio.sleep(0.001)                # the good client reads meanwhile
            if srv.stats.dropped_slow and good.telemetry_count > 50:
                break
        print(f'iterations {i}, longest publish {longest * 1e3:.2f} ms, '
              f'loop max gap {fake.max_gap_s * 1e3:.1f} ms')
        assert srv.stats.dropped_slow == 1
        assert srv.n_clients == 1 and good.connected
        n = good.telemetry_count
        for i in range(5):
            srv.publish(now=loop.time() + 10_000 + i)
            await asyncio.sleep(0.01)
        assert good.telemetry_count > n               # still streaming after the drop
        assert fake.ticks > ticks0                    # the control loop kept running
        assert longest < 0.25 and fake.max_gap_s < 1.0   # generous: shared 2-core machine
        await asyncio.wait_for(slow.reader.read(), 5)  # the slow one sees its connection end (EOF)
        await good.close()
        slow.close()


async def test_max_clients(tmp_path, fake):
    async with ControlServer(fake, tcfg(tmp_path, max_clients=2)) as srv:
        a = await ControlClient.connect(srv.path)
        b = await ControlClient.connect(srv.path)
        extra = await Raw.open(srv.path, hello=False)
        rep = await extra.reply()
        assert rep["type"] == "error" and "too many clients (max_clients = 2)" in rep["message"]
        assert await extra.reader.readline() == b""   # and closed
        assert srv.stats.rejected_full == 1
        res = await a.command(Command(CommandKind.HOLD))   # the others are unaffected
        assert res.ok
        await b.close()
        await asyncio.sleep(0.05)
        c = await ControlClient.connect(srv.path)         # a freed slot can be taken
        assert c.server_info["type"] == "hello"
        await asyncio.gather(a.close(), c.close())


async def test_socket_mode_group_and_cleanup(tmp_path, fake):
    group = grp.getgrgid(os.getgid()).gr_name
    srv = ControlServer(fake, tcfg(tmp_path, socket_mode="0640", group=group))
    await srv.start()
    st = os.stat(srv.path)
    assert stat.S_ISSOCK(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o640
    assert st.st_gid == os.getgid()
    await srv.close()
    assert not srv.path.exists()


async def test_missing_group_is_a_clear_error(tmp_path, fake):
    with pytest.raises(ControlSocketError, match="telemetry.group: no such group 'no-such-grp'"):
        await ControlServer(fake, tcfg(tmp_path, group="no-such-grp")).start()
    assert not (tmp_path / "c.sock").exists()


async def test_stale_socket_is_replaced_but_a_live_one_is_refused(tmp_path, fake):
    path = tmp_path / "c.sock"
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(path))
    s.close()                          # a dead server's leftover: the file stays
    assert path.exists()
    async with ControlServer(fake, tcfg(tmp_path)) as srv:
        with pytest.raises(ControlSocketError, match="another controller is already serving"):
            await ControlServer(fake, tcfg(tmp_path)).start()
        c = await ControlClient.connect(srv.path)     # the first server is untouched
        assert c.connected
        await c.close()
    other = tmp_path / "plain"
    other.write_text("not a socket")
    with pytest.raises(ControlSocketError, match="not a socket"):
        await ControlServer(fake, tcfg(tmp_path, socket_path=str(other))).start()
    assert other.read_text() == "not a socket"


async def test_client_says_when_no_controller_runs(tmp_path):
    with pytest.raises(ControllerNotRunning, match="no controller running"):
        await ControlClient.connect(tmp_path / "none.sock")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def test_tcp_listener_needs_the_token(tmp_path, fake):
    cfg = tcfg(tmp_path, tcp_port=free_port(), tcp_token="s3cret")
    async with ControlServer(fake, cfg) as srv:
        assert srv.listen_addresses[1][0] == "127.0.0.1"
        for first in ({"v": 1, "type": "subscribe", "rate_hz": 5},
                      {"v": 1, "type": "hello", "token": "wrong"}, {"v": 1, "type": "hello"}):
            r, w = await asyncio.open_connection("127.0.0.1", srv.tcp_port)
            w.write(json.dumps(first).encode() + b"\n")
            rep = json.loads(await r.readline())
            assert rep["type"] == "error" and rep["field"] == "token"
            assert await r.readline() == b""            # closed after a failed hello
            w.close()
        assert srv.stats.auth_failures == 3
        c = await ControlClient.connect(host="127.0.0.1", port=srv.tcp_port, token="s3cret")
        assert (await c.command(Command(CommandKind.RELEASE))).ok
        assert fake.commands[-1].kind is CommandKind.RELEASE
        await c.close()


async def test_no_tcp_listener_unless_configured(server):
    assert server.tcp_port is None and len(server.listen_addresses) == 1


async def test_client_sees_the_server_go_away(tmp_path, fake):
    srv = ControlServer(fake, tcfg(tmp_path))
    await srv.start()
    c = await ControlClient.connect(srv.path)
    await srv.close()
    for _ in range(50):
        if not c.connected:
            break
        await asyncio.sleep(0.01)
    assert not c.connected
    res = await c.command(Command(CommandKind.HOLD))
    assert not res.ok and "not connected" in res.message
    await c.close()


async def _until(pred, timeout_s: float = 3.0) -> bool:
    for _ in range(int(timeout_s / 0.01)):
        if pred():
            return True
        await asyncio.sleep(0.01)
    return pred()


async def test_hold_last_shows_the_old_telemetry_until_the_first_new_one(server):
    c = await ControlClient.connect(server.path)
    assert c.snapshot().frame_index == -1                       # the placeholder
    old = make_telemetry(State.HOLD)
    c.hold_last(old)
    await asyncio.sleep(0.05)
    assert c.snapshot() is old                                  # not subscribed: still it
    await c.subscribe(20.0)
    assert await _until(lambda: c.telemetry_count > 0)
    assert c.snapshot() is not old and c.snapshot().state is State.IDLE
    c.hold_last(old)                                            # too late: ignored
    assert c.snapshot() is not old
    await c.close()


async def test_reconnecting_client_reattaches_after_a_controller_restart(tmp_path, fake):
    """The controller goes away and comes back on the same path: the client keeps the last
    telemetry and refuses commands meanwhile (saying why), retries with back-off, then
    resubscribes and works again."""
    cfg = tcfg(tmp_path, max_rate_hz=20.0)
    srv = ControlServer(fake, cfg)
    await srv.start()
    subscribed = []

    async def connect():
        return await ControlClient.connect(cfg.socket_path)

    async def subscribe(c):
        subscribed.append(c)
        return await c.subscribe(20.0)

    first = await connect()
    await subscribe(first)
    rc = ReconnectingClient(first, connect, subscribe, retry_min_s=0.02, retry_max_s=0.08)
    assert await _until(lambda: rc.snapshot().frame_index >= 0)
    await srv.close()
    assert await _until(lambda: not rc.connected)
    last = rc.snapshot()
    res = await rc.command(Command(CommandKind.HOLD))
    assert not res.ok and "not connected to the controller" in res.message
    assert "reconnecting" in res.message
    await asyncio.sleep(0.2)                       # several attempts, nothing listening
    assert "no controller running" in rc.last_error and rc.reconnects == 0
    assert rc.snapshot() is last                   # the last telemetry stays on show
    srv = ControlServer(fake, cfg)
    await srv.start()
    assert await _until(lambda: rc.connected and rc.reconnects == 1)
    assert len(subscribed) == 2 and rc.last_error == ""
    # never the placeholder of a fresh connection (frame -1): the last telemetry is held
    # until the new connection's first, which then flows again
    assert rc.snapshot().frame_index >= last.frame_index
    assert await _until(lambda: rc.snapshot() is not last)
    res = await rc.command(Command(CommandKind.HOLD))
    assert res.ok, res.message
    assert fake.commands[-1].kind is CommandKind.HOLD
    await rc.close()
    assert not rc.connected
    await srv.close()


def test_mode_telemetry_round_trips_through_json():
    from gimbal_vbac.service.requests import encode
    from gimbal_vbac.telemetry import Telemetry
    t = make_telemetry(mode="slew", mode_phase="failed", mode_reason="saved view 'x' not found",
                       target_box=(10.0, 20.5, 50.0, 60.0), views=("door", "win.2"),
                       slew_progress=0.5, slew_planned_s=1.387, dct_iterations=7,
                       dct_converged=True)
    back = Telemetry.from_json(json.loads(encode(t.to_json())))
    for k in ("mode", "mode_phase", "mode_reason", "target_box", "views", "capture_size",
              "slew_progress", "slew_planned_s", "dct_iterations", "dct_converged"):
        assert getattr(back, k) == getattr(t, k), k
    old = Telemetry.from_json({k: v for k, v in json.loads(encode(make_telemetry().to_json())).items()
                               if k not in ("mode", "views", "target_box", "slew_progress")})
    assert old.mode == "hold" and old.views == () and old.target_box is None


def test_gain_bound_follows_the_configured_frame_rate():
    """lambda0 <= 0.25 * camera.fps (docs/ui.md, "Gain limits"), in the command's schema: at
    45 Hz 11.25 is accepted, 11.3 and the 1000 of the issue are refused naming the field."""
    from gimbal_vbac.config import Config, CalibrationConfig, replace_in
    from gimbal_vbac.service.commands import COMMANDS
    base = Config(calibration=CalibrationConfig(file=""))

    def gains(l0):
        return json.dumps(cmd("set_gains", lambda0=l0, lambda_inf=1, slope=10))

    _, req = parse_request(gains(11.25))
    assert req.command.args["lambda0"] == 11.25
    for bad in (11.3, 1000):
        with pytest.raises(RequestError) as exc:
            parse_request(gains(bad))
        assert exc.value.field == "args.lambda0"
        assert "expected a value <= 11.25 (lambda0 / camera.fps <= 0.25 at 45 Hz" in \
            exc.value.message
    slow = replace_in(base, "camera.fps", 20.0)                    # 20 Hz: at most 5
    with pytest.raises(RequestError, match="expected a value <= 5 "):
        parse_request(gains(6), slow)
    assert COMMANDS[CommandKind.SET_GAINS].validate(
        {"lambda0": 5, "lambda_inf": 1, "slope": 10}, slow)["lambda0"] == 5


def test_pid_kp_is_held_to_the_same_bound():
    """set_pid's kp closes the same delayed loop as lambda0: kp <= 0.25 * camera.fps (the
    config file's control.pid.kp too: tests/test_bad_inputs.py); ki alone is not bounded."""
    from gimbal_vbac.config import Config, CalibrationConfig, replace_in
    from gimbal_vbac.service.commands import COMMANDS
    base = Config(calibration=CalibrationConfig(file=""))
    spec = COMMANDS[CommandKind.SET_PID]
    assert spec.validate({"kp": 11.25}, base) == {"kp": 11.25}
    with pytest.raises(RequestError) as exc:
        spec.validate({"kp": 12.0}, base)
    assert exc.value.field == "args.kp" and "expected a value <= 11.25 (kp / camera.fps" in \
        exc.value.message
    with pytest.raises(RequestError, match="expected a value <= 5 "):
        spec.validate({"kp": 6.0}, replace_in(base, "camera.fps", 20.0))
    assert spec.validate({"ki": 500.0}, base) == {"ki": 500.0}
    assert State.FAULT not in COMMANDS[CommandKind.SET_GAINS].states
