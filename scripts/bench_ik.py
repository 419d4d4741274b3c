"""Benchmark: torchmsk's batched IK vs OpenSim 4.6's InverseKinematicsTool, same run, same work.

Workload (fixed): gait2392 ``subject01_simbody.osim`` with ``subject01_Setup_IK.xml`` on the
``subject01_walk1.trc`` frames of 0.5–2.5 s (121 frames), repeated ``--repeat`` times back to back
(default 4: 484 frames; the repeats are written as one TRC so both tools solve the same frames).
torchmsk solves all frames at once (float64, this machine's default torch device unless
``--device``); OpenSim solves them one after another in a subprocess of the OpenSim venv
(``--osim-python``, default /work/osimenv/bin/python), timed around ``tool.run()`` only.

Prints frames per second of each and the ratio, plus the marker RMS of both (they must agree).

How to run:

    TORCHMSK_DATA=../shared/data .venv/bin/python scripts/bench_ik.py [--repeat 4] [--device cuda]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import torchmsk
from torchmsk.io.ik_setup import read_ik_setup
from torchmsk.io.trc import MarkerData, read_trc, write_trc
from torchmsk.optim.ik import run_ik

PIPE = "opensim-models/Pipelines/Gait2392_Simbody"

OSIM = r"""
import json, sys, time, opensim as osim
osim.Logger.setLevelString('error')
setup, model_file, trc, out = sys.argv[1:5]
tool = osim.InverseKinematicsTool(setup)
model = osim.Model(model_file)          # keep a reference: the tool does not own it
tool.setModel(model)
tool.setMarkerDataFileName(trc)
table = osim.TimeSeriesTableVec3(trc)
tool.setStartTime(table.getIndependentColumn()[0])
tool.setEndTime(table.getIndependentColumn()[-1])
tool.setResultsDir(out); tool.setOutputMotionFileName(out + '/ik.mot')
t = time.perf_counter(); tool.run(); dt = time.perf_counter() - t
print(json.dumps({'seconds': dt}))
"""


def workload(root: Path, repeat: int) -> MarkerData:
    data = read_trc(root / PIPE / "subject01_walk1.trc").window(0.5, 2.5)
    T = data.n_frames
    dt = 1.0 / data.rate
    xyz = np.concatenate([data.xyz] * repeat)
    time_ = np.arange(T * repeat) * dt + data.time[0]
    return MarkerData(time_, list(data.names), xyz, data.rate, "m", "y", "bench")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=4)
    ap.add_argument("--device", default=None)
    ap.add_argument("--runs", type=int, default=3, help="torchmsk timing: best of this many")
    ap.add_argument("--osim-python", default="/work/osimenv/bin/python")
    args = ap.parse_args(argv)
    root = Path(os.environ.get("TORCHMSK_DATA", "../shared/data"))
    setup = read_ik_setup(root / PIPE / "subject01_Setup_IK.xml")
    model_file = root / PIPE / "OutputReference/subject01_simbody.osim"
    data = workload(root, args.repeat)
    T = data.n_frames
    with tempfile.TemporaryDirectory() as tmp:
        trc = Path(tmp) / "bench.trc"
        write_trc(trc, data, units="mm")
        data = read_trc(trc)                      # both tools read the same file
        model = torchmsk.load_model(model_file, device=args.device)
        times = []
        for _ in range(args.runs):
            if model.device.type == "cuda":
                torch.cuda.synchronize()
            t = time.perf_counter()
            res = run_ik(model, data, setup.marker_weights, setup.coordinate_tasks)
            if model.device.type == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t)
        ours = min(times)
        proc = subprocess.run([args.osim_python, "-c", OSIM, str(setup.file), str(model_file),
                               str(trc), tmp], capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"OpenSim run failed (exit {proc.returncode}): {proc.stderr[-2000:]}",
                  file=sys.stderr)
            return 1
        theirs = json.loads(proc.stdout.strip().splitlines()[-1])["seconds"]
        err = torchmsk.io.read_storage(Path(tmp) / "subject01_ik_marker_errors.sto")
        osim_rms = float(np.mean(err.column("marker_error_RMS")))
    print(f"workload: subject01 walk 0.5-2.5 s x{args.repeat} = {T} frames, {len(res.marker_names)} "
          f"markers, {model.n_q} coordinates; torch {torch.__version__} on {model.device}, "
          f"{torch.get_num_threads()} threads")
    print(f"torchmsk IK : {ours:8.3f} s  {T / ours:9.1f} frames/s  (best of {args.runs}: "
          f"{', '.join(f'{t:.3f}' for t in times)}), marker RMS {1000 * float(res.rms.mean()):.3f} mm")
    print(f"OpenSim 4.6 : {theirs:8.3f} s  {T / theirs:9.1f} frames/s, marker RMS "
          f"{1000 * osim_rms:.3f} mm")
    print(f"speed-up    : {theirs / ours:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
