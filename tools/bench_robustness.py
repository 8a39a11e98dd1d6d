#!/usr/bin/env python3
"""Robustness benchmark: our law and the proportional law on plants drawn from the plant box.

N plants (``sim.plant: random``, seeds 0..N-1; gimbal_vbac/sim/plant.py BOX, the ranges and
their sources in docs/simulator.md) each run the handheld base for ``--duration`` simulated
seconds with the shipped controller config (the controller's model of the plant untouched),
once with the proportional law and once with ours (feedforward, with its online timing
estimate and guard); and, column ``identified``, ours once more after ``gimbal-vbac identify``
on that plant (still base, three joints), with its plant file (``control.plant_file``;
docs/identify.md). The full closed loop on the virtual clock: rendered camera, tracker,
controller, link over a pty, simulated firmware, servo physics.

Prints one row per plant (its camera latency, servo response, deadband and play, the RMS
pointing error of both laws and of ours with the identified plant, ours' guard events and
final prediction level), then as its LAST line one JSON object:
{"plants", "proportional_median_rms_deg", "ours_median_rms_deg", "ours_worst_rms_deg",
"ours_worse_than_proportional", "within_50pct_worst_rms_deg", "guard_events_total",
"nominal_rms_deg", "identified_median_rms_deg", "identified_worst_rms_deg",
"identified_refused", "identified_calibration_errors", "identify_max_s"}. "within 50 %":
plants whose camera latency and mean servo equivalent lag are both within +-50 % of the
controller's model (control.feedforward.camera_latency_s, servo_lag_s). "nominal": one more
run of ours on the nominal plant (``sim.plant: nominal``). "identified": a plant whose
identification is refused runs with the shipped model (counted in identified_refused); one
whose scale is more than 10 % off is a calibration error to the command, but its plant file is
used here (counted in identified_calibration_errors); identify_max_s: the longest
identification, simulated seconds.

Usage: python tools/bench_robustness.py [--plants 24] [--duration 20] [--seed 1] [--workers 2]
       [--no-identified]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gimbal_vbac.cliargs import load_config_or_exit, positive_float, positive_int  # noqa: E402
from gimbal_vbac.config import SIM_CONFIG  # noqa: E402

BAND = 0.5          # "within +-50 % of the nominal delay and lag"


def _run(job: tuple) -> dict:
    """One simulation in a worker process: the report's key figures."""
    config, plant_seed, law, duration, seed = job
    import cv2
    cv2.setNumThreads(1)
    from gimbal_vbac.config import load_config, replace_in
    from gimbal_vbac.logsetup import setup_logging
    from gimbal_vbac.sim.closed_loop import sim_config, simulate
    setup_logging("ERROR")
    cfg = sim_config(load_config(config), duration_s=duration, motion="handheld", seed=seed,
                     law="feedforward" if law == "identified" else law)
    if plant_seed is not None:
        cfg = replace_in(cfg, "sim.plant", "random")
        cfg = replace_in(cfg, "sim.plant_seed", int(plant_seed))
    w0 = time.perf_counter()
    ident: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench-identify-") as tmp:
        if law == "identified":
            ident = _identify(cfg, Path(tmp) / "plant.yaml")
            if ident["plant_file"]:
                cfg = replace_in(cfg, "control.plant_file", ident["plant_file"])
        r = asyncio.run(simulate(cfg)).report
    return {"plant_seed": plant_seed, "law": law, "rms": r["rms_error_deg"],
            "max": r["max_error_deg"], "guard_events": r.get("guard_events", 0),
            "level": r.get("law_level"), "faults": r["faults"],
            "latency_est_ms": r.get("estimated_camera_latency_ms"),
            "lag_est_ms": r.get("estimated_servo_lag_ms"), "plant": r["plant"],
            "wall_s": time.perf_counter() - w0, **ident}


def _identify(cfg, path: Path) -> dict:
    """`gimbal-vbac identify` on the run's plant (a still base, the same seeds), its plant file
    written to ``path``: what the identified run needs to know."""
    from gimbal_vbac.config import replace_in
    from gimbal_vbac.ident.cli import identify
    from gimbal_vbac.ident.plant_file import write_plant_file
    from gimbal_vbac.ident.procedure import IdentifyError
    try:
        res = asyncio.run(identify(replace_in(cfg, "sim.profile", "still")))
    except IdentifyError as exc:
        return {"plant_file": None, "refused": str(exc), "identify_s": None,
                "calibration_errors": 0}
    write_plant_file(path, res.plant)
    return {"plant_file": str(path), "refused": None, "identify_s": res.duration_s,
            "calibration_errors": len(res.problems)}


def _describe(plant: dict) -> dict:
    from gimbal_vbac.sim.plant import ServoPlant, equivalent_lag_s
    servos = [ServoPlant(**s) for s in plant["servos"]]
    return {"latency_ms": plant["camera"]["latency_s"] * 1e3,
            "lag_ms": float(np.mean([equivalent_lag_s(s) for s in servos])) * 1e3,
            "fn_hz": min(s.natural_hz or float("inf") for s in servos),
            "zeta": min(s.damping for s in servos),
            "deadband_us": max(s.deadband_us for s in servos),
            "backlash_deg": max(s.backlash_deg for s in servos)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(SIM_CONFIG), help="sim config (the controller's model)")
    ap.add_argument("--plants", type=positive_int, default=24, help="plants drawn from the box")
    ap.add_argument("--duration", type=positive_float, default=20.0,
                    help="simulated seconds per run")
    ap.add_argument("--seed", type=int, default=1, help="seed of the handheld motion and noise")
    ap.add_argument("--workers", type=positive_int, default=2, help="worker processes")
    ap.add_argument("--no-identified", dest="identified", action="store_false",
                    help="leave out the identified column (identify each plant, then hold with "
                         "its plant file)")
    args = ap.parse_args(argv)
    cfg = load_config_or_exit(args.config)     # a bad file: its errors, not one per worker
    ff = cfg.control.feedforward
    w0 = time.perf_counter()
    laws = ("proportional", "feedforward") + (("identified",) if args.identified else ())
    jobs = [(args.config, p, law, args.duration, args.seed)
            for p in range(args.plants) for law in laws]
    jobs.append((args.config, None, "feedforward", args.duration, args.seed))
    with mp.get_context("spawn").Pool(args.workers) as pool:
        out = pool.map(_run, jobs, chunksize=1)
    res = {(o["plant_seed"], o["law"]): o for o in out}
    nominal = res[(None, "feedforward")]
    print(f"robustness: {args.plants} plants from the box, handheld {args.duration:g} s, seed "
          f"{args.seed}; controller model: camera latency {ff.camera_latency_s * 1e3:.1f} ms, "
          f"servo lag {ff.servo_lag_s * 1e3:.1f} ms ({time.perf_counter() - w0:.0f} s wall)")
    print(f"{'plant':>5} {'lat ms':>6} {'lag ms':>6} {'fn Hz':>5} {'zeta':>4} {'db us':>5} "
          f"{'play':>5} {'band':>4} | {'prop RMS':>8} {'ours RMS':>8} {'ours max':>8} "
          f"{'guard':>5} {'level':>12} {'est lat/lag ms':>14} | {'identified':>10}")
    ours, prop, band, worse, guard = [], [], [], 0, 0
    ident, refused, cal_errors, ident_s = [], 0, 0, []
    for p in range(args.plants):
        o, q = res[(p, "feedforward")], res[(p, "proportional")]
        i = res.get((p, "identified"))
        if i is not None:
            ident.append(i["rms"])
            refused += i["refused"] is not None
            cal_errors += i["calibration_errors"] > 0
            if i["identify_s"] is not None:
                ident_s.append(i["identify_s"])
        d = _describe(o["plant"])
        in_band = abs(d["latency_ms"] / (ff.camera_latency_s * 1e3) - 1) <= BAND and \
            abs(d["lag_ms"] / (ff.servo_lag_s * 1e3) - 1) <= BAND
        ours.append(o["rms"])
        prop.append(q["rms"])
        worse += o["rms"] > q["rms"]
        guard += o["guard_events"]
        if in_band:
            band.append(o["rms"])
        print(f"{p:>5} {d['latency_ms']:>6.1f} {d['lag_ms']:>6.1f} {d['fn_hz']:>5.1f} "
              f"{d['zeta']:>4.2f} {d['deadband_us']:>5.2f} {d['backlash_deg']:>5.2f} "
              f"{'yes' if in_band else '':>4} | {q['rms']:>8.3f} {o['rms']:>8.3f} {o['max']:>8.3f} "
              f"{o['guard_events']:>5} {str(o['level']):>12} "
              f"{o['latency_est_ms'] or 0:>6.1f}/{o['lag_est_ms'] or 0:<6.1f} | "
              + (f"{i['rms']:>10.3f}" + (" (refused: shipped model)" if i["refused"] else "")
                 + (" (calibration error)" if i["calibration_errors"] else "")
                 if i is not None else f"{'-':>10}"))
    print(f"nominal plant: ours {nominal['rms']:.3f} deg RMS (max {nominal['max']:.3f})")
    print(json.dumps({
        "plants": args.plants,
        "proportional_median_rms_deg": round(float(np.median(prop)), 4),
        "ours_median_rms_deg": round(float(np.median(ours)), 4),
        "ours_worst_rms_deg": round(float(np.max(ours)), 4),
        "ours_worse_than_proportional": int(worse),
        "within_50pct_worst_rms_deg": round(float(np.max(band)), 4) if band else None,
        "within_50pct_plants": len(band),
        "guard_events_total": int(guard),
        "nominal_rms_deg": round(nominal["rms"], 4),
        "identified_median_rms_deg": round(float(np.median(ident)), 4) if ident else None,
        "identified_worst_rms_deg": round(float(np.max(ident)), 4) if ident else None,
        "identified_refused": refused if ident else None,
        "identified_calibration_errors": cal_errors if ident else None,
        "identify_max_s": round(max(ident_s), 1) if ident_s else None,
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
