#!/usr/bin/env python3
"""The control socket under attack (issue 16): does any input stall the controller's loop?

For each case a fresh real-time simulation is started in a subprocess,
``gimbal-vbac sim --realtime --socket PATH`` with the loopback TCP listener on (a token in a
temporary config), and the operator's client (the UI's ControlClient on the Unix socket,
subscribed at 20 Hz) attaches and waits for the lock. Then one attack runs from this process,
bounded in count and in time (--attack-s), on this machine only (the Unix socket and
127.0.0.1), followed by quiet until --attack-s + --settle-s have passed (an attack that ends
early at its count bound gets a longer quiet); then the operator reads the event loop's stall
(lateness of its 10 ms timer, wall time; docs/performance.md) over the last 5 s from its
telemetry -- the attack, the settling and the end of the warm-up, not the controller's
start-up -- and stops the controller, whose report gives the whole run's figures:

  none            no attack: the figure every other case is compared with
  flood           256 KiB writes of "x\\n" lines (not JSON), on the Unix socket
  blank_lines     131 072 blank lines per write, on the Unix socket
  hello_flood     20 000 valid hello requests per write, on the Unix socket
  nested_json     lines of 30 000 nested brackets (a RecursionError in json), Unix socket
  huge_ints       integers of 400 and 5000 digits (float overflow; int() digit limit)
  idle_clients    max_clients + 2 TCP connections that never say anything
  tcp_unauth      TCP clients without the token flooding hello / garbage lines
  rapid_connects  up to 1000 sequential connect + hello + close (not read) on TCP, while a
                  tool with the token connects every 50 ms (a refusal of it is false)

Per case it prints the loop stall max / p99 (the last 5 s; the whole run's beside), whether the
operator's client kept getting telemetry (no gap over 1 s) and could connect afresh during
the attack (lockout otherwise), tracebacks (in the controller's stderr, or "internal server
error" replies), and the attack's own counts. The last line is one JSON object:
``{"attacks": n, "loop_stall_max_ms": x, "operator_lockouts": n, "tracebacks": n}`` over
the attacks (the no-attack figure is on the line before it). With --profile the controller
runs under tools/loop_profile.py and each case says which callbacks its stalls were spent in:
the socket's, the frame step's, the collector's, or none (the loop waiting for a core or the
GIL).

    python tools/bench_socket_abuse.py [--attack-s 3] [--settle-s 1] [--only flood,idle_clients]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gimbal_vbac.cliargs import load_config_or_exit, positive_float  # noqa: E402
from gimbal_vbac.config import SIM_CONFIG  # noqa: E402
from gimbal_vbac.service.loop_health import LOOP_HEALTH_WINDOW_S  # noqa: E402
from gimbal_vbac.service.socket_client import ControlClient  # noqa: E402
from gimbal_vbac.telemetry import Command, CommandKind  # noqa: E402

ATTACKS = ("flood", "blank_lines", "hello_flood", "nested_json", "huge_ints", "idle_clients",
           "tcp_unauth", "rapid_connects")
CASES = ("none",) + ATTACKS
# A telemetry gap longer than this is a lockout: the UI shows the controller as stale.
TELEMETRY_GAP_MAX_S = 1.0
OPERATOR_RATE_HZ = 20.0
START_TIMEOUT_S = 30.0
RAPID_CONNECTS = 1000
MAX_ROUNDS = 50              # writes (or connections) per flooding attack, at most


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(base: str, directory: Path, port: int, token: str) -> Path:
    """The sim config with the TCP listener on (relative paths made absolute)."""
    data = yaml.safe_load(Path(base).read_text()) or {}
    cal = (data.get("calibration") or {}).get("file")
    if cal and not os.path.isabs(cal):
        data["calibration"]["file"] = str((Path(base).resolve().parent / cal).resolve())
    tel = dict(data.get("telemetry") or {})
    tel.update(tcp_port=port, tcp_token=token)
    data["telemetry"] = tel
    path = directory / "sim_tcp.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


class Operator:
    """The UI's client: subscribed telemetry, the longest gap between two lines."""

    def __init__(self, client: ControlClient):
        self.client = client
        self.t_last = time.monotonic()
        self.max_gap_s = 0.0
        self.count0 = 0
        self._task = asyncio.get_running_loop().create_task(self._watch())

    async def _watch(self) -> None:
        n = self.client.telemetry_count
        while True:
            await asyncio.sleep(0.01)
            now = time.monotonic()
            if self.client.telemetry_count != n:
                n = self.client.telemetry_count
                self.t_last = now
            self.max_gap_s = max(self.max_gap_s, now - self.t_last)

    def reset(self) -> None:
        self.t_last = time.monotonic()
        self.max_gap_s = 0.0
        self.count0 = self.client.telemetry_count

    async def close(self) -> None:
        self._task.cancel()
        await self.client.close()


# ------------------------------------------------------------------------------ attacks

class Counts(dict):
    def add(self, key: str, n: int = 1) -> None:
        self[key] = self.get(key, 0) + n


async def _read_all(reader: asyncio.StreamReader, counts: Counts, limit_s: float) -> None:
    """Read replies until EOF or the time bound; count error kinds."""
    t_end = time.monotonic() + limit_s
    try:
        while time.monotonic() < t_end:
            line = await asyncio.wait_for(reader.readline(), max(0.01, t_end - time.monotonic()))
            if not line:
                counts.add("closed_by_server")
                return
            counts.add("replies")
            if b"internal server error" in line:
                counts.add("internal_errors")
            if b"too many clients" in line:
                counts.add("too_many_clients")
    except (asyncio.TimeoutError, ConnectionError, OSError, ValueError):
        pass


async def _flood(open_conn, payload: bytes, t_end: float, counts: Counts,
                 first: bytes = b"") -> None:
    """Write ``payload`` again and again (a new connection when dropped) until ``t_end``."""
    rounds = 0
    while time.monotonic() < t_end and rounds < MAX_ROUNDS:
        try:
            reader, writer = await open_conn()
        except OSError:
            counts.add("connect_failed")
            await asyncio.sleep(0.05)
            continue
        counts.add("connections")
        reading = asyncio.get_running_loop().create_task(
            _read_all(reader, counts, max(0.05, t_end - time.monotonic())))
        try:
            if first:
                writer.write(first)
            while time.monotonic() < t_end and rounds < MAX_ROUNDS:
                writer.write(payload)
                rounds += 1
                counts.add("bytes_sent", len(payload))
                await asyncio.wait_for(writer.drain(), max(0.05, t_end - time.monotonic()))
                if reading.done():
                    break
        except (ConnectionError, OSError, asyncio.TimeoutError):
            pass
        writer.close()
        await asyncio.wait({reading}, timeout=0.5)
        reading.cancel()


async def attack(name: str, unix_path: str, port: int, token: str, max_clients: int,
                 t_end: float) -> Counts:
    counts = Counts()

    async def unix():
        return await asyncio.open_unix_connection(unix_path, limit=1 << 22)

    async def tcp():
        return await asyncio.open_connection("127.0.0.1", port, limit=1 << 22)

    hello = b'{"v":1,"type":"hello","client":"flood"}\n'
    if name == "flood":
        await _flood(unix, b"x\n" * (128 * 1024), t_end, counts)
    elif name == "blank_lines":
        await _flood(unix, b"\n" * 131072, t_end, counts)
    elif name == "hello_flood":
        await _flood(unix, hello * 20000, t_end, counts)
    elif name == "nested_json":
        depth = 30000
        await _flood(unix, (b"[" * depth + b"]" * depth + b"\n") * 4, t_end, counts)
    elif name == "huge_ints":
        lines = (b'{"v":1,"type":"subscribe","rate_hz":' + b"9" * 400 + b"}\n"
                 + b'{"v":1,"type":"hello","id":' + b"7" * 5000 + b"}\n")
        await _flood(unix, lines * 8, t_end, counts)
    elif name == "idle_clients":
        conns = []
        while time.monotonic() < t_end:
            conns = [c for c in conns if not c[0].at_eof()]
            while len(conns) < max_clients + 2 and counts.get("connections", 0) < MAX_ROUNDS:
                try:
                    conns.append(await tcp())
                    counts.add("connections")
                except OSError:
                    counts.add("connect_failed")
                    break
            await asyncio.sleep(0.1)
        for _, w in conns:
            w.close()
    elif name == "tcp_unauth":
        await asyncio.gather(
            _flood(tcp, hello * 20000, t_end, counts),
            _flood(tcp, b"x\n" * (128 * 1024), t_end, counts))
    elif name == "rapid_connects":
        # A script connecting and hanging up as fast as it can (hello, then close without
        # reading), while a well-behaved tool connects every 50 ms and must get in: a
        # "too many clients" for the probe is a false refusal (the script has at most one
        # connection open at a time).
        auth = json.dumps({"v": 1, "type": "hello", "client": "rapid", "token": token}).encode()

        async def rapid():
            for _ in range(RAPID_CONNECTS):
                if time.monotonic() >= t_end:
                    break
                try:
                    _, writer = await tcp()
                except OSError:
                    counts.add("connect_failed")
                    continue
                counts.add("connections")
                writer.write(auth + b"\n")
                writer.close()
                await asyncio.sleep(0)

        async def probe():
            while time.monotonic() < t_end:
                try:
                    reader, writer = await tcp()
                    writer.write(auth + b"\n")
                    line = await asyncio.wait_for(reader.readline(), 2.0)
                    counts.add("probe_ok" if b'"type":"hello"' in line else
                               "probe_refused_too_many" if b"too many clients" in line
                               else "probe_other")
                    writer.close()
                except (asyncio.TimeoutError, ConnectionError, OSError):
                    counts.add("probe_no_reply")
                await asyncio.sleep(0.05)
        await asyncio.gather(rapid(), probe())
    return counts


# ------------------------------------------------------------------------------ one case

async def run_case(name: str, config: Path, port: int, token: str, max_clients: int,
                   args, workdir: Path) -> dict:
    sock = str(workdir / f"{name}.sock")
    report = workdir / f"{name}.json"
    stderr_path = workdir / f"{name}.stderr"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    profile = workdir / f"{name}.loop.json"
    runner = ([str(ROOT / "tools" / "loop_profile.py"), str(profile), "--stall-ms",
               f"{args.profile_stall_ms:g}"] if args.profile else [])
    with open(stderr_path, "wb") as err:
        proc = subprocess.Popen(
            [sys.executable, *runner, "-m", "gimbal_vbac", "sim", "--realtime", "--quiet",
             "--duration", "600", "--config", str(config), "--socket", sock,
             "--report", str(report)],
            stdout=subprocess.DEVNULL, stderr=err, env=env, cwd=ROOT)
    result: dict = {"case": name}
    try:
        op = await _attach(sock, proc)
        await asyncio.sleep(args.warmup_s)
        op.reset()
        t0 = time.monotonic()
        t_end = t0 + args.attack_s
        fresh_ok = True
        if name != "none":
            att = asyncio.get_running_loop().create_task(
                attack(name, sock, port, token, max_clients, t_end))
            # mid-attack, the operator opens a second connection (a UI started now)
            await asyncio.sleep(min(1.0, args.attack_s / 2))
            try:
                c2 = await ControlClient.connect(sock, client="bench-operator-2")
                await c2.close()
            except (ConnectionError, OSError) as exc:
                fresh_ok = False
                result["fresh_connect_error"] = str(exc)
            counts = await att
        else:
            counts = Counts()
            await asyncio.sleep(args.attack_s)
        result["attack_s"] = round(time.monotonic() - t0, 2)
        # quiet until the attack's full time bound and the settling have passed, also after
        # an attack that ended early at its count bound: the stall window then always holds
        # the warm-up's last second, the attack and the settling
        await asyncio.sleep(max(args.settle_s, t_end + args.settle_s - time.monotonic()))
        # the controller's figures over its last LOOP_HEALTH_WINDOW_S (the attack, the
        # settling and the end of the warm-up), from the latest telemetry line
        snap = op.client.snapshot()
        result["window_to_monotonic"] = time.monotonic()
        result["loop_stall_max_ms"] = _finite(snap.loop_stall_max_ms)
        result["loop_stall_p99_ms"] = _finite(snap.loop_stall_p99_ms)
        got = op.client.telemetry_count - op.count0
        result.update(counts=dict(counts), telemetry_lines=got,
                      max_gap_s=round(op.max_gap_s, 3),
                      operator_ok=bool(op.client.connected and got > 0
                                       and op.max_gap_s <= TELEMETRY_GAP_MAX_S and fresh_ok))
        res = await op.client.command(Command(CommandKind.STOP))
        result["stop_ok"] = res.ok
        await op.close()
    finally:
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    text = stderr_path.read_text(errors="replace")
    result["tracebacks"] = text.count("Traceback") + result.get("counts", {}).get(
        "internal_errors", 0)
    if report.is_file():
        rep = json.loads(report.read_text())
        result["run_stall_max_ms"] = rep.get("loop_stall_max_ms")
        result["run_stall_p99_ms"] = rep.get("loop_stall_p99_ms")
        result["loop_hz"] = rep.get("loop_hz")
    else:
        result["run_stall_max_ms"] = result["run_stall_p99_ms"] = None
        result["error"] = f"no report (exit {proc.returncode}): {text.strip()[-300:]}"
    result.setdefault("loop_stall_max_ms", None)
    result.setdefault("loop_stall_p99_ms", None)
    if args.profile and profile.is_file():
        result["profile"] = json.loads(profile.read_text())
    return result


async def _attach(sock: str, proc: subprocess.Popen) -> Operator:
    """Connect the operator once the socket is up and wait for the lock (HOLD)."""
    t_end = time.monotonic() + START_TIMEOUT_S
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"the simulation exited with status {proc.returncode}")
        try:
            client = await ControlClient.connect(sock, client="bench-operator")
            break
        except (ConnectionError, OSError):
            if time.monotonic() > t_end:
                raise RuntimeError(f"no control socket at {sock} within {START_TIMEOUT_S:g} s")
            await asyncio.sleep(0.1)
    await client.subscribe(OPERATOR_RATE_HZ, points=False)
    while client.snapshot().state.value != "HOLD":
        if time.monotonic() > t_end:
            raise RuntimeError("the simulation did not lock")
        await asyncio.sleep(0.05)
    return Operator(client)


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.1f}"


def _finite(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 3)


def line_for(r: dict) -> str:
    op = "yes" if r.get("operator_ok") else "NO (lockout)"
    counts = ", ".join(f"{k} {v}" for k, v in sorted(r.get("counts", {}).items()))
    extra = f"; {r['fresh_connect_error']}" if r.get("fresh_connect_error") else ""
    return (f"{r['case']:15s} loop stall max {_fmt(r['loop_stall_max_ms']):>7s} ms, "
            f"p99 {_fmt(r['loop_stall_p99_ms']):>6s} ms (whole run "
            f"{_fmt(r.get('run_stall_max_ms'))} / {_fmt(r.get('run_stall_p99_ms'))}); "
            f"operator telemetry {op} "
            f"(longest gap {r.get('max_gap_s', float('nan')):.2f} s, "
            f"{r.get('telemetry_lines', 0)} lines){extra}; tracebacks {r['tracebacks']}"
            + (f"; {counts}" if counts else "") + (f"; {r['error']}" if r.get("error") else ""))


# The control socket's callbacks in the controller's loop (tools/loop_profile.py names them):
# the server's and its connections', and asyncio's socket transports (in the controller
# process only the control socket uses them; the serial link has its own reader).
SOCKET_CALLBACKS = ("ControlServer", "ClientConnection", "_SelectorSocketTransport",
                    "_SelectorTransport", "_accept_connection")


def is_socket_callback(name: str) -> bool:
    return any(k in name for k in SOCKET_CALLBACKS)


def window_stalls(prof: dict, r: dict) -> list[dict]:
    """The profile's late ticks within the window the case's stall figure covers."""
    t_to = r.get("window_to_monotonic")
    if t_to is None or "t_start_monotonic" not in prof:
        return prof["stalls"]
    t_from = t_to - LOOP_HEALTH_WINDOW_S
    return [st for st in prof["stalls"]
            if t_from <= prof["t_start_monotonic"] + st["t_s"] <= t_to]


def profile_summary(prof: dict, r: dict) -> dict:
    """What of the case's stalls (within its window) is the socket's: the most socket-callback
    time inside one late tick's stretch, and the longest socket callback; against the
    longest frame step (the controller's ``simulate`` task) in a late tick, and full
    collections."""
    stalls = window_stalls(prof, r)
    in_stall = [(sum(w for n, _, w, _ in st["by_callback"] if is_socket_callback(n)),
                 sum(c for n, _, _, c in st["by_callback"] if is_socket_callback(n)))
                for st in stalls]
    sock = max(in_stall, default=(0.0, 0.0))
    frame = [(w, c) for st in stalls for n, _, w, c in st["by_callback"] if n == "task simulate"]
    sock_cbs = [c for c in prof["callbacks"] if is_socket_callback(c["callback"])]
    return {"late_ticks": len(stalls),
            "worst_late_ms": max((st["late_ms"] for st in stalls), default=0.0),
            "socket_in_a_stall_ms": round(sock[0], 2),
            "socket_in_a_stall_cpu_ms": round(sock[1], 2),
            "socket_callback_max_cpu_ms": max((c.get("max_cpu_ms", 0.0) for c in sock_cbs),
                                              default=0.0),
            "frame_step_in_a_stall_ms": round(max((w for w, _ in frame), default=0.0), 2),
            "frame_step_in_a_stall_cpu_ms": round(max((c for _, c in frame), default=0.0), 2),
            "gc_in_a_stall_ms": round(max((st.get("gc_ms", 0.0) for st in stalls),
                                          default=0.0), 2),
            "full_collections": sum(1 for g in prof.get("gc_full", [])
                                    if g.get("during_loop_health", True))}


def profile_lines(r: dict) -> list[str]:
    """--profile: the case's longest callbacks and how its worst stalls were spent."""
    prof = r.get("profile")
    if not prof:
        return []
    out = ["    longest callbacks: " + "; ".join(
        f"{c['callback']} {c['max_ms']:.1f} ms (cpu max {c.get('max_cpu_ms', 0):.1f}, "
        f"x{c['count']})" for c in prof["callbacks"][:4])]
    out.append("    gc: " + "; ".join(f"gen {g['generation']} x{g['count']} max {g['max_ms']:.1f} ms"
                                      for g in prof.get("gc", [])))
    s = profile_summary(prof, r)
    out.append(f"    in the window: {s['late_ticks']} ticks over {prof['stall_ms']:g} ms late "
               f"(worst {s['worst_late_ms']:.1f}); in one of them at most: the socket's "
               f"callbacks {s['socket_in_a_stall_ms']:.1f} ms (cpu "
               f"{s['socket_in_a_stall_cpu_ms']:.1f}), the frame step "
               f"{s['frame_step_in_a_stall_ms']:.1f} ms (cpu "
               f"{s['frame_step_in_a_stall_cpu_ms']:.1f}), the collector "
               f"{s['gc_in_a_stall_ms']:.1f} ms; the socket's longest callback on the CPU "
               f"{s['socket_callback_max_cpu_ms']:.1f} ms")
    stalls = sorted(window_stalls(prof, r), key=lambda st: -st["late_ms"])
    out.append("    the worst in the window:")
    for st in stalls[:3]:
        top = ", ".join(f"{n} {w:.1f}/{c:.1f}" for n, w, c in st["longest"][:3])
        out.append(f"      {st['late_ms']:.1f} ms at {st['t_s']:.1f} s: {st['callbacks']} "
                   f"callbacks {st['callbacks_ms']:.1f} ms (cpu {st['callbacks_cpu_ms']:.1f}), "
                   f"select past due {st['select_late_ms']:.1f}, other {st['other_ms']:.1f}; "
                   f"gc {st.get('gc_ms', 0):.1f} (gen {st.get('gc_generations')}); "
                   f"longest (wall/cpu ms): {top}")
    return out


async def main_async(args) -> int:
    cfg = load_config_or_exit(args.config)
    cases = ["none"] + [c for c in ATTACKS if c in args.only]
    with tempfile.TemporaryDirectory(prefix="gimbal-abuse-") as tmp:
        work = Path(tmp)
        port, token = free_port(), secrets.token_hex(16)
        config = write_config(args.config, work, port, token)
        print(f"# real-time sim per case, attack {args.attack_s:g} s + settle {args.settle_s:g} s; "
              f"max_clients {cfg.telemetry.max_clients}, max_line_bytes "
              f"{cfg.telemetry.max_line_bytes}; loop stall = lateness of the controller's "
              f"10 ms timer (wall time) over its last {LOOP_HEALTH_WINDOW_S:g} s: the attack, "
              f"the settling and the warm-up's last "
              f"{LOOP_HEALTH_WINDOW_S - args.attack_s - args.settle_s:g} s", flush=True)
        results = []
        for name in cases:
            r = await run_case(name, config, port, token, cfg.telemetry.max_clients, args, work)
            results.append(r)
            print(line_for(r), flush=True)
            for line in profile_lines(r):
                print(line, flush=True)
            if args.logs:
                Path(args.logs).mkdir(parents=True, exist_ok=True)
                (Path(args.logs) / f"{name}.stderr").write_bytes(
                    (work / f"{name}.stderr").read_bytes())
                if r.get("profile"):
                    (Path(args.logs) / f"{name}.loop.json").write_text(
                        json.dumps(r["profile"], indent=1))
    attacks = [r for r in results if r["case"] != "none"]
    stalls = [r["loop_stall_max_ms"] for r in attacks if r["loop_stall_max_ms"] is not None]
    missing = [r["case"] for r in attacks if r["loop_stall_max_ms"] is None]
    base = results[0]
    print(f"no attack: loop stall max {_fmt(base['loop_stall_max_ms'])} ms, p99 "
          f"{_fmt(base['loop_stall_p99_ms'])} ms (whole run {_fmt(base.get('run_stall_max_ms'))}"
          f" / {_fmt(base.get('run_stall_p99_ms'))} ms)"
          + (f"; no stall figure (run killed) for {', '.join(missing)}" if missing else ""))
    profiled = [(r["case"], profile_summary(r["profile"], r)) for r in results
                if r.get("profile")]
    if profiled:
        def most(key: str) -> str:
            case, s = max(profiled, key=lambda cs: cs[1][key])
            return f"{s[key]:.1f} ms ({case})"
        print(f"profile, within one late tick at most: the socket's callbacks "
              f"{most('socket_in_a_stall_ms')}, on the CPU {most('socket_in_a_stall_cpu_ms')}; "
              f"the frame step {most('frame_step_in_a_stall_ms')}, on the CPU "
              f"{most('frame_step_in_a_stall_cpu_ms')}; the collector "
              f"{most('gc_in_a_stall_ms')}; full collections while measured: "
              f"{sum(s['full_collections'] for _, s in profiled)}")
    print(json.dumps({"attacks": len(attacks),
                      "loop_stall_max_ms": round(max(stalls), 1) if stalls and not missing
                      else None,
                      "operator_lockouts": sum(1 for r in attacks if not r.get("operator_ok")),
                      "tracebacks": sum(r["tracebacks"] for r in results)}))
    return 0


def _attack_list(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in ATTACKS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of "
                                         f"{', '.join(ATTACKS)}, got {text!r}")
    return names


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(SIM_CONFIG), help="sim config (default configs/sim.yaml)")
    ap.add_argument("--attack-s", type=positive_float, default=3.0,
                    help="time bound of each attack, s (default 3)")
    ap.add_argument("--settle-s", type=positive_float, default=1.0,
                    help="quiet time after each attack before the controller is stopped, s")
    ap.add_argument("--warmup-s", type=positive_float, default=2.0,
                    help="time after the lock before the attack starts, s (default 2: the "
                         "stall window reaches 1 s into it, not back to the lock)")
    ap.add_argument("--only", type=_attack_list, default=list(ATTACKS), metavar="A,B",
                    help=f"attacks to run (default all: {','.join(ATTACKS)})")
    ap.add_argument("--logs", metavar="DIR", help="keep each run's stderr as DIR/CASE.stderr "
                                                  "(and with --profile DIR/CASE.loop.json)")
    ap.add_argument("--profile", action="store_true",
                    help="time every event-loop callback of the controller (tools/loop_profile.py) "
                         "and print where its stalls went: our callbacks or the machine")
    ap.add_argument("--profile-stall-ms", type=positive_float, default=10.0, metavar="MS",
                    help="with --profile: explain the ticks later than this (default 10 ms)")
    args = ap.parse_args(argv)
    if args.attack_s > 60 or args.settle_s > 60 or args.warmup_s > 60:
        ap.error("--attack-s/--settle-s/--warmup-s: expected at most 60 s each")
    if args.attack_s + args.settle_s > LOOP_HEALTH_WINDOW_S:
        ap.error(f"--attack-s + --settle-s: expected at most {LOOP_HEALTH_WINDOW_S:g} s (the "
                 f"stall figure is the controller's last {LOOP_HEALTH_WINDOW_S:g} s), got "
                 f"{args.attack_s + args.settle_s:g}")
    return asyncio.run(main_async(args))


if __name__ == "__main__":
    raise SystemExit(main())
