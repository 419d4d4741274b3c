"""The loss's parts on the captured motion of every shared trial, each on its own body (README,
"Calibrated on real motion").

:class:`torchmsk.PhysiologicalLoss` at its defaults (the model's curve family, rigid tendons, no
passive force; ground level and belt speed estimated per window) on 60-frame windows (60 fps,
stride 30) of each trial's captured coordinates, low-pass filtered as its ``configs/motion`` entry
filters it (walks 6 Hz, the run, the hop and the kicks 12 Hz):

- subject01 walk — ``subject01_walk1_ik.mot`` on its scaled model ``subject01_simbody.osim``;
- Rajagopal walk — OpenSim 4.6's IK of its markers (``tests/data/ik/rajagopal_walk_ik_osim46.csv``)
  on ``model=rajagopal2016_walk``'s body: Rajagopal2016 scaled by the pipeline's ScaleSet with its
  placed markers;
- Hamner run — the shipped IK (``ResultsIK/subject02_running_ik.mot``) on the *generic*
  Hamner2010 model (the subject's registered model is not shipped);
- the CMU clips — their BVH through their BVH maps (``configs/bvh_maps``, the convert pipeline's
  IK, :func:`torchmsk.pipeline.problem.load_motion`) on gait2392 scaled to subject01 (the convert
  default body; the CMU subjects' own bodies are not shipped).

Next to them, what OpenSim 4.6's static optimisation needed on the same trial where the repository
holds its run (``tests/data/opensim``): the frames its muscles could not solve, and the mean |force|
of its costly coordinate reserves.

Run:  TORCHMSK_DATA=../shared/data .venv/bin/python scripts/score_shared_trials.py [--threads 2]
      [--out table.md]
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import torch

import torchmsk
from torchmsk.io.motion import Motion
from torchmsk.metrics.plausibility import model_metrics

ROOT = Path(__file__).resolve().parents[1]
REF = ROOT / "tests" / "data"
FPS, WINDOW, STRIDE = 60.0, 60, 30
GAIT = "opensim-models/Pipelines/Gait2392_Simbody/"
RAJ = "opensim-models/Pipelines/Rajagopal/"


def _mot(model, path: str, lowpass: float) -> torch.Tensor:
    motion = torchmsk.read_motion(torchmsk.resolve(path))
    return torchmsk.motion_coordinates(torchmsk.lowpass_motion(torchmsk.resample_motion(motion, FPS), lowpass), model)


def subject01_walk():
    model = torchmsk.load_model(torchmsk.resolve(GAIT + "OutputReference/subject01_simbody.osim"))
    return model, _mot(model, GAIT + "subject01_walk1_ik.mot", 6.0)


def rajagopal_walk():
    from torchmsk.io.ik_setup import read_marker_set, read_scale_set
    from torchmsk.optim.scale import scale_model
    gen = torchmsk.load_model(torchmsk.resolve("opensim-models/Models/Rajagopal/Rajagopal2016.osim"))
    markers = read_marker_set(torchmsk.resolve(RAJ + "Scale/subject_scaled_walk_markerset.xml"), gen.body_names)
    model = scale_model(gen, read_scale_set(torchmsk.resolve(RAJ + "Scale/scaleSet_applied_walk.xml")),
                        markers=markers)
    with open(REF / "ik" / "rajagopal_walk_ik_osim46.csv") as f:
        rows = list(csv.reader(f))
    labels, ik = rows[0], np.array(rows[1:], dtype=float)
    n = sum(not label.startswith("marker_error") for label in labels)
    motion = Motion(ik[:, 0], labels[1:n], ik[:, 1:n], True, name="walk", file="rajagopal_walk_ik_osim46.csv")
    q = torchmsk.motion_coordinates(torchmsk.lowpass_motion(torchmsk.resample_motion(motion, FPS), 6.0), model)
    return model, q


def hamner_run():
    model = torchmsk.load_model(torchmsk.resolve("opensim-models/Models/Hamner/FullBodyModel_Hamner2010_v2_0.osim"))
    return model, _mot(model, "opensim-models/Pipelines/Hamner/outputReference/ResultsIK/subject02_running_ik.mot",
                       12.0)


def cmu(clip: str, bvh_map: str, lowpass: float):
    def load():
        from torchmsk.pipeline.config import parse_config
        from torchmsk.pipeline.problem import load_motion
        model = torchmsk.load_model(torchmsk.resolve(GAIT + "OutputReference/subject01_simbody.osim"))
        cfg = parse_config({"motion": {"file": None, "bvh": str(torchmsk.resolve(f"cmu-mocap/{clip}.bvh")),
                                       "map": str(ROOT / "configs" / "bvh_maps" / f"{bvh_map}.yaml"),
                                       "start": None, "end": None, "fps": FPS, "lowpass": lowpass,
                                       "kind": None}}).motion        # the other keys: the shipped defaults
        return model, load_motion(model, cfg)[1]
    return load


def opensim_so(trial: str) -> str:
    """What OpenSim 4.6's SO needed on the trial, from the reference run in tests/data/opensim."""
    if trial == "subject01 walk":
        d = json.loads((REF / "opensim" / "so_weak_residuals_walk1.json").read_text())
        t0, t1 = d["time_range"]
        return (f"muscles alone on {d['frames'] - len(d['failed_frame_times'])} of {d['frames']} frames "
                f"({t0:g}-{t1:g} s; pelvis residuals only)")
    if trial == "Rajagopal walk":
        d = json.loads((REF / "opensim" / "rajagopal_walk_id_so.json").read_text())
        reserves = {k: v for k, v in d["so_actuator_mean_abs_force"].items() if k.startswith("reserve_")}
        legs = max(v for k, v in reserves.items() if not k.startswith(("reserve_lumbar", "reserve_arm",
                                                                       "reserve_elbow", "reserve_pro")))
        t0, t1 = d["so_time_range"]
        return (f"{d['so_frames'] - len(d['so_failed_frame_times'])} of {d['so_frames']} frames solved "
                f"({t0:g}-{t1:g} s); leg reserves mean abs at most {legs:.3f} N·m")
    return "no OpenSim run"


TRIALS = {  # name: (loader, body as the table names it)
    "subject01 walk": (subject01_walk, "gait2392 scaled to subject01"),
    "Rajagopal walk": (rajagopal_walk, "Rajagopal2016 scaled (model=rajagopal2016_walk)"),
    "Hamner run": (hamner_run, "Hamner2010, generic (not the runner's)"),
    "CMU 10_01 kick": (cmu("cmu_10_01_soccer_kick_poserskel", "cmu_poser_to_gait2392", 12.0),
                       "gait2392 scaled to subject01 (not the CMU subject's)"),
    "CMU 11_01 kick": (cmu("cmu_11_01_soccer_kick_poserskel", "cmu_poser_to_gait2392", 12.0),
                       "gait2392 scaled to subject01 (not the CMU subject's)"),
    "CMU 131_01 walk": (cmu("cmu_131_01_start_walk_stop", "cmu_cgspeed_to_gait2392", 6.0),
                        "gait2392 scaled to subject01 (not the CMU subject's)"),
    "CMU 131_02 walk": (cmu("cmu_131_02_start_walk_stop", "cmu_cgspeed_to_gait2392", 6.0),
                        "gait2392 scaled to subject01 (not the CMU subject's)"),
    "CMU 131_03 hop": (cmu("cmu_131_03_start_hop_stop", "cmu_cgspeed_to_gait2392", 12.0),
                       "gait2392 scaled to subject01 (not the CMU subject's)"),
}

COLUMNS = ("trial", "body", "windows", "τ_ext RMS N·m", "median window's", "infeasible frames", "balance RMS N·m", "pull RMS N·m",
           "limits RMS °", "skate RMS m/s", "penetration RMS mm", "effort (mean a²)", "OpenSim SO on the trial")


def score_trial(name: str) -> dict:
    load, body = TRIALS[name]
    model, q = load()
    loss = torchmsk.PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto")
    batch = torchmsk.windows(q.to(model.dtype), WINDOW, stride=STRIDE)
    with torch.no_grad():
        _, parts = loss(batch, fps=FPS, return_parts=True)
    m = model_metrics(parts, loss.mass)

    def rms(part):                                      # over windows and frames
        return float(part.mean().sqrt())
    return {"trial": name, "body": body, "windows": f"{len(batch)} × {WINDOW}",
            "τ_ext RMS N·m": f"{rms(parts.tau_ext) * loss.mass:.3g}",
            "median window's": f"{float(parts.tau_ext.mean(-1).sqrt().median()) * loss.mass:.3g}",
            "infeasible frames": f"{100 * float(m['infeasible_share'].mean()):.0f} %",
            "balance RMS N·m": f"{rms(parts.balance) * loss.mass:.3g}",
            "pull RMS N·m": f"{rms(parts.pull) * loss.mass:.3g}",
            "limits RMS °": f"{np.degrees(rms(parts.limits)):.2g}",
            "skate RMS m/s": f"{rms(parts.skate):.2g}",
            "penetration RMS mm": f"{1000 * rms(parts.penetration):.2g}",
            "effort (mean a²)": f"{float(parts.effort.mean()):.3f}",
            "OpenSim SO on the trial": opensim_so(name)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--trials", nargs="*", default=list(TRIALS), choices=list(TRIALS), metavar="TRIAL")
    ap.add_argument("--out", default=None, help="also write the markdown table to this file")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for name in args.trials:
        row = score_trial(name)
        lines.append("| " + " | ".join(row[c] for c in COLUMNS) + " |")
        print(lines[-1], flush=True)
    table = "\n".join(lines) + "\n"
    print("\n" + table)
    if args.out:
        Path(args.out).write_text(table)


if __name__ == "__main__":
    main()
