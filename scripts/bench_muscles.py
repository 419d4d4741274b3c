"""Benchmark: musculotendon lengths + moment arms of all muscles of a model over a motion.

``--model gait2392`` (default): the 92 gait2392 muscles over the subject01 walk (211 frames).
``--model rajagopal2016``: Rajagopal2016's 80 muscles (40 with wrap cylinders, the gastrocnemii
over two) at ``--frames`` (default 200) poses drawn uniformly within its coordinates' ranges
(seed 0; no IK motion of it is shipped), written to a temporary ``.mot`` that both sides read.

torchmsk (batched over all frames) against OpenSim 4.6's own per-frame loop in the same run:
``Muscle::getLength`` and ``Muscle::computeMomentArm`` for every muscle and every coordinate the
CSV of ``torchmsk muscles`` reports (all of them). OpenSim runs in this interpreter if it imports
``opensim``, otherwise in the interpreter given by ``--opensim-python`` (a venv with
``pip install opensim==4.6``); without either, only torchmsk is timed and that is said.

    TORCHMSK_DATA=../shared/data python scripts/bench_muscles.py [--model rajagopal2016]
        [--opensim-python /path/to/python] [--threads 2] [--profile ROWS]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

MODELS = {"gait2392": "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim",
          "rajagopal2016": "opensim-models/Models/Rajagopal/Rajagopal2016.osim"}
MOTION = "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot"


def random_poses_motion(model_path: str, frames: int, path: str) -> None:
    """``frames`` poses uniform within the model's coordinate ranges (seed 0), couplers enforced,
    written as an OpenSim ``.mot`` (degrees) at 100 Hz."""
    import torch

    import torchmsk
    model = torchmsk.load_model(model_path)
    g = torch.Generator().manual_seed(0)
    u = torch.rand(frames, model.n_q, generator=g, dtype=torch.float64)
    q = model.enforce_couplers(model.range_lo + (model.range_hi - model.range_lo) * u)
    torchmsk.write_motion(path, model, torch.arange(frames, dtype=torch.float64) / 100.0, q)


def opensim_timing(model_path: str, motion_path: str, max_frames: int) -> dict:
    """Per-frame loop with OpenSim's API (lengths and moment arms about all coordinates)."""
    import math

    import opensim as osim
    osim.Logger.setLevelString("error")
    model = osim.Model(model_path)
    state = model.initSystem()
    sto = osim.Storage(motion_path)
    labels = [sto.getColumnLabels().get(i) for i in range(sto.getColumnLabels().getSize())]
    cs = model.getCoordinateSet()
    coords = [cs.get(i) for i in range(cs.getSize())]
    muscles = model.getMuscles()
    n = min(sto.getSize(), max_frames)
    t0 = time.perf_counter()
    for f in range(n):
        row = sto.getStateVector(f).getData()
        for c in coords:
            v = row.get(labels.index(c.getName()) - 1)
            if sto.isInDegrees() and c.getMotionType() == 1:
                v = math.radians(v)
            c.setValue(state, v, False)
        model.realizePosition(state)
        for i in range(muscles.getSize()):
            m = muscles.get(i)
            m.getLength(state)
            for c in coords:
                m.computeMomentArm(state, c)
    wall = time.perf_counter() - t0
    return {"frames": n, "wall_s": wall, "ms_per_frame": 1000 * wall / n,
            "version": osim.GetVersion()}


def torchmsk_timing(model_path: str, motion_path: str, repeats: int) -> dict:
    import torch

    import torchmsk
    model = torchmsk.load_model(model_path)
    q = torchmsk.motion_coordinates(torchmsk.read_motion(motion_path), model)
    with torch.no_grad():
        model.moment_arms(q)                          # warm-up
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            model.moment_arms(q)
            walls.append(time.perf_counter() - t0)
        lw = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            model.muscle_lengths(q)
            lw.append(time.perf_counter() - t0)
    best = min(walls)
    return {"frames": len(q), "muscles": len(model.muscle_names), "coordinates": model.n_q,
            "wall_s": best, "ms_per_frame": 1000 * best / len(q),
            "lengths_only_ms_per_frame": 1000 * min(lw) / len(q), "threads": torch.get_num_threads(),
            "torch": torch.__version__}


def torchmsk_profile(model_path: str, motion_path: str, rows: int) -> None:
    """Where one lengths + moment arms call spends its time: torch.profiler's op families (self
    CPU time, the autograd backward's families named evaluate_function: ...) and the Python
    functions of torchmsk (cProfile, own time)."""
    import cProfile
    import io
    import pstats

    import torch
    from torch.profiler import profile

    import torchmsk
    model = torchmsk.load_model(model_path)
    q = torchmsk.motion_coordinates(torchmsk.read_motion(motion_path), model)
    with torch.no_grad():
        model.moment_arms(q)
        with profile() as prof:
            model.moment_arms(q)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows))
        pr = cProfile.Profile()
        pr.runcall(model.moment_arms, q)
    out = io.StringIO()
    pstats.Stats(pr, stream=out).sort_stats("tottime").print_stats("torchmsk|built-in|method", rows)
    print(out.getvalue())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--opensim-python", default=None, help="python with opensim==4.6 installed")
    ap.add_argument("--opensim-frames", type=int, default=60,
                    help="frames timed in OpenSim's per-frame loop (its cost per frame is constant)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--model", default="gait2392", choices=list(MODELS))
    ap.add_argument("--frames", type=int, default=200, help="rajagopal2016: poses timed")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--profile", type=int, default=0, metavar="ROWS",
                    help="print torchmsk's profile (op families, Python functions; ROWS rows each) "
                         "instead of timing")
    ap.add_argument("--opensim-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    if args.opensim_only:  # child process in the OpenSim interpreter: paths are already resolved
        print(json.dumps(opensim_timing(os.environ["BENCH_MODEL"], os.environ["BENCH_MOTION"],
                                        args.opensim_frames)))
        return 0
    import tempfile

    import torch

    import torchmsk
    if args.threads:
        torch.set_num_threads(args.threads)
    model_path = str(torchmsk.resolve(MODELS[args.model]))
    if args.model == "gait2392":
        motion_path = str(torchmsk.resolve(MOTION))
    else:
        motion_path = os.path.join(tempfile.mkdtemp(prefix="bench_muscles_"), "poses.mot")
        random_poses_motion(model_path, args.frames, motion_path)
    if args.profile:
        torchmsk_profile(model_path, motion_path, args.profile)
        return 0
    ours = torchmsk_timing(model_path, motion_path, args.repeats)
    theirs = None
    try:
        import opensim  # noqa: F401
        theirs = opensim_timing(model_path, motion_path, args.opensim_frames)
    except ImportError:
        if args.opensim_python:
            env = dict(os.environ, BENCH_MODEL=model_path, BENCH_MOTION=motion_path)
            out = subprocess.run([args.opensim_python, __file__, "--opensim-only",
                                  "--opensim-frames", str(args.opensim_frames)],
                                 env=env, capture_output=True, text=True, check=True)
            theirs = json.loads(out.stdout.strip().splitlines()[-1])
    what = ("subject01 walk" if args.model == "gait2392"
            else "random poses within the coordinate ranges (seed 0)")
    print(f"workload: {args.model}, {ours['muscles']} muscles x {ours['coordinates']} coordinates, "
          f"{what} ({ours['frames']} frames)")
    print(f"torchmsk  lengths + moment arms: {ours['ms_per_frame']:.4f} ms/frame "
          f"(lengths only {ours['lengths_only_ms_per_frame']:.4f}; torch {ours['torch']}, "
          f"{ours['threads']} threads)")
    if theirs is None:
        print("OpenSim: not importable and no --opensim-python given: not measured")
    else:
        print(f"OpenSim {theirs['version'].split('-')[0]} per-frame loop: {theirs['ms_per_frame']:.3f} ms/frame "
              f"({theirs['frames']} frames)")
        print(f"ratio: torchmsk is {theirs['ms_per_frame'] / ours['ms_per_frame']:.0f}x faster per frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
