#!/usr/bin/env python3
"""Where does the event loop's time go? Times every asyncio callback of a program.

    python tools/loop_profile.py OUT.json [--stall-ms 10] -m gimbal_vbac sim --realtime ...

Runs the module (as ``python -m``) with ``asyncio.events.Handle._run`` and the selector's
``select`` wrapped, and writes OUT.json at exit:

* ``callbacks``: per callback (a task's coroutine, or the function a handle calls) the
  count, total and longest wall time, total and longest CPU time of the loop's thread,
  longest first;
* ``stalls``: for every tick of the controller's loop-health timer that ran more than
  ``--stall-ms`` late (docs/performance.md section 7), how that stretch of wall time was
  spent: in callbacks (``callbacks_ms``, of which ``callbacks_cpu_ms`` on the CPU: the rest
  of a callback's wall time is the thread waiting for a core or for the GIL), in
  ``select()`` past the moment the timer was due (``select_late_ms``: the kernel woke the
  thread late, or it waited for the GIL to come back), and the rest (the loop's own
  bookkeeping); with the five longest callbacks in that stretch and every callback's share
  of it (``by_callback``: name, count, wall ms, CPU ms);
* ``gc`` / ``gc_full``: the collector's passes per generation, and every full collection
  with the number of objects it walked.

So a stall can be put on our code (a long callback on the CPU) or on the machine (the loop
waiting in select or for the GIL while the simulator's threads or other processes run). This
is asyncio's debug-mode slow-callback log (``loop.slow_callback_duration``) without debug
mode's own cost (a stack extracted per handle, coroutine origin tracking), which would change
what is measured. A dev tool: the controller never imports it.
"""

from __future__ import annotations

import asyncio.events
import atexit
import gc
import json
import runpy
import selectors
import sys
import time
from collections import deque

# The ring of recent callbacks and select() calls a stall is explained from: 20 000 entries
# cover well over a second of a busy loop, longer than any stall looked for.
_RING = 20000
_clock = time.monotonic          # the loop's own clock (loop.time())
_cpu = time.thread_time          # CPU time of the calling thread (the loop's)


class _Profile:
    def __init__(self, stall_ms: float):
        self.stall_s = stall_ms / 1e3
        self.ring: deque = deque(maxlen=_RING)       # (t0, t1, cpu_s, key) of callbacks
        self.selects: deque = deque(maxlen=_RING)    # (t0, t1) of select() calls
        self.gcs: deque = deque(maxlen=_RING)        # (t0, t1, generation) of collections
        self.gc_agg = [[0, 0.0, 0.0] for _ in range(3)]  # per generation: count, total, max
        self.gc_full: list[dict] = []                # every full collection: when, how long
        self._gc_t0 = 0.0
        self.agg: dict = {}                 # key -> [count, total, max, cpu, max cpu]
        self.labels: dict = {}
        self.stalls: list[dict] = []
        self.t_start = _clock()
        self.t_health = None          # when the first loop-health tick was due

    def key(self, cb) -> object:
        owner = getattr(cb, "__self__", None)
        if isinstance(owner, asyncio.Task):          # a task's step: name its coroutine
            coro = owner.get_coro()
            code = getattr(coro, "cr_code", None) or getattr(coro, "gi_code", None)
            k = code if code is not None else type(coro)
            if k not in self.labels:
                self.labels[k] = f"task {getattr(coro, '__qualname__', type(coro).__name__)}"
            return k
        func = getattr(cb, "__func__", cb)
        if func not in self.labels:
            self.labels[func] = getattr(func, "__qualname__", None) or repr(func)
        return func

    def on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._gc_t0 = _clock()
            return
        t1 = _clock()
        g = info["generation"]
        self.gcs.append((self._gc_t0, t1, g))
        a = self.gc_agg[g]
        a[0] += 1
        a[1] += t1 - self._gc_t0
        a[2] = max(a[2], t1 - self._gc_t0)
        if g == 2:      # a full collection: how big the heap it walked was (counted after it)
            self.gc_full.append({"t_s": round(self._gc_t0 - self.t_start, 3),
                                 "ms": round((t1 - self._gc_t0) * 1e3, 2),
                                 "tracked_objects": len(gc.get_objects()),
                                 # the controller's own freeze_startup_heap() runs one
                                 # before its loop-health timer starts, outside any stall
                                 "during_loop_health": self.t_health is not None,
                                 "frozen_objects": gc.get_freeze_count()})

    def explain(self, t_due: float, t_now: float, late_s: float) -> None:
        cbs = [e for e in self.ring if e[1] > t_due and e[0] < t_now]
        in_cb = sum(min(e[1], t_now) - max(e[0], t_due) for e in cbs)
        cpu = sum(e[2] * (min(e[1], t_now) - max(e[0], t_due)) / max(e[1] - e[0], 1e-9)
                  for e in cbs)
        sel = sum(min(s[1], t_now) - max(s[0], t_due) for s in self.selects
                  if s[1] > t_due and s[0] < t_now)
        gcs = [(min(g[1], t_now) - max(g[0], t_due), g[2]) for g in self.gcs
               if g[1] > t_due and g[0] < t_now]
        top = sorted(cbs, key=lambda e: e[0] - e[1])[:5]
        share: dict = {}
        for e in cbs:
            w = min(e[1], t_now) - max(e[0], t_due)
            a = share.setdefault(e[3], [0, 0.0, 0.0])
            a[0] += 1
            a[1] += w
            a[2] += e[2] * w / max(e[1] - e[0], 1e-9)
        self.stalls.append({
            "t_s": round(t_due - self.t_start, 3), "late_ms": round(late_s * 1e3, 2),
            "callbacks": len(cbs), "callbacks_ms": round(in_cb * 1e3, 2),
            "callbacks_cpu_ms": round(cpu * 1e3, 2), "select_late_ms": round(sel * 1e3, 2),
            "other_ms": round((late_s - in_cb - sel) * 1e3, 2),
            "gc_ms": round(sum(d for d, _ in gcs) * 1e3, 2),
            "gc_generations": sorted({g for _, g in gcs}),
            "longest": [[self.labels[e[3]], round((e[1] - e[0]) * 1e3, 2),
                         round(e[2] * 1e3, 2)] for e in top],
            "by_callback": [[self.labels[k], a[0], round(a[1] * 1e3, 2), round(a[2] * 1e3, 2)]
                            for k, a in sorted(share.items(), key=lambda kv: -kv[1][1])]})

    def dump(self, path: str) -> None:
        rows = sorted(self.agg.items(), key=lambda kv: -kv[1][2])
        out = {"stall_ms": self.stall_s * 1e3, "run_s": round(_clock() - self.t_start, 2),
               # time.monotonic() at the start: the stalls' t_s are from it (the clock is
               # system-wide, so another process can place them in its own timeline)
               "t_start_monotonic": self.t_start,
               "loop_health_from_s": None if self.t_health is None
               else round(self.t_health - self.t_start, 3),
               "callbacks": [{"callback": self.labels[k], "count": a[0],
                              "total_ms": round(a[1] * 1e3, 2), "max_ms": round(a[2] * 1e3, 3),
                              "cpu_ms": round(a[3] * 1e3, 2), "max_cpu_ms": round(a[4] * 1e3, 3)}
                             for k, a in rows],
               "gc": [{"generation": g, "count": a[0], "total_ms": round(a[1] * 1e3, 2),
                       "max_ms": round(a[2] * 1e3, 2)} for g, a in enumerate(self.gc_agg)],
               "gc_full": self.gc_full,
               "stalls": self.stalls}
        with open(path, "w") as f:
            json.dump(out, f, indent=1)


def install(out_path: str, stall_ms: float = 10.0) -> _Profile:
    prof = _Profile(stall_ms)
    orig_run = asyncio.events.Handle._run

    def _run(handle):
        cb = handle._callback
        t0 = _clock()
        c0 = _cpu()
        owner = getattr(cb, "__self__", None)
        if type(owner).__name__ == "LoopHealth" and getattr(cb, "__name__", "") == "_tick":
            if prof.t_health is None:
                prof.t_health = handle._when
            late = t0 - handle._when
            if late > prof.stall_s:
                prof.explain(handle._when, t0, late)
        try:
            return orig_run(handle)
        finally:
            t1 = _clock()
            c = _cpu() - c0
            k = prof.key(cb)
            prof.ring.append((t0, t1, c, k))
            a = prof.agg.get(k)
            if a is None:
                prof.agg[k] = [1, t1 - t0, t1 - t0, c, c]
            else:
                a[0] += 1
                a[1] += t1 - t0
                a[3] += c
                if t1 - t0 > a[2]:
                    a[2] = t1 - t0
                if c > a[4]:
                    a[4] = c

    asyncio.events.Handle._run = _run
    sel_cls = type(selectors.DefaultSelector())
    orig_select = sel_cls.select

    def select(self, timeout=None):
        t0 = _clock()
        try:
            return orig_select(self, timeout)
        finally:
            prof.selects.append((t0, _clock()))

    sel_cls.select = select
    gc.callbacks.append(prof.on_gc)
    atexit.register(prof.dump, out_path)
    return prof


def _usage_error(message: str) -> None:
    print(f"loop_profile.py: {message}", file=sys.stderr)
    raise SystemExit(2)


def main(argv: list[str]) -> None:
    # Parsed by hand: everything after "-m MODULE" belongs to the module (argparse would
    # take the module's own flags for ours).
    if "-m" not in argv or argv.index("-m") + 1 >= len(argv):
        _usage_error("expected OUT.json [--stall-ms MS] -m MODULE [ARGS...]")
    m = argv.index("-m")
    opts, module, rest = argv[:m], argv[m + 1], argv[m + 2:]
    if not opts or opts[0].startswith("-"):
        _usage_error("expected the output file (OUT.json) first")
    out, stall_ms = opts[0], 10.0
    if opts[1:]:
        if opts[1:2] != ["--stall-ms"] or len(opts) != 3:
            _usage_error(f"expected only --stall-ms MS before -m, got {' '.join(opts[1:])!r}")
        try:
            stall_ms = float(opts[2])
        except ValueError:
            stall_ms = float("nan")
        if not 0 < stall_ms < float("inf"):
            _usage_error(f"--stall-ms: expected a number of milliseconds > 0, got {opts[2]!r}")
    install(out, stall_ms)
    sys.argv = [module] + rest
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])
