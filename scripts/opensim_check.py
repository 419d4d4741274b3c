"""Independent check of a converted motion with OpenSim 4.6: does OpenSim agree it is feasible?

For a run directory of ``torchmsk convert``:

1. OpenSim reads the converted motion (``opensim.Storage``) and its ground reactions
   (``grf.xml`` → ``grf.mot``, as ``ExternalLoads``);
2. OpenSim 4.6's own StaticOptimization (AnalyzeTool; the model's muscles, activation exponent 2,
   muscle physiology on) runs on the converted motion with those ground reactions, with the
   pipeline's weak pelvis residuals (``gait2392_SO_weak_Residual_Actuators.xml``, optimal force 1)
   and a reserve actuator on every other coordinate (optimal force ``--reserve-optimal-force``,
   default 0.1 N·m, so that 1 N·m of reserve costs SO as much as 100 fully active muscles and
   reserves appear only where the muscles cannot do it; controls up to ±1000 N·m) — what a
   motion needs beyond its muscles shows up in them;
3. for a run of the subject01 walk, the same for a baseline: the captured walk (IK, 6 Hz low-pass
   as the ID setup) with the force plates' measured ground reactions, over the same time window,
   for the same (injured) body — what the motion needed before the conversion;
4. torchmsk's ``id`` replays the converted motion with the run's ground reactions and compares with
   the run's own ``torques.sto``;
5. OpenSim 4.6's own InverseDynamicsTool replays the converted motion with the run's ``grf.xml``
   (no filter, muscles excluded): its joint torques against ``torques.sto`` and its pelvis
   residuals (the six pelvis generalized forces: ~0 when the written ground reactions explain
   the motion);
6. whether a floor can give the written ground reactions (``grf.mot`` against each foot's
   contact points in ``ground.json``, :func:`torchmsk.metrics.grf_realizability`): per foot the
   largest and RMS free moment about a horizontal axis over its loaded frames (> 20 N), its
   point's distance outside the foot, its least normal force.

Steps 5 and 6 alone (no static optimisation): ``--id-only``.

Reported (RMS over the frames 0.1 s inside each end, where OpenSim's splines of the coordinates
are not end-affected): pelvis residual forces (N) and moments (N·m), coordinate reserves (N·m),
the largest reserve; and the ID replay's difference (% of each coordinate's peak torque, for
coordinates whose peak exceeds 5 N·m or N; absolute for the others, e.g. the pelvis residuals
that a feasible motion leaves near zero).
Written to ``RUN_DIR/opensim_check.json``.

Run:  TORCHMSK_DATA=../shared/data .venv/bin/python scripts/opensim_check.py --run RUN_DIR
      --opensim-python /path/to/venv-with-opensim/bin/python
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import benchlib  # noqa: E402

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"


def opensim_static_optimization(model: str, coordinates: str, external_loads: str, residuals: str,
                                lowpass: float, t0: float, t1: float, out: str,
                                strength: dict | None = None, gravity: list | None = None,
                                reserve_optimal_force: float = 0.1) -> dict:
    """OpenSim side (runs in a Python with ``opensim``): Storage load, then AnalyzeTool +
    StaticOptimization with weak pelvis residuals and coordinate reserves; per-actuator RMS.
    ``strength``: muscle -> factor on its max isometric force (an injury); ``gravity``: (3,)."""
    import opensim as osim
    osim.Logger.setLevelString("warn")
    storage = osim.Storage(coordinates)
    labels = [storage.getColumnLabels().get(i) for i in range(storage.getColumnLabels().getSize())]
    os.makedirs(out, exist_ok=True)
    m = osim.Model(model)
    if strength or gravity:          # the effect's body and world, as a model file of its own
        muscles = m.getMuscles()
        for name, factor in (strength or {}).items():
            mus = muscles.get(name)
            mus.setMaxIsometricForce(mus.getMaxIsometricForce() * factor)
        if gravity:
            m.setGravity(osim.Vec3(*gravity))
        model = os.path.join(out, "model_with_effect.osim")
        m.printToXML(model)
        m = osim.Model(model)
    fs = osim.ForceSet()
    cs = m.getCoordinateSet()
    state = m.initSystem()
    for i in range(cs.getSize()):
        c = cs.get(i)
        if c.getName().startswith("pelvis_") or c.getLocked(state):
            continue
        a = osim.CoordinateActuator(c.getName())
        a.setName("reserve_" + c.getName())
        a.setOptimalForce(reserve_optimal_force)
        a.setMinControl(-1000.0 / reserve_optimal_force)
        a.setMaxControl(1000.0 / reserve_optimal_force)
        fs.cloneAndAppend(a)
    reserves = os.path.join(out, "reserves.xml")
    fs.printToXML(reserves)
    tool = benchlib.configure_analyze_tool(
        osim.AnalyzeTool(), name="check", model=model, force_sets=[residuals, reserves],
        external_loads=external_loads, coordinates=coordinates, lowpass=lowpass, t0=t0, t1=t1, out=out)
    so = osim.StaticOptimization()
    so.setStartTime(t0)
    so.setEndTime(t1)
    so.setUseMusclePhysiology(True)
    so.setActivationExponent(2)
    tool.getAnalysisSet().cloneAndAppend(so)
    setup = os.path.join(out, "setup.xml")
    tool.printToXML(setup)
    ok = osim.AnalyzeTool(setup).run()
    table = osim.TimeSeriesTable(os.path.join(out, "check_StaticOptimization_force.sto"))
    names = list(table.getColumnLabels())
    t = np.array(table.getIndependentColumn())
    data = np.array([[table.getDependentColumn(n)[i] for n in names] for i in range(table.getNumRows())])
    keep = (t >= t0 + 0.1) & (t <= t1 - 0.1)
    rms = {n: float(np.sqrt((data[keep, j] ** 2).mean())) for j, n in enumerate(names)}
    return {"opensim": osim.GetVersion(), "ok": bool(ok), "storage_rows": storage.getSize(),
            "storage_columns": len(labels), "frames": int(keep.sum()), "rms": rms}


def opensim_inverse_dynamics(model: str, coordinates: str, external_loads: str, t0: float, t1: float,
                              out: str, gravity: list | None = None) -> dict:
    """OpenSim side: InverseDynamicsTool (coordinates unfiltered, muscles excluded) with the
    external loads; its generalized forces as ``{"time": [...], "labels": [...], "data": [[...]]}``."""
    import opensim as osim
    osim.Logger.setLevelString("warn")
    os.makedirs(out, exist_ok=True)
    m = osim.Model(model)
    if gravity:
        m.setGravity(osim.Vec3(*gravity))
    tool = osim.InverseDynamicsTool()
    tool.setModel(m)
    tool.setCoordinatesFileName(coordinates)
    tool.setExternalLoadsFileName(external_loads)
    tool.setLowpassCutoffFrequency(-1.0)
    tool.setStartTime(t0)
    tool.setEndTime(t1)
    tool.setResultsDir(out)
    tool.setOutputGenForceFileName("id.sto")
    ex = osim.ArrayStr()
    ex.append("muscles")
    tool.setExcludedForces(ex)
    ok = tool.run()
    table = osim.TimeSeriesTable(os.path.join(out, "id.sto"))
    labels = list(table.getColumnLabels())
    data = [[table.getDependentColumn(n)[i] for n in labels] for i in range(table.getNumRows())]
    return {"opensim": osim.GetVersion(), "ok": bool(ok), "time": list(table.getIndependentColumn()),
            "labels": labels, "data": data}


def compare_torques(time, labels, data, run: Path) -> dict:
    """Generalized forces ``data (T, n)`` over ``time`` against the run's ``torques.sto``: RMS
    difference per coordinate over the frames 0.1 s inside each end, % of its peak where the peak
    exceeds 5 N·m or N (absolute for the others); the pelvis's six (residual) forces."""
    from torchmsk.io.storage import read_storage
    own = read_storage(run / "torques.sto")
    time, b = np.asarray(time, float), np.asarray(data, float)
    cols = [c for c in own.labels if c in labels]
    a = np.array([np.interp(time, own.time, own.data[:, own.labels.index(c)]) for c in cols]).T
    b = b[:, [labels.index(c) for c in cols]]
    keep = (time >= time[0] + 0.1) & (time <= time[-1] - 0.1)
    peak = np.abs(a[keep]).max(0)
    rms = np.sqrt(((a[keep] - b[keep]) ** 2).mean(0))
    pelvis = [k for k, c in enumerate(cols) if c.startswith("pelvis_")]
    joints = [k for k in range(len(cols)) if k not in pelvis]
    loaded = [k for k in joints if peak[k] > 5.0]
    rel = rms[loaded] / peak[loaded]
    res = np.abs(b[keep][:, pelvis])
    force = [k for k in pelvis if cols[k].endswith("_force")]
    moment = [k for k in pelvis if k not in force]
    return {"median_rms_percent_of_peak": float(100 * np.median(rel)),
            "max_rms_percent_of_peak": float(100 * rel.max()),
            "worst": cols[loaded[int(rel.argmax())]],
            "coordinates_loaded": len(loaded),
            "pelvis_residual_force_max_N": float(np.abs(b[keep][:, force]).max()) if force else None,
            "pelvis_residual_moment_max_Nm": float(np.abs(b[keep][:, moment]).max()) if moment else None,
            "pelvis_residual_force_rms_N": float(np.sqrt((b[keep][:, force] ** 2).mean())) if force else None,
            "pelvis_residual_moment_rms_Nm": float(np.sqrt((b[keep][:, moment] ** 2).mean())) if moment else None,
            "pelvis_residual_max": {cols[k]: float(res[:, j].max()) for j, k in enumerate(pelvis)},
            "frames": int(keep.sum())}


def ground_reactions_check(run: Path, model_key: str) -> dict:
    """:func:`torchmsk.metrics.grf_realizability` of the run's written ``grf.mot``: each load's
    foot (its ``grf.xml`` body's side) against that foot's contact points in ``ground.json``
    (contact point names from the model's default sole points, else their ``_r``/``_l`` suffix)."""
    import re
    import torch
    import torchmsk
    from torchmsk.dynamics.contact import GroundPlane, default_contact_points
    from torchmsk.dynamics.rnea import BodyLoads
    from torchmsk.io.storage import read_storage
    from torchmsk.metrics import grf_realizability
    grf = read_storage(run / "grf.mot")
    xml = (run / "grf.xml").read_text()
    names = re.findall(r'<ExternalForce name="([^"]+)">', xml)
    cols = lambda n, kind: [grf.labels.index(f"{n}_{kind}{a}") for a in "xyz"]
    F, P, M = (torch.tensor(np.stack([grf.data[:, cols(n, k)] for n in names], 1))
               for k in ("force_v", "force_p", "torque_"))
    doc = json.loads((run / "ground.json").read_text())
    labels = doc["contact_points"]
    contact = np.asarray(doc["contact"], bool)
    model = torchmsk.load_model(model_key)
    try:
        side = {c.name: c.foot for c in default_contact_points(model)}
    except Exception:
        side = {}
    foot = [side.get(n) or ("right" if n.endswith("_r") else "left" if n.endswith("_l") else None) for n in labels]
    if None in foot:
        raise SystemExit(f"{run / 'ground.json'}: cannot tell the foot of contact points "
                         f"{[n for n, f in zip(labels, foot) if f is None]}")
    T, K = contact.shape
    points = np.zeros((T, K, 3))
    for t, frame in enumerate(doc["frames"]):          # the points in contact, in label order
        points[t, contact[t]] = np.asarray(frame["contacts"], float).reshape(-1, 3)
    info = json.loads((run / "run.json").read_text())
    g = -np.asarray(info.get("gravity_original") or model.gravity.tolist(), float)
    plane = GroundPlane(tuple(g / np.linalg.norm(g)), tuple(g / np.linalg.norm(g) * info.get("ground_height", 0.0)))
    plane = plane.double()
    load_side = ["right" if n.startswith("right") else "left" for n in names]
    support = torch.tensor(np.stack([contact & (np.array(foot) == s)[None] for s in load_side], 1))
    loads = BodyLoads(torch.arange(len(names)), F, P, M)
    return grf_realizability(loads, plane, torch.tensor(points), support, names=names)


def summarize(res: dict) -> dict:
    rms = res["rms"]
    forces = [rms[k] for k in ("FX", "FY", "FZ") if k in rms]
    moments = [rms[k] for k in ("MX", "MY", "MZ") if k in rms]
    reserves = {k: v for k, v in rms.items() if k.startswith("reserve_")}
    return {"pelvis_force_rms_N": float(np.sqrt(np.mean(np.square(forces)))) if forces else None,
            "pelvis_moment_rms_Nm": float(np.sqrt(np.mean(np.square(moments)))) if moments else None,
            "reserve_rms_Nm": float(np.sqrt(np.mean(np.square(list(reserves.values()))))) if reserves else None,
            "largest_reserve": max(reserves.items(), key=lambda kv: kv[1]) if reserves else None,
            "frames": res["frames"]}


def id_replay(run: Path, model_key: str) -> dict:
    """torchmsk id on the converted motion with the run's ground reactions vs the run's torques."""
    from torchmsk.cli.main import main as cli
    from torchmsk.io.storage import read_storage
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "id.sto"
        rc = cli(["id", "--model", model_key, "--motion", str(run / "motion_converted.mot"),
                  "--external-loads", str(run / "grf.xml"), "--out", str(out)])
        assert rc == 0
        replay = read_storage(out)
    own = read_storage(run / "torques.sto")
    cols = [c for c in own.labels if c in replay.labels]
    a = np.array([np.interp(replay.time, own.time, own.data[:, own.labels.index(c)]) for c in cols]).T
    b = replay.data[:, [replay.labels.index(c) for c in cols]]
    keep = (replay.time >= replay.time[0] + 0.1) & (replay.time <= replay.time[-1] - 0.1)
    peak = np.abs(a[keep]).max(0)
    rms = np.sqrt(((a[keep] - b[keep]) ** 2).mean(0))
    loaded = peak > 5.0          # percentages of coordinates that carry a load; the rest absolute
    rel = rms[loaded] / peak[loaded]
    return {"median_rms_percent_of_peak": float(100 * np.median(rel)),
            "max_rms_percent_of_peak": float(100 * rel.max()),
            "worst": [c for c, l in zip(cols, loaded) if l][int(rel.argmax())],
            "max_rms_unloaded": float(rms[~loaded].max()) if (~loaded).any() else None,
            "coordinates_loaded": int(loaded.sum())}


def effect_body(info: dict) -> tuple[dict, list | None]:
    """The run's muscle strengths (an injury: muscle -> factor) and gravity (None if unchanged),
    from run.json — the body and world the converted motion was made for. Fatigue changes the
    strengths per repetition and is not reproduced here."""
    import torchmsk
    from torchmsk.effects import Body, World
    from torchmsk.muscle.hill import HillMuscles
    from torchmsk.pipeline.config import parse_effects
    effects = [e for e in parse_effects(info.get("effect") or {"name": "none"}) if e.name == "injury"]
    strength = {}
    if effects:
        model = torchmsk.load_model(info["model"])
        muscles = HillMuscles(model.spec.muscles)
        for e in effects:
            e.apply(Body(model, muscles), World(model.gravity.clone()))
        strength = {n: float(f) for n, f in zip(muscles.names, muscles.strength) if abs(float(f) - 1.0) > 1e-12}
    g = [float(x) for x in info.get("gravity", [])]
    g0 = [float(x) for x in info.get("gravity_original", g)]
    return strength, (g if g and max(abs(a - b) for a, b in zip(g, g0)) > 1e-12 else None)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", help="a torchmsk convert run directory")
    ap.add_argument("--id-only", action="store_true",
                    help="only OpenSim's inverse dynamics replay and the ground-reaction check (no SO)")
    ap.add_argument("--reserve-optimal-force", type=float, default=0.1,
                    help="N·m per unit control of the coordinate reserves (smaller: costlier reserves)")
    benchlib.add_peer_args(ap)
    args = ap.parse_args()
    if benchlib.child_main(sys.modules[__name__], args):
        return 0
    if not args.run:
        ap.error("--run RUN_DIR is required")
    import torchmsk
    run = Path(args.run).resolve()
    info = json.loads((run / "run.json").read_text())
    def path(key):    # OpenSim reads setup paths relative to the setup file: make them absolute
        return str(Path(torchmsk.resolve(key)).resolve())
    model = path(info["model"])
    residuals = path(PIPE + "gait2392_SO_weak_Residual_Actuators.xml")
    conv = torchmsk.read_motion(run / "motion_converted.mot")
    t0, t1 = float(conv.time[0]), float(conv.time[-1])
    results = {"run": str(run)}
    strength, gravity = effect_body(info)
    if strength:
        results["strength_changed_muscles"] = len(strength)
    with tempfile.TemporaryDirectory() as tmp:
        got = benchlib.run_peer(__file__, args, "opensim_inverse_dynamics", model=model,
                                coordinates=str(run / "motion_converted.mot"),
                                external_loads=str(run / "grf.xml"), t0=t0, t1=t1,
                                out=os.path.join(tmp, "id"), gravity=gravity)
        if got is None:
            print("OpenSim not available: pass --opensim-python (a Python with opensim==4.6)")
            return 2
        results["opensim_id_replay"] = {"opensim": got["opensim"], "ok": got["ok"],
                                        **compare_torques(got["time"], got["labels"], got["data"], run)}
    results["ground_reactions"] = ground_reactions_check(run, info["model"])
    if args.id_only:
        return _write(run, results)
    with tempfile.TemporaryDirectory() as tmp:
        got = benchlib.run_peer(__file__, args, "opensim_static_optimization", model=model,
                                coordinates=str(run / "motion_converted.mot"),
                                external_loads=str(run / "grf.xml"), residuals=residuals,
                                lowpass=-1.0, t0=t0, t1=t1, out=os.path.join(tmp, "converted"),
                                strength=strength, gravity=gravity,
                                reserve_optimal_force=args.reserve_optimal_force)
        if got is None:
            print("OpenSim not available: pass --opensim-python (a Python with opensim==4.6)")
            return 2
        results["converted"] = {**summarize(got), "storage_rows": got["storage_rows"], "opensim": got["opensim"]}
        report = json.loads((run / "report.json").read_text())
        if (report.get("motion") or {}).get("file") == PIPE + "subject01_walk1_ik.mot":
            base_t0, base_t1 = max(t0, 0.5), min(t1, 2.5)
            base = benchlib.run_peer(__file__, args, "opensim_static_optimization", model=model,
                                     coordinates=path(PIPE + "subject01_walk1_ik.mot"),
                                     external_loads=path(PIPE + "subject01_walk1_grf.xml"),
                                     residuals=residuals, lowpass=6.0, t0=base_t0, t1=base_t1,
                                     out=os.path.join(tmp, "captured"), strength=strength,
                                     reserve_optimal_force=args.reserve_optimal_force)
            results["captured_with_force_plates"] = summarize(base)
    results["id_replay"] = id_replay(run, info["model"])
    return _write(run, results)


def _write(run: Path, results: dict) -> int:
    from torchmsk.io.storage import atomic_write_text
    atomic_write_text(run / "opensim_check.json", json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
