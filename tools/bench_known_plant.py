#!/usr/bin/env python3
"""What the hold law reaches on the plant box with the plant known, in a fast kinematic loop.

tools/bench_robustness.py runs the whole closed loop (rendered camera, tracker, link over a
pty) and takes ~30 s a plant; this bench keeps what decides the control law's accuracy and
drops the imaging, so a question about the law is answered in seconds a plant: features are
ideal projections of fixed world directions (0.05 px of noise), the exposure k / fps, the
capture stamp the plant's camera latency later (no jitter, no late or dropped frames, no
exposure steps: those are bench_robustness's), the setpoints go as protocol bytes to the
simulated firmware (sim/firmware.py, held to the C firmware's timing by
tests/firmware/test_firmware.py) and the servo physics of the plant (sim/servos.py: response,
rate limit, dead band, play, dead time, scale and centre errors), the controller is
:class:`~gimbal_vbac.control.core.ControlCore` with the config's law.

Per plant (``sim.plant: random``, seeds 0..N-1, and the nominal plant) it runs the handheld
base with the law's model of the plant as

  ``shipped``  the config's model (one response for three servos), its estimate and guard;
  ``known``    the true one per servo (control.guard.TimingModel.per_joint: each servo's
               response, its delay = camera latency + dead time), the guard off;
  ``known+play``  the same with each servo's play (JointResponse.backlash_rad) compensated;

and prints one row per plant and, last, one JSON line {"plants", "shipped_median_rms_deg",
"shipped_worst_rms_deg", "known_median_rms_deg", "known_worst_rms_deg",
"known_play_median_rms_deg", "known_play_worst_rms_deg", "nominal_rms_deg"}.

Usage: python tools/bench_known_plant.py [--plants 12] [--duration 20] [--seed 1] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gimbal_vbac.cliargs import load_config_or_exit, positive_float, positive_int  # noqa: E402

MODELS = ("shipped", "known", "known+play")


def kinematic_loop(cfg, plant, duration_s: float, seed: int, model=None,
                   n_points: int = 40, noise_px: float = 0.05) -> float:
    """RMS pointing error (deg, after the first 0.5 s) of the handheld base held by
    ControlCore on ``plant``; ``model``: a TimingModel to run instead of the config's (the
    guard off)."""
    from gimbal_vbac.control.core import ControlCore
    from gimbal_vbac.control.guard import TrialGuard
    from gimbal_vbac.control.kinematics import base_to_ee_rotation, rotation_angle, \
        rpy_deg_to_matrix
    from gimbal_vbac.link import protocol as P
    from gimbal_vbac.link.units import joint_rate_to_ticks_s, joint_to_offsets_ticks
    from gimbal_vbac.sim.firmware import SimulatedFirmware
    from gimbal_vbac.sim.harness import run_firmware_until
    from gimbal_vbac.sim.motion import make_profile
    from gimbal_vbac.sim.servos import ServoPhysics

    fps = cfg.camera.fps
    base = make_profile("handheld", seed)
    R_ec = rpy_deg_to_matrix(*cfg.kinematics.camera_mount.rpy_deg).T
    core = ControlCore(cfg)
    if model is not None:
        core.set_timing_model(model)
        law = core.law_impl
        law.guard_enabled = False
        law.guard = TrialGuard(law.FULL, model)
    servos = ServoPhysics(cfg, 0.0, plant=plant)
    fw = SimulatedFirmware()
    seq = [0]

    def send(msg) -> None:
        fw.receive(P.encode_frame(msg, seq[0] % 256))
        seq[0] += 1

    send(P.Hello(P.PROTOCOL_VERSION))
    send(P.Enable())
    # the firmware's period grid, as the controller learns it from STATUS (exact here)
    core.servo.set_period_grid(0.0, 0.020, cfg.control.feedforward.transport_delay_s)
    rng = np.random.default_rng(seed)
    q0 = np.radians(cfg.kinematics.home_deg)

    def camera_in_world(t: float, q: np.ndarray) -> np.ndarray:
        return base.rotation(t) @ base_to_ee_rotation(q) @ R_ec

    R0 = camera_in_world(0.0, q0)
    # world directions in front of the camera at home (normalized image +-0.4 x +-0.3)
    dirs = np.column_stack([rng.uniform(-0.4, 0.4, n_points), rng.uniform(-0.3, 0.3, n_points),
                            np.ones(n_points)]) @ R0.T
    f_px = 260.0                              # the noise's scale: px -> normalized

    def features(R: np.ndarray) -> np.ndarray:
        Xc = dirs @ R
        return Xc[:, :2] / Xc[:, 2:3]

    s_star = features(R0)
    core.reset(q0, 0.0)
    delivered = 0
    errors = []
    latency = plant.camera.latency_s
    processing = cfg.sim.processing_ms / 1e3
    t_prev = None
    for k in range(int(duration_s * fps)):
        t_exp = k / fps
        t_cap = t_exp + latency
        t_write = t_cap + processing
        delivered = run_firmware_until(fw, servos, delivered, t_cap)
        R = camera_in_world(t_exp, servos.q_at(t_exp))
        errors.append(math.degrees(rotation_angle(R @ R0.T)))
        s = features(R) + rng.normal(0.0, noise_px / f_px, (n_points, 2))
        delivered = run_firmware_until(fw, servos, delivered, t_write)
        dt = t_cap - t_prev if t_prev is not None else 1.0 / fps
        t_prev = t_cap
        out = core.step(s, s_star, t_cap, t_write, dt)
        send(P.SetTargets(joint_to_offsets_ticks(out.q_cmd_rad, cfg.servos), None,
                          joint_rate_to_ticks_s(out.q_rate_rad_s, cfg.servos)))
        core.commanded(t_write)
        core.background(t_write)
        if not math.isfinite(errors[-1]) or errors[-1] > 60.0:
            return math.inf                    # the view is lost
    e = np.array(errors[int(0.5 * fps):])
    return float(np.sqrt(np.mean(e * e)))


def true_model(plant, play: bool):
    """The plant's own timing per servo, as the law's TimingModel."""
    from gimbal_vbac.control.guard import TimingModel
    from gimbal_vbac.control.servo_estimate import JointResponse
    delays = [plant.camera.latency_s + s.dead_time_s for s in plant.servos]
    mean = sum(delays) / 3.0
    return TimingModel.per_joint(mean, [
        JointResponse(s.lag_s, s.natural_hz, s.damping, d - mean,
                      math.radians(s.backlash_deg) if play else 0.0)
        for s, d in zip(plant.servos, delays)])


def _run(job: tuple) -> tuple:
    config, plant_seed, model_name, duration, seed = job
    from gimbal_vbac.config import load_config, replace_in
    from gimbal_vbac.logsetup import setup_logging
    from gimbal_vbac.sim.plant import make_plant
    setup_logging("ERROR")
    cfg = load_config(config)
    if plant_seed is not None:
        cfg = replace_in(cfg, "sim.plant", "random")
        cfg = replace_in(cfg, "sim.plant_seed", int(plant_seed))
    plant = make_plant(cfg)
    model = None if model_name == "shipped" else true_model(plant, model_name == "known+play")
    return plant_seed, model_name, kinematic_loop(cfg, plant, duration, seed, model)


def main(argv: list[str] | None = None) -> int:
    from gimbal_vbac.config import SIM_CONFIG
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plants", type=positive_int, default=12)
    ap.add_argument("--duration", type=positive_float, default=20.0, help="simulated s")
    ap.add_argument("--seed", type=positive_int, default=1, help="base motion and noise seed")
    ap.add_argument("--workers", type=positive_int, default=2)
    ap.add_argument("--config", default=str(SIM_CONFIG))
    args = ap.parse_args(argv)
    load_config_or_exit(args.config)          # one line and exit 2 before any worker starts
    jobs = [(args.config, p, m, args.duration, args.seed)
            for p in range(args.plants) for m in MODELS]
    jobs.append((args.config, None, "shipped", args.duration, args.seed))
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        res = {(p, m): rms for p, m, rms in pool.imap(_run, jobs)}
    print(f"{'plant':>5} | " + " | ".join(f"{m:>10}" for m in MODELS) + "   (deg RMS, handheld)")
    for p in range(args.plants):
        print(f"{p:>5} | " + " | ".join(f"{res[(p, m)]:>10.3f}" for m in MODELS))
    print(f"nominal plant, shipped model: {res[(None, 'shipped')]:.3f} deg RMS; "
          f"{time.perf_counter() - t0:.0f} s wall")
    out = {"plants": args.plants}
    for m in MODELS:
        v = [res[(p, m)] for p in range(args.plants)]
        key = m.replace("+", "_")
        out[f"{key}_median_rms_deg"] = round(float(np.median(v)), 4)
        out[f"{key}_worst_rms_deg"] = round(float(np.max(v)), 4)
    out["nominal_rms_deg"] = round(res[(None, "shipped")], 4)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
