"""A demonstration run directory built from the gait2392 subject01 walk, for renders and
benchmarks until the converter writes real ones (contract: ``torchmsk/render/rundir.py``).

What it writes into OUT (default ``outputs/demo_subject01``):

- ``motion_original.mot``: OpenSim's IK of subject01 walk 1, 0.5-2.5 s (the span OpenSim's static
  optimisation reference covers);
- ``motion_converted.mot``: a *perturbed copy*, not a conversion: the right knee bent up to 20
  degrees more in swing, the right hip flexed 6 degrees more, the pelvis 2 cm lower, and the whole
  motion 10 % slower (a stand-in for a limp);
- ``activations.sto`` / ``activations_original.sto``: OpenSim 4.6's static-optimisation
  activations of the walk (``reference/opensim-4.6/.../SO``), on the converted clock for the first;
- ``ground.json`` / ``ground_original.json``: the measured GRFs (``subject01_walk1_grf.mot``) at
  their centres of pressure, contacts = the foot markers (heel, toes) within 3 cm of their lowest
  height while that foot carries > 20 N, support polygon = their convex hull, ZMP = the centre of
  pressure of the total vertical force;
- ``run.json``: model, effect ``{"name": "demo-perturbation"}``, standard gravity.

Run:

    TORCHMSK_DATA=/work/shared/data .venv/bin/python scripts/make_demo_run.py [OUT]
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

import torchmsk
from torchmsk.data import data_root
from torchmsk.io.storage import read_storage, write_storage
from torchmsk.io.rundir import GroundFrame, write_ground_json, write_run_json

MODEL = "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim"
MOTION = "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot"
GRF = "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_grf.mot"
SO = "reference/opensim-4.6/gait2392-subject01-walk1/SO/subject01_walk1_StaticOptimization_activation.sto"
START, END, SLOW = 0.5, 2.5, 1.1
FEET = {"r": ("ground_force_", ["R.Heel", "R.Toe.Lat", "R.Toe.Med", "R.Toe.Tip"]),
        "l": ("1_ground_force_", ["L.Heel", "L.Toe.Lat", "L.Toe.Med", "L.Toe.Tip"])}


def perturb(model, time: np.ndarray, q: torch.Tensor) -> torch.Tensor:
    """The demo's 'converted' motion: more right-knee flexion in swing, hip flexion, lower pelvis."""
    q = q.clone()
    i = model.coordinate_index
    knee = q[:, i["knee_angle_r"]]
    swing = torch.clamp((-knee - 0.35) / 0.6, 0.0, 1.0)          # 0 in stance, 1 at peak swing
    q[:, i["knee_angle_r"]] = knee - np.deg2rad(20.0) * swing
    q[:, i["hip_flexion_r"]] += np.deg2rad(6.0)
    q[:, i["pelvis_ty"]] -= 0.02
    return model.enforce_couplers(q)


def convex_hull_xz(points: np.ndarray) -> np.ndarray:
    """Convex hull of points ``(K, 3)`` seen from above (x-z), counter-clockwise (monotone chain)."""
    if len(points) < 3:
        return points
    order = np.lexsort((points[:, 2], points[:, 0]))
    pts = points[order]

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[2] - o[2]) - (a[2] - o[2]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def ground_frames(model, q: torch.Tensor, grf, times: np.ndarray, q_measured: torch.Tensor | None = None
                  ) -> list[GroundFrame]:
    """Contacts, support polygon, GRFs and ZMP per frame of ``q``. For a perturbed ``q`` the
    measured centres of pressure (recorded with ``q_measured``) move with their foot (calcn)."""
    with torch.no_grad():
        markers = model.markers(q).numpy()                               # (T, n_markers, 3)
        shift = {side: np.zeros((len(times), 3)) for side in FEET}
        if q_measured is not None:
            p, p0 = model.body_poses(q)[1].numpy(), model.body_poses(q_measured)[1].numpy()
            for side in FEET:
                b = model.body_index[f"calcn_{side}"]
                shift[side] = (p[:, b] - p0[:, b]) * [1.0, 0.0, 1.0]
    rows = np.abs(grf.time[None] - times[:, None]).argmin(1)
    frames = []
    for t in range(len(times)):
        contacts, points, forces = [], [], []
        for side, (prefix, names) in FEET.items():
            force = np.array([grf.column(prefix + "v" + a)[rows[t]] for a in "xyz"])
            cop = np.array([grf.column(prefix + "p" + a)[rows[t]] for a in "xyz"]) + shift[side][t]
            if force[1] <= 20.0:
                continue
            points.append(cop)
            forces.append(force)
            for name in names:
                k = model.marker_names.index(name)
                if markers[t, k, 1] < markers[:, k, 1].min() + 0.03:
                    contacts.append(markers[t, k] * [1.0, 0.0, 1.0])
        contacts = np.array(contacts).reshape(-1, 3)
        zmp = None
        if forces:
            fy = np.array([f[1] for f in forces])
            zmp = (np.array(points) * fy[:, None]).sum(0) / fy.sum()
            zmp[1] = 0.0
        frames.append(GroundFrame(contacts=contacts, polygon=convex_hull_xz(contacts), zmp=zmp,
                                  grf_points=np.array(points).reshape(-1, 3),
                                  grf_forces=np.array(forces).reshape(-1, 3)))
    return frames


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    model = torchmsk.load_model(MODEL)
    motion = torchmsk.read_motion(MOTION).window(START, END)
    q = torchmsk.motion_coordinates(motion, model)
    time = motion.time
    slow_time = time[0] + (time - time[0]) * SLOW
    torchmsk.write_motion(out / "motion_original.mot", model, time, q)
    torchmsk.write_motion(out / "motion_converted.mot", model, slow_time, perturb(model, time, q))
    root = data_root()
    if root is None:
        sys.exit("set TORCHMSK_DATA to the shared data root (its sibling reference/ holds OpenSim's SO)")
    so = read_storage(root.parent / SO)
    cols = [j for j, n in enumerate(so.labels) if n in model.muscle_names]
    acts = np.clip(so.data[:, cols], 0.0, 1.0)
    labels = [so.labels[j] for j in cols]
    write_storage(out / "activations_original.sto", so.time, labels, acts, name="activations")
    write_storage(out / "activations.sto", time[0] + (so.time - time[0]) * SLOW, labels, acts,
                  name="activations")
    grf = read_storage(torchmsk.resolve(GRF))
    write_ground_json(out / "ground_original.json", time, ground_frames(model, q, grf, time))
    write_ground_json(out / "ground.json", slow_time,
                      ground_frames(model, perturb(model, time, q), grf, time, q_measured=q))
    write_run_json(out, MODEL, effect={"name": "demo-perturbation",
                                       "note": "perturbed copy of the IK motion, not a conversion"},
                   gravity=model.spec.gravity, title="subject01 walk (demo perturbation)",
                   labels={"original": "original (IK)", "converted": "perturbed"})
    print(f"wrote demo run directory {out}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("outputs/demo_subject01"))
