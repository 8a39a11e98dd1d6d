"""tools/loop_profile.py puts a stall of the controller's loop-health timer on the callback
that held the loop, and on the collector when a full collection did."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# A loop with the controller's health timer, one callback that holds the loop 60 ms on the
# CPU (busy, so the block is at least 60 ms of wall time however loaded the machine is),
# and one full collection of a heap of cycles.
PROGRAM = textwrap.dedent("""
    import asyncio, gc, time
    from gimbal_vbac.service.loop_health import LoopHealth

    def hog():
        t_end = time.monotonic() + 0.060
        while time.monotonic() < t_end:
            pass

    def collect():
        junk = [[] for _ in range(200000)]
        for a in junk:
            a.append(a)                 # cycles: only the collector frees them
        del junk, a
        gc.collect()

    async def main():
        h = LoopHealth(period_s=0.005)
        h.start()
        await asyncio.sleep(0.05)
        asyncio.get_running_loop().call_soon(hog)
        await asyncio.sleep(0.1)
        asyncio.get_running_loop().call_soon(collect)
        await asyncio.sleep(0.1)
        h.stop()

    asyncio.run(main())
""")


def test_a_stall_is_put_on_the_callback_that_held_the_loop(tmp_path):
    (tmp_path / "stalling.py").write_text(PROGRAM)
    out = tmp_path / "loop.json"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(ROOT)]))
    p = subprocess.run([sys.executable, str(ROOT / "tools" / "loop_profile.py"), str(out),
                        "--stall-ms", "20", "-m", "stalling"],
                       capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 0, p.stderr
    prof = json.loads(out.read_text())
    by_name = {c["callback"]: c for c in prof["callbacks"]}
    assert by_name["hog"]["count"] == 1 and by_name["hog"]["max_ms"] >= 60.0
    hog = [st for st in prof["stalls"] if st["longest"][0][0] == "hog"]
    assert len(hog) == 1
    st = hog[0]
    # late by the block less at most one 5 ms period; the block is the callbacks' time
    assert st["late_ms"] >= 55.0 and st["callbacks_ms"] >= 55.0
    assert st["longest"][0][1] >= 60.0
    coll = [st for st in prof["stalls"] if st["longest"][0][0] == "collect"]
    assert len(coll) == 1 and 2 in coll[0]["gc_generations"] and coll[0]["gc_ms"] > 0
    assert [g["generation"] for g in prof["gc"]] == [0, 1, 2] and prof["gc"][2]["count"] >= 1
    full = [g for g in prof["gc_full"] if g["during_loop_health"]]
    assert full and full[0]["tracked_objects"] > 0 and prof["loop_health_from_s"] > 0
