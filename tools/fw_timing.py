#!/usr/bin/env python3
"""Servo firmware timing in simavr: frame -> pulse latency and the period interrupt's duration.

    make -C firmware/arduino sim
    python3 tools/fw_timing.py                          # the current firmware, 50 and 333 Hz
    python3 tools/fw_timing.py --elf OLD.elf --hello-version 2 --isr-vector 20 --period-ms 20

Feeds the USART1 build in simavr (firmware/arduino/sim/harness.c, scripted input: exact,
known arrival times, faster than real time) a HELLO, ENABLE and --frames SET_TARGETS whose
delimiters fall at random phases of the servo period (seeded), each a width change that one
slew step completes, and measures on the OC1A pin:

- latency: from the moment the firmware reads a setpoint's 0x00 delimiter (UDR1) to the
  rising edge of the first pulse with the new width (the servo reads the width at the
  falling edge, reported too);
- the period interrupt (TIMER3_COMPA, vector 32; the 0.2.x firmware ran its period update in
  TIMER1_OVF, vector 20): cycles from its vector jump to its RETI, during a stream of
  setpoints with rates and max_step (the longest path).

Prints a table and, last, one JSON line. Simulated time, not wall time: the figures do not
depend on the machine's load.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import random
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from gimbal_vbac.cliargs import positive_int, seed  # noqa: E402
from gimbal_vbac.link import protocol as P  # noqa: E402

FW = REPO / "firmware" / "arduino"
UART_MS_PER_BYTE = 0.18715          # simavr 1.6's UART delivery, one byte per 187 us


def _scripted():
    spec = importlib.util.spec_from_file_location("gimbal_fw_scripted", FW / "sim" / "scripted.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def stream(period_ms: int, frames: int, seed: int, hello_version: int, *, rates: bool):
    """(delimiter time in firmware ms, message, expected ch0 width or None)."""
    rng = random.Random(seed)
    out = [(5.0, P.Hello(hello_version), None)]
    t = 8.0
    if period_ms != 20:
        out.append((t, P.SetFramePeriod(period_ms), None))
        t += 3.0
    out.append((t, P.Enable(), None))
    t += 2 * 20 + 5                          # the first pulses are on
    step = 12000 * period_ms // 1000         # default max_speed: one step per period
    amp = min(100, step // 2 - 3)
    for i in range(frames):
        offset = amp if i % 2 == 0 else -amp
        if rates:
            msg = P.SetTargets((offset, -offset, offset), rng.randrange(1, 200),
                               tuple(rng.randrange(-3000, 3001) for _ in range(3)))
        else:
            msg = P.SetTargets((offset, 0, 0))
        out.append((t, msg, 3000 + offset))
        # the next one after this change has shown: two periods, a random phase, the frame
        t += 2 * period_ms + rng.uniform(0, period_ms) + 3.0
    return out


def run(harness: str, elf: str, items, *, isr_vector: int | None):
    scripted = _scripted()
    chunks = []
    for seq, (t, msg, _) in enumerate(items):
        wire = P.encode_frame(msg, seq % 256)
        chunks.append((t - UART_MS_PER_BYTE * len(wire), wire))
    stop = items[-1][0] + 80
    return scripted.run_scripted(harness, elf, chunks, stop,
                                 isr_vectors=() if isr_vector is None else (isr_vector,))


def latencies(res, items) -> tuple[list[float], list[float]]:
    """(rise, fall) latencies in ms of the setpoints that change the width."""
    events = [(t, w) for t, w in res.changes.get(0, []) if w is not None]
    rise, fall = [], []
    for (t_rx, (_, _, width)) in zip(res.rx0_ms, items):
        if width is None:
            continue
        for t_rise, w in events:
            if t_rise >= t_rx - 0.01 and w == width:
                rise.append(t_rise - t_rx)
                fall.append(t_rise + w / 2000.0 - t_rx)
                break
    return rise, fall


def summary(xs: list[float]) -> dict:
    return {"n": len(xs), "min": round(min(xs), 2), "median": round(statistics.median(xs), 2),
            "max": round(max(xs), 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--elf", default=str(FW / "build" / "gimbal_fw_uart.elf"),
                    help="USART1 firmware build (default: %(default)s)")
    ap.add_argument("--harness", default=str(FW / "build" / "harness"))
    ap.add_argument("--frames", type=positive_int, default=50, help="setpoints per measurement")
    ap.add_argument("--seed", type=seed, default=1)
    ap.add_argument("--period-ms", type=positive_int, action="append",
                    help="servo frame period(s) to measure, 3..20 (default: 20 and 3)")
    ap.add_argument("--hello-version", type=int, default=P.PROTOCOL_VERSION,
                    help="protocol version in HELLO (2 for the 0.2.x firmware)")
    ap.add_argument("--isr-vector", type=int, default=32,
                    help="vector of the period update (32 TIMER3_COMPA; 20 TIMER1_OVF in 0.2.x)")
    args = ap.parse_args(argv)
    # the flags first, then the files they name (a bad flag is reported as such on a
    # machine without the firmware build too)
    if args.frames < 2:
        print(f"fw_timing.py: --frames: expected at least 2, got {args.frames}", file=sys.stderr)
        return 2
    periods = args.period_ms or [20, 3]
    lo, hi = P.FRAME_PERIOD_MS_RANGE
    bad = [p for p in periods if not lo <= p <= hi]
    if bad:
        print(f"fw_timing.py: --period-ms: expected {lo}..{hi}, got {bad[0]}", file=sys.stderr)
        return 2
    for what, path in (("--elf", args.elf), ("--harness", args.harness)):
        if not Path(path).is_file():
            print(f"fw_timing.py: {what} {path} does not exist (make -C firmware/arduino sim)",
                  file=sys.stderr)
            return 2
    result = {"elf": args.elf, "frames": args.frames, "seed": args.seed, "latency": {}}
    print(f"{'period':>8} {'delimiter -> rising edge (min/median/max ms)':>46} "
          f"{'-> falling edge':>22}")
    for period in periods:
        items = stream(period, args.frames, args.seed, args.hello_version, rates=False)
        res = run(args.harness, args.elf, items, isr_vector=None)
        rise, fall = latencies(res, items)
        if len(rise) < args.frames:
            print(f"fw_timing.py: only {len(rise)} of {args.frames} setpoints showed on the pin "
                  f"at {period} ms", file=sys.stderr)
            return 1
        r, f = summary(rise), summary(fall)
        result["latency"][str(period)] = {"rise_ms": r, "fall_ms": f}
        print(f"{period:>6}ms {r['min']:>24.2f} / {r['median']:.2f} / {r['max']:.2f}"
              f" {f['min']:>12.2f} / {f['median']:.2f} / {f['max']:.2f}")
    items = stream(periods[0], args.frames, args.seed, args.hello_version, rates=True)
    res = run(args.harness, args.elf, items, isr_vector=args.isr_vector)
    t_from = items[3][0] if len(items) > 3 else 0.0
    durations = [us for t, us in res.isr_us.get(args.isr_vector, []) if t >= t_from]
    if not durations:
        print(f"fw_timing.py: vector {args.isr_vector} never ran", file=sys.stderr)
        return 1
    result["isr"] = {"vector": args.isr_vector, "runs": len(durations),
                     "max_us": round(max(durations), 1),
                     "median_us": round(statistics.median(durations), 1)}
    print(f"period interrupt (vector {args.isr_vector}) with setpoints, rates and max_step: "
          f"max {max(durations):.1f} us, median {statistics.median(durations):.1f} us over "
          f"{len(durations)} runs")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
