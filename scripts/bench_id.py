"""Benchmark: inverse dynamics of the gait2392 subject01 walk (measured GRFs, 6 Hz filter).

torchmsk's batched recursive Newton–Euler (ms per frame over the trial's 121 frames, data
preparation excluded and included) against OpenSim 4.6's InverseDynamicsTool on the same trial in
the same run (tool.run(), which reads, filters and solves), and how torchmsk's cost grows with the
number of frames (T = 100 ... 10 000 frames of the walk's states, tiled).

    TORCHMSK_DATA=../shared/data python scripts/bench_id.py [--opensim-python PY]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))
import benchlib  # noqa: E402

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"


def opensim_id(model: str, motion: str, loads: str, setup: str, repeats: int = 3) -> dict:
    import opensim as osim
    osim.Logger.setLevelString("error")
    walls, solves = [], []
    out = tempfile.mkdtemp()
    osim.Logger.setLevelString("info")
    for _ in range(repeats):
        tool = osim.InverseDynamicsTool(setup)
        m = osim.Model(model)           # keep a reference: the tool does not own it
        tool.setModel(m)
        tool.setCoordinatesFileName(motion)
        tool.setExternalLoadsFileName(loads)
        tool.setLowpassCutoffFrequency(6.0)
        tool.setStartTime(0.5)
        tool.setEndTime(2.5)
        tool.setResultsDir(out)
        tool.setOutputGenForceFileName("id.sto")
        ex = osim.ArrayStr()
        ex.append("muscles")
        tool.setExcludedForces(ex)
        log = os.path.join(out, "log.txt")
        osim.Logger.removeFileSink()        # the default opensim.log sink blocks a new one
        osim.Logger.addFileSink(log)
        t0 = time.perf_counter()
        try:
            assert tool.run()
        finally:
            walls.append(time.perf_counter() - t0)
            osim.Logger.removeFileSink()
        # the tool's own timer around its per-frame solve loop
        import re
        hit = re.search(r"(\d+) time frames in (\d+) millisecond", open(log).read())
        solves.append(int(hit.group(2)) / 1000.0 if hit else float("nan"))
        os.remove(log)
    frames = osim.TimeSeriesTable(os.path.join(out, "id.sto")).getNumRows()
    return {"frames": frames, "ms_per_frame": 1000 * min(walls) / frames,
            "solve_ms_per_frame": 1000 * min(solves) / frames, "version": osim.GetVersion()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    benchlib.add_peer_args(ap)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    if benchlib.child_main(sys.modules[__name__], args):
        return 0
    import torch

    import torchmsk
    from torchmsk.dynamics.loads import measured_body_loads
    from torchmsk.dynamics.rnea import inverse_dynamics
    from torchmsk.dynamics.tool import prepare_motion, run_inverse_dynamics
    from torchmsk.io.external_loads import read_external_loads
    paths = {k: str(torchmsk.resolve(PIPE + v)) for k, v in
             dict(model="OutputReference/subject01_simbody.osim", motion="subject01_walk1_ik.mot",
                  loads="subject01_walk1_grf.xml", setup="subject01_Setup_InverseDynamics.xml").items()}
    model = torchmsk.load_model(paths["model"])
    motion = torchmsk.read_motion(paths["motion"])
    loads = read_external_loads(paths["loads"])

    def full():
        p = prepare_motion(model, motion, lowpass_hz=6.0, time_range=(0.5, 2.5))
        return run_inverse_dynamics(model, p, external_loads=loads)
    with torch.no_grad():
        prepared = prepare_motion(model, motion, lowpass_hz=6.0, time_range=(0.5, 2.5))
        kin = model.kinematics(prepared.q)
        bl = measured_body_loads(model, loads, prepared.time, kin)
        T = len(prepared.time)
        solve = benchlib.best_of(lambda: inverse_dynamics(model, prepared.q, prepared.qd, prepared.qdd,
                                                           loads=bl), args.repeats)
        whole = benchlib.best_of(full, args.repeats)
        scaling = []
        for n in (100, 1000, 10000):
            reps = -(-n // T)
            q, qd, qdd = (x.repeat(reps, 1)[:n] for x in (prepared.q, prepared.qd, prepared.qdd))
            s = benchlib.best_of(lambda: inverse_dynamics(model, q, qd, qdd), max(1, args.repeats // 2))
            scaling.append((n, s))
    peer = benchlib.run_peer(__file__, args, "opensim_id", **paths)
    print(f"workload: gait2392 subject01 walk, 23 coordinates, {T} frames, measured GRFs, 6 Hz filter "
          f"(torch {torch.__version__}, {torch.get_num_threads()} threads)")
    print(f"torchmsk RNEA solve:            {1000 * solve / T:.4f} ms/frame")
    print(f"torchmsk whole tool (read loads excluded; filter, splines, loads, RNEA): {1000 * whole / T:.4f} ms/frame")
    for n, s in scaling:
        print(f"  T = {n:6d}: {1000 * s:8.2f} ms total, {1000 * s / n:.4f} ms/frame")
    if peer is None:
        print("OpenSim: not importable and no --opensim-python: not measured")
    else:
        print(f"OpenSim {peer['version'].split('-')[0]} InverseDynamicsTool.run(): {peer['ms_per_frame']:.3f} ms/frame, "
              f"its solve loop (its own log) {peer['solve_ms_per_frame']:.3f} ms/frame ({peer['frames']} frames)")
        print(f"ratio, whole tool vs whole tool: {peer['ms_per_frame'] / (1000 * whole / T):.0f}x; "
              f"solve vs solve: {peer['solve_ms_per_frame'] / (1000 * solve / T):.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
