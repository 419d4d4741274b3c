"""OpenSim 4.6 inverse dynamics and static optimisation on the Rajagopal2016 walk (tests/test_rajagopal_id_so.py).

Inputs, as torchmsk's test rebuilds them:

- the model: generic ``Models/Rajagopal/Rajagopal2016.osim`` scaled by the pipeline's
  ``Scale/scaleSet_applied_walk.xml`` (``Model::scale``, mass distribution not preserved) with the
  placed marker set — ``scripts/make_ik_reference.py``'s ``rajagopal_scaled`` (the pipeline's
  ``subject_scaled_walk.osim`` is not shipped);
- the coordinates: OpenSim's IK of ``ExpData/motion_capture_walk.trc`` on that model,
  ``tests/data/ik/rajagopal_walk_ik_osim46.csv`` (degrees / metres), as a ``.mot``; the tools'
  6 Hz low-pass filter;
- the loads: ``ID/grf_walk.xml`` with ``ExpData/grf_walk.mot`` (its
  ``external_loads_model_kinematics_file`` is dropped: not shipped, and unused — forces and points
  are expressed in ground).

Outputs in ``tests/data/opensim/``:

- ``rajagopal_walk_id.csv``: InverseDynamicsTool, muscles and actuators excluded, 0.45–1.8 s (the
  pipeline's ID window): ``time`` and every generalized force (N·m / N) as OpenSim names them.
- ``rajagopal_walk_so.csv``: AnalyzeTool + StaticOptimization (activation exponent 2, muscle
  physiology on), 0.5–1.5 s, with the model's own 17 CoordinateActuators plus a written
  residual-and-reserve file like torchmsk's ``default_reserves``: PointActuators FX/FY/FZ at the
  pelvis mass centre (global −x, −y, −z), TorqueActuators MX/MY/MZ pelvis–ground (global), a
  CoordinateActuator ``reserve_<coordinate>`` on every other unlocked, independent coordinate;
  controls ±1000, optimal force 1 for the reserves and ``RESIDUAL_OPTIMAL_FORCE`` (100, see there)
  for the residuals. Columns: ``time``, the 80 muscle activations, then the
  residual forces FX..MZ (N, N·m); 5 decimals.
- ``rajagopal_so_force_per_activation.csv``: per muscle at the IK pose of t = 0.9 s with zero
  speeds, ``Muscle::getLength`` and ``calcInextensibleTendonActiveFiberForce(s, 1)`` — what SO
  multiplies each activation by (with the moment arm) — and F0 f_L and cos α from the rigid-tendon
  fibre length.
- ``rajagopal_walk_id_so.json``: settings, the frames where SO's optimizer failed, per-actuator
  mean |force| of every residual, reserve and model actuator, and the scaled model's muscle
  parameters (F0, l0, l_TS) after ``Model::scale`` (OpenSim's post-scale rule).

How to run (the OpenSim venv; deterministic; a minute or two):

    /work/osim-venv/bin/python scripts/make_rajagopal_id_so_reference.py [DATA_ROOT]
"""
from __future__ import annotations

import csv
import json
import math
import re
import sys
import tempfile
from pathlib import Path

import opensim as osim

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_ik_reference import _read_sto, _root, rajagopal_scaled  # noqa: E402

osim.Logger.removeFileSink()

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "tests" / "data" / "opensim"
IK_CSV = REPO / "tests" / "data" / "ik" / "rajagopal_walk_ik_osim46.csv"
ID_RANGE, SO_RANGE, LOWPASS = (0.45, 1.8), (0.5, 1.5), 6.0
RESIDUALS = ["FX", "FY", "FZ", "MX", "MY", "MZ"]
# The pelvis residuals carry ~240 N of vertical load here (the volume-scaled, not RRA-adjusted
# model weighs 109 kg against the measured GRF). With optimal force 1 their controls² (~6e4) swamp
# the activations² (~10) in SO's objective: IPOPT then fails 57 of the 101 frames (max iterations
# or restoration failed; optimizer_max_iterations 2000 changes nothing) and leaves the activations
# loosely resolved. Muscles make no generalized force on the root coordinates, so the residuals
# are fixed by those six rows whatever their weight: optimal force 100 changes only the
# objective's scale, not the optimum, and IPOPT converges.
RESIDUAL_OPTIMAL_FORCE = 100.0


def write_ik_motion(path: Path) -> list[str]:
    with open(IK_CSV) as f:
        rows = list(csv.reader(f))
    labels = [l for l in rows[0] if not l.startswith("marker_error")]
    n = len(labels)
    with open(path, "w") as f:
        f.write(f"ik\nversion=1\nnRows={len(rows) - 1}\nnColumns={n}\ninDegrees=yes\nendheader\n")
        f.write("\t".join(labels) + "\n")
        for r in rows[1:]:
            f.write("\t".join(r[:n]) + "\n")
    return labels


def write_loads(pipe: Path, path: Path) -> None:
    text = (pipe / "ID" / "grf_walk.xml").read_text()
    text = re.sub(r"<datafile>.*?</datafile>", f"<datafile>{pipe / 'ExpData' / 'grf_walk.mot'}</datafile>", text)
    text = re.sub(r"<external_loads_model_kinematics_file>.*?</external_loads_model_kinematics_file>",
                  "<external_loads_model_kinematics_file />", text)
    path.write_text(text)


def write_reserves(model: osim.Model, path: Path) -> list[str]:
    state = model.initSystem()
    pelvis = model.getBodySet().get("pelvis")
    com = pelvis.getMassCenter()
    fs = osim.ForceSet()
    for k, axis in enumerate("XYZ"):
        d = osim.Vec3(*[-1.0 if i == k else 0.0 for i in range(3)])
        p = osim.PointActuator("pelvis")
        p.setName(f"F{axis}")
        p.set_point(com)
        p.set_point_is_global(False)
        p.set_direction(d)
        p.set_force_is_global(True)
        p.setOptimalForce(RESIDUAL_OPTIMAL_FORCE)
        p.setMinControl(-1000.0)
        p.setMaxControl(1000.0)
        fs.cloneAndAppend(p)
    for k, axis in enumerate("XYZ"):
        t = osim.TorqueActuator()
        t.setName(f"M{axis}")
        t.set_bodyA("pelvis")
        t.set_bodyB("ground")
        t.set_torque_is_global(True)
        t.set_axis(osim.Vec3(*[-1.0 if i == k else 0.0 for i in range(3)]))
        t.setOptimalForce(RESIDUAL_OPTIMAL_FORCE)
        t.setMinControl(-1000.0)
        t.setMaxControl(1000.0)
        fs.cloneAndAppend(t)
    dependent = set()
    for c in model.getConstraintSet():
        cc = osim.CoordinateCouplerConstraint.safeDownCast(c)
        if cc is not None:
            dependent.add(cc.getDependentCoordinateName())
    root = {model.getJointSet().get(0).get_coordinates(i).getName()
            for i in range(model.getJointSet().get(0).numCoordinates())}
    reserves = []
    for c in model.getCoordinateSet():
        name = c.getName()
        if name in root or name in dependent or c.getDefaultLocked():
            continue
        a = osim.CoordinateActuator(name)
        a.setName("reserve_" + name)
        a.setOptimalForce(1.0)
        a.setMinControl(-1000.0)
        a.setMaxControl(1000.0)
        fs.cloneAndAppend(a)
        reserves.append(a.getName())
    fs.printToXML(str(path))
    del state
    return reserves


def force_per_activation(model: osim.Model, t: float = 0.9) -> list[list]:
    state = model.initSystem()
    with open(IK_CSV) as f:
        rows = list(csv.reader(f))
    row = next(r for r in rows[1:] if abs(float(r[0]) - t) < 1e-9)
    coords = model.getCoordinateSet()
    for name, value in zip(rows[0][1:], row[1:]):
        if name.startswith("marker_error"):
            continue
        c = coords.get(name)
        v = float(value)
        c.setValue(state, math.radians(v) if c.getMotionType() == 1 else v, False)
    model.assemble(state)
    for i in range(coords.getSize()):
        coords.get(i).setSpeedValue(state, 0.0)
    model.realizeVelocity(state)
    out = []
    for m in model.getMuscles():
        mm = osim.Millard2012EquilibriumMuscle.safeDownCast(m)
        length, lts, l0 = m.getLength(state), m.getTendonSlackLength(), m.getOptimalFiberLength()
        h = l0 * math.sin(m.getPennationAngleAtOptimalFiberLength())
        l_m = math.sqrt((length - lts) ** 2 + h ** 2)
        fal = mm.getActiveForceLengthCurve().calcValue(l_m / l0)
        out.append([m.getName(), length, m.calcInextensibleTendonActiveFiberForce(state, 1.0),
                    m.getMaxIsometricForce() * fal, (length - lts) / l_m])
    return out


def run_id(model_path: Path, motion: Path, loads: Path, work: Path) -> tuple[list[str], list[list[float]]]:
    model = osim.Model(str(model_path))      # the tool keeps a raw pointer: hold the model
    tool = osim.InverseDynamicsTool()
    tool.setModel(model)
    tool.setCoordinatesFileName(str(motion))
    tool.setExternalLoadsFileName(str(loads))
    tool.setLowpassCutoffFrequency(LOWPASS)
    tool.setStartTime(ID_RANGE[0])
    tool.setEndTime(ID_RANGE[1])
    excluded = osim.ArrayStr()
    excluded.append("muscles")
    excluded.append("actuators")
    tool.setExcludedForces(excluded)
    tool.setResultsDir(str(work))
    tool.setOutputGenForceFileName("id.sto")
    assert tool.run(), "InverseDynamicsTool.run() returned False"
    del tool
    return _read_sto(work / "id.sto")


def run_so(pipe_2392: Path, model_path: Path, motion: Path, loads: Path, reserves: Path, work: Path) -> dict:
    tool = osim.AnalyzeTool(str(pipe_2392 / "setup_static_optimization.xml"), False)
    tool.setName("walk")
    tool.setModelFilename(str(model_path))
    files = osim.ArrayStr()
    files.append(str(reserves))
    tool.setForceSetFiles(files)
    tool.setReplaceForceSet(False)
    tool.setExternalLoadsFileName(str(loads))
    tool.setCoordinatesFileName(str(motion))
    tool.setLowpassCutoffFrequency(LOWPASS)
    tool.setInitialTime(SO_RANGE[0])
    tool.setFinalTime(SO_RANGE[1])
    tool.setResultsDir(str(work))
    so = osim.StaticOptimization.safeDownCast(tool.getAnalysisSet().get("StaticOptimization"))
    so.setStartTime(SO_RANGE[0])
    so.setEndTime(SO_RANGE[1])
    so.setStepInterval(1)
    setup = work / "setup_SO_used.xml"
    tool.printToXML(str(setup))
    log = work / "so_log.txt"
    osim.Logger.addFileSink(str(log))
    try:
        assert osim.AnalyzeTool(str(setup)).run(), "AnalyzeTool.run() returned False"
    finally:
        osim.Logger.removeFileSink()
    text = log.read_text()
    failed = [float(m.group(1)) for m in
              re.finditer(r"could not find a solution at time = ([-+0-9.eE]*[0-9])", text)]
    labels, act = _read_sto(work / "walk_StaticOptimization_activation.sto")
    labels_f, force = _read_sto(work / "walk_StaticOptimization_force.sto")
    idx = [labels_f.index(l) for l in labels]
    force = [[row[i] for i in idx] for row in force]
    return dict(labels=labels, act=act, force=force, failed=failed,
                exponent=so.getActivationExponent(), physiology=so.getUseMusclePhysiology())


def main() -> None:
    root = _root()
    pipe = root / "opensim-models" / "Pipelines" / "Rajagopal"
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        model = rajagopal_scaled(root)
        model_path = work / "scaled.osim"
        model.printToXML(str(model_path))
        muscles = {}
        for m in model.getMuscles():
            muscles[m.getName()] = dict(max_isometric_force=m.getMaxIsometricForce(),
                                        optimal_fiber_length=m.getOptimalFiberLength(),
                                        tendon_slack_length=m.getTendonSlackLength())
        unit = force_per_activation(model)
        motion = work / "ik.mot"
        write_ik_motion(motion)
        loads = work / "grf_walk.xml"
        write_loads(pipe, loads)
        reserves_file = work / "reserves.xml"
        reserve_model = osim.Model(str(model_path))
        reserves = write_reserves(reserve_model, reserves_file)
        id_labels, id_rows = run_id(model_path, motion, loads, work)
        so = run_so(root / "opensim-models" / "Pipelines" / "Gait2392_Simbody", model_path, motion, loads,
                    reserves_file, work)
    OUT.mkdir(parents=True, exist_ok=True)
    with open(OUT / "rajagopal_walk_id.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(id_labels)
        for r in id_rows:
            w.writerow([f"{r[0]:.6f}"] + [f"{v:.6g}" for v in r[1:]])
    with open(OUT / "rajagopal_so_force_per_activation.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["muscle", "mt_length", "force_per_activation", "F0_fL", "cos_alpha"])
        for name, *values in unit:
            w.writerow([name] + [f"{v:.10g}" for v in values])
    labels, col = so["labels"], {l: i for i, l in enumerate(so["labels"])}
    muscle_names = [l for l in labels[1:] if l in muscles]
    with open(OUT / "rajagopal_walk_so.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time"] + muscle_names + RESIDUALS)
        for ra, rf in zip(so["act"], so["force"]):
            w.writerow([f"{ra[0]:.6f}"] + [f"{ra[col[m]]:.5f}" for m in muscle_names]
                       + [f"{rf[col[a]]:.5f}" for a in RESIDUALS])
    others = [l for l in labels[1:] if l not in muscles]
    mean_abs = {a: sum(abs(r[col[a]]) for r in so["force"]) / len(so["force"]) for a in others}
    meta = dict(opensim_version=osim.GetVersion(),
                model="Models/Rajagopal/Rajagopal2016.osim scaled by Pipelines/Rajagopal/Scale/"
                      "scaleSet_applied_walk.xml (Model::scale, preserve mass distribution false), "
                      "markers Scale/subject_scaled_walk_markerset.xml",
                coordinates="tests/data/ik/rajagopal_walk_ik_osim46.csv (OpenSim IK)",
                external_loads="Pipelines/Rajagopal/ID/grf_walk.xml (kinematics file dropped)",
                lowpass_cutoff_hz=LOWPASS, id_time_range=list(ID_RANGE), so_time_range=list(SO_RANGE),
                id_frames=len(id_rows), so_frames=len(so["act"]),
                so_activation_exponent=so["exponent"], so_use_muscle_physiology=so["physiology"],
                so_residual_optimal_force=RESIDUAL_OPTIMAL_FORCE,
                so_reserves=reserves, so_failed_frame_times=so["failed"],
                so_actuator_mean_abs_force=mean_abs, scaled_muscles=muscles)
    (OUT / "rajagopal_walk_id_so.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(json.dumps({k: v for k, v in meta.items() if k != "scaled_muscles"}, indent=1))


if __name__ == "__main__":
    main()
