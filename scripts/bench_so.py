"""Benchmark: static optimisation of the gait2392 subject01 walk (OpenSim's formulation: 92
muscles, 6 weak pelvis residuals, 17 coordinate reserves; measured GRFs, 6 Hz filter, 0.5-2.5 s).

torchmsk's batched dual semismooth Newton over all 121 frames (ms per frame, the whole tool:
filtering, inverse dynamics, moment arms, muscle factors, solve) against OpenSim 4.6's
AnalyzeTool + StaticOptimization on the same inputs in the same run, and the feasibility QP's
throughput at batch 10 000 (see scripts/bench_qp.py for the QP against scipy).

    TORCHMSK_DATA=../shared/data python scripts/bench_so.py [--opensim-python PY] [--threads N]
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


def opensim_so(model: str, motion: str, loads: str, setup: str, residuals: str, reserves: str) -> dict:
    import opensim as osim
    osim.Logger.setLevelString("error")
    out = tempfile.mkdtemp()
    tool = benchlib.configure_analyze_tool(
        osim.AnalyzeTool(setup, False), name="walk", model=model, force_sets=[residuals, reserves],
        external_loads=loads, coordinates=motion, lowpass=6.0, t0=0.5, t1=2.5, out=out)
    so = osim.StaticOptimization.safeDownCast(tool.getAnalysisSet().get("StaticOptimization"))
    so.setStartTime(0.5)
    so.setEndTime(2.5)
    so.setStepInterval(1)
    setup_used = os.path.join(out, "setup.xml")
    tool.printToXML(setup_used)
    tool2 = osim.AnalyzeTool(setup_used)
    t0 = time.perf_counter()
    assert tool2.run()
    wall = time.perf_counter() - t0
    frames = osim.TimeSeriesTable(os.path.join(out, "walk_StaticOptimization_activation.sto")).getNumRows()
    return {"frames": frames, "ms_per_frame": 1000 * wall / frames, "version": osim.GetVersion()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    benchlib.add_peer_args(ap)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()
    if benchlib.child_main(sys.modules[__name__], args):
        return 0
    import torch

    import torchmsk
    from torchmsk.dynamics.actuators import read_actuators
    from torchmsk.dynamics.tool import prepare_motion, run_inverse_dynamics
    from torchmsk.io.external_loads import read_external_loads
    from torchmsk.optim.qp import solve_box_lsq
    from torchmsk.optim.static_opt import static_optimization
    if args.threads:
        torch.set_num_threads(args.threads)
    ref = os.path.join(os.path.dirname(os.environ.get("TORCHMSK_DATA", "../shared/data")) or ".",
                       "reference/opensim-4.6/gait2392-subject01-walk1/SO/reserves_coordinate_actuators.xml")
    paths = {k: str(torchmsk.resolve(PIPE + v)) for k, v in dict(
        model="OutputReference/subject01_simbody.osim", motion="subject01_walk1_ik.mot",
        loads="subject01_walk1_grf.xml", setup="setup_static_optimization.xml",
        residuals="gait2392_SO_weak_Residual_Actuators.xml").items()}
    paths["reserves"] = os.path.abspath(ref)
    model = torchmsk.load_model(paths["model"])
    motion = torchmsk.read_motion(paths["motion"])
    loads = read_external_loads(paths["loads"])
    actuators = read_actuators(paths["residuals"]) + read_actuators(paths["reserves"])

    def tool():
        p = prepare_motion(model, motion, lowpass_hz=6.0, time_range=(0.5, 2.5))
        idr = run_inverse_dynamics(model, p, external_loads=loads)
        return static_optimization(model, p, idr.tau, actuators=actuators)
    with torch.no_grad():
        so = tool()
        T = len(so.time)
        wall = benchlib.best_of(tool, args.repeats)
        # QP throughput: 10 000 frames of realistic problems (the walk's moment arms and bounds, tiled)
        from torchmsk.muscle.hill import HillMuscles
        p = prepare_motion(model, motion, lowpass_hz=6.0, time_range=(0.5, 2.5))
        l, r = model.moment_arms(p.q)
        h = HillMuscles(model.spec.muscles)
        f_min, f_max = h.bounds(l, -(r @ p.qd[..., None])[..., 0])
        idr = run_inverse_dynamics(model, p, external_loads=loads)
        act = [i for i in range(6, model.n_q)]
        reps = -(-10000 // T)
        A = r[..., act].transpose(-1, -2).repeat(reps, 1, 1)[:10000]
        tau = idr.tau[:, act].repeat(reps, 1)[:10000] * 1.3          # some frames infeasible
        lo, hi = f_min.repeat(reps, 1)[:10000], f_max.repeat(reps, 1)[:10000]
        t0 = time.perf_counter()
        solve_box_lsq(A, tau, lo, hi, on_fail="ignore")
        qp = time.perf_counter() - t0
    peer = benchlib.run_peer(__file__, args, "opensim_so", **paths)
    print(f"workload: gait2392 subject01 walk, {T} frames, 92 muscles + 23 residual/reserve actuators "
          f"(torch {torch.__version__}, {torch.get_num_threads()} threads)")
    print(f"torchmsk static optimisation (whole tool): {1000 * wall / T:.3f} ms/frame")
    print(f"feasibility QP, batch 10000 ({len(act)} coordinates x 92 muscles, cold start): {10000 / qp:.0f} frames/s")
    if peer is None:
        print("OpenSim: not importable and no --opensim-python: not measured")
    else:
        print(f"OpenSim {peer['version'].split('-')[0]} AnalyzeTool+StaticOptimization: "
              f"{peer['ms_per_frame']:.2f} ms/frame ({peer['frames']} frames)")
        print(f"ratio: torchmsk is {peer['ms_per_frame'] / (1000 * wall / T):.0f}x faster per frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
