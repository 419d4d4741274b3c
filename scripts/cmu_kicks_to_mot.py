"""The two CMU soccer kicks (Poser-skeleton BVH) onto gait2392, as OpenSim ``.mot`` files.

What: for ``cmu-mocap/cmu_10_01_soccer_kick_poserskel.bvh`` and ``cmu_11_01_...``, reads the BVH,
maps its joint centres onto gait2392 with ``configs/bvh_maps/cmu_poser_to_gait2392.yaml`` (units
checked against the model's thigh and shank: the files are in cm), runs torchmsk's batched IK with
the model's joint ranges as bounds, and writes ``OUT/cmu_10_01_soccer_kick.mot`` and
``OUT/cmu_11_01_soccer_kick.mot`` (degrees, model coordinate order) — inputs for the converter's
fatigue and spring runs (``torchmsk convert``, ``so``, ``id``).

It prints the plausibility numbers (frame 0, CMU's rest pose, left out) documented in the report: duration, the kicking leg (the one
whose toes reach the higher speed), its peak hip flexion (deg), its peak toe and heel (calcn)
speeds (m/s, central differences of the model points), and the marker-fit RMS (mm). Published
instep kicks reach foot speeds of roughly 15–25 m/s in adults at ball contact and hip flexion of
roughly 50–90 deg in the follow-through; recreational CMU kicks are slower.

How to run (needs TORCHMSK_DATA, e.g. ../shared/data):

    TORCHMSK_DATA=../shared/data .venv/bin/python scripts/cmu_kicks_to_mot.py [--out outputs/kicks] [--stride 1]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

import torchmsk
from torchmsk.io.bvh import read_bvh, read_bvh_map
from torchmsk.optim.ik import run_bvh_ik

KICKS = ["cmu_10_01_soccer_kick_poserskel", "cmu_11_01_soccer_kick_poserskel"]
MODEL = "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim"


def speeds(model, q: torch.Tensor, dt: float, body: str) -> np.ndarray:
    """Speed (m/s) of a body's origin, central differences (one-sided at the ends)."""
    with torch.no_grad():
        _, p = model.body_poses(q)
    x = p[:, model.body_index[body]].cpu().numpy()
    return np.linalg.norm(np.gradient(x, dt, axis=0), axis=-1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="outputs/kicks")
    ap.add_argument("--stride", type=int, default=1, help="use every n-th BVH frame")
    ap.add_argument("--model", default=MODEL)
    ap.add_argument("--map", default="cmu_poser_to_gait2392")
    args = ap.parse_args(argv)
    model = torchmsk.load_model(args.model)
    bvh_map = read_bvh_map(args.map)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in KICKS:
        bvh = read_bvh(f"cmu-mocap/{name}.bvh")
        if args.stride > 1:
            bvh.motion = bvh.motion[::args.stride]
            bvh.frame_time *= args.stride
        t0 = time.perf_counter()
        res = run_bvh_ik(model, bvh, bvh_map)
        elapsed = time.perf_counter() - t0
        dest = out / f"{name.replace('_poserskel', '')}.mot"
        torchmsk.write_motion(dest, model, res.time, res.q, in_degrees=True, name=name)
        dt = bvh.frame_time
        # CMU's BVH conversions open with a rest (T) pose: leave frame 0 out of the peaks
        live = slice(1, None)
        toe = {s: speeds(model, res.q[live], dt, f"toes_{s}") for s in "rl"}
        side = max(toe, key=lambda s: toe[s].max())
        heel = speeds(model, res.q[live], dt, f"calcn_{side}")
        hip = np.rad2deg(res.q[live, model.coordinate_index[f"hip_flexion_{side}"]].cpu().numpy())
        knee = np.rad2deg(res.q[live, model.coordinate_index[f"knee_angle_{side}"]].cpu().numpy())
        t = res.time[live]
        print(f"{name}: {bvh.n_frames} frames, {bvh.n_frames * dt:.2f} s -> {dest}  "
              f"(IK {elapsed:.1f} s, marker RMS {1000 * float(res.rms.mean()):.1f} mm, "
              f"max {1000 * float(res.max.max()):.0f} mm)")
        print(f"  kicking leg: {'right' if side == 'r' else 'left'}; peak hip flexion "
              f"{hip.max():.1f} deg at t={t[hip.argmax()]:.2f} s; knee flexion up to "
              f"{-knee.min():.1f} deg; peak toe speed {toe[side].max():.2f} m/s at "
              f"t={t[toe[side].argmax()]:.2f} s; peak heel speed {heel.max():.2f} m/s; "
              f"other leg's toe peak {toe['l' if side == 'r' else 'r'].max():.2f} m/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
