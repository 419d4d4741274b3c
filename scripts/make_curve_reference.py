"""Reference values of OpenSim 4.6's muscle curves, for tests/test_curves.py.

What it writes (``tests/data/curve_reference.json``, ~0.3 MB), every number computed by OpenSim:

- ``thelen2003``: a one-muscle model (ground, a body on a slider, a straight two-point
  ``Thelen2003Muscle`` path, so l_MT = the slider coordinate), with three parameter sets. For a
  grid of (activation, normalised fibre length, tendon strain) the state's fibre length,
  activation and l_MT are set and the model realised to Dynamics; recorded are the muscle API's
  ``getNormalizedFiberLength``, ``getPennationAngle``, ``getTendonStrain``,
  ``getActiveForceLengthMultiplier``, ``getPassiveForceMultiplier``, ``getTendonForce``/F0,
  ``getForceVelocityMultiplier`` and ``getNormalizedFiberVelocity``. (Thelen's OpenSim muscle
  computes the fibre velocity from force equilibrium, so each sample is a (f_V, ṽ) pair of its
  ``calcdlceN``.)
- ``pennation``: ``MuscleFixedWidthPennationModel::calcPennationAngle`` / ``calcFiberLength``.
- ``degroote2016``: ``DeGrooteFregly2016Muscle``'s curve functions (calcActiveForceLengthMultiplier
  [Derivative], calcPassiveForceMultiplier[Derivative], calcForceVelocityMultiplier,
  calcForceVelocityInverseCurve, calcTendonForceMultiplier[Derivative],
  calcTendonForceLengthInverseCurve) for three parameter sets.
- ``millard2012``: ``calcValue`` / ``calcDerivative(x, 1)`` of ``ActiveForceLengthCurve``,
  ``FiberForceLengthCurve``, ``TendonForceLengthCurve``, ``ForceVelocityCurve`` and
  ``ForceVelocityInverseCurve``: class defaults, the curves of a muscle loaded from
  ``gait2392_millard2012muscle.osim`` and from ``Rajagopal2016.osim`` (with the parameter dicts
  read from the XML as a parser would give them), curves built with every parameter given, and
  the gait2392 muscle with fiber_damping = 0 (OpenSim then raises minimum_value and the FV end
  slopes when the system is initialised).
- ``so_gait2392``: for the scaled gait2392 model ``subject01_simbody.osim`` (the model of the
  OpenSim 4.6 static-optimisation reference), ``Muscle::calcInextensibleTendonActiveFiberForce(s, 1)``
  per muscle (a) at the ``default``, ``ik_t0.6`` and ``ik_t1.0`` poses of the reference's
  ``muscles/poses.csv`` with zero speeds, and (b) at SO frames, with the state built exactly as
  the reference's ``so_unit_force_check.py`` does (IK coordinates padded and low-pass filtered at
  6 Hz, GCV quintic splines for q and q̇); recorded are l_MT, its lengthening speed and the factor.

Run (deterministic; about 30 s): ``/work/osimenv/bin/python scripts/make_curve_reference.py``
(reads ``$TORCHMSK_DATA``, default ``/work/shared/data``, and the OpenSim reference folder beside it).
"""
from __future__ import annotations

import csv
import json
import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import opensim as osim

osim.Logger.removeFileSink()
osim.Logger.setLevelString("error")

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(os.environ.get("TORCHMSK_DATA", "/work/shared/data"))
REFERENCE = DATA.parent / "reference" / "opensim-4.6" / "gait2392-subject01-walk1"
OUT = ROOT / "tests" / "data" / "curve_reference.json"

GAIT2392_MILLARD = DATA / "opensim-models/Models/Gait2392_Simbody/gait2392_millard2012muscle.osim"
RAJAGOPAL = DATA / "opensim-models/Models/Rajagopal/Rajagopal2016.osim"
SUBJECT01 = DATA / "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim"
IK = DATA / "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot"
SO_FRAMES = [0, 6, 30, 60, 100]


def fl(x) -> float:
    return float(x)


# ------------------------------------------------------------------------------------------------
# Thelen2003Muscle through the muscle API on a one-muscle model
# ------------------------------------------------------------------------------------------------
THELEN_SETS = [
    {},  # OpenSim 4.6 class defaults
    {"FmaxTendonStrain": 0.033, "FmaxMuscleStrain": 0.6, "KshapeActive": 0.5, "KshapePassive": 4.0,
     "Af": 0.3, "Flen": 1.8, "fv_linear_extrap_threshold": 0.95},  # gait2392's values
    {"FmaxTendonStrain": 0.05, "FmaxMuscleStrain": 0.5, "KshapeActive": 0.3, "KshapePassive": 3.0,
     "Af": 0.2, "Flen": 1.6, "fv_linear_extrap_threshold": 0.9, "max_contraction_velocity": 8.0},
]
THELEN_GEOMETRY = {"max_isometric_force": 1000.0, "optimal_fiber_length": 0.1, "tendon_slack_length": 0.2,
                   "pennation_angle_at_optimal": 0.3}


def one_muscle_model(muscle):
    model = osim.Model()
    model.setName("one_muscle")
    body = osim.Body("slider_body", 1.0, osim.Vec3(0), osim.Inertia(1e-3))
    model.addBody(body)
    joint = osim.SliderJoint("slider", model.getGround(), osim.Vec3(0), osim.Vec3(0), body, osim.Vec3(0),
                             osim.Vec3(0))
    model.addJoint(joint)
    muscle.addNewPathPoint("origin", model.getGround(), osim.Vec3(0))
    muscle.addNewPathPoint("insertion", body, osim.Vec3(0))
    model.addForce(muscle)
    state = model.initSystem()
    return model, state, joint.getCoordinate()


def thelen_reference() -> dict:
    g = THELEN_GEOMETRY
    samples = {k: [] for k in ("muscle", "activation", "l_MT", "fiber_length", "l_norm", "alpha", "strain",
                               "fL", "fPE", "fT", "fV", "v_norm")}
    for m_idx, params in enumerate(THELEN_SETS):
        mus = osim.Thelen2003Muscle("muscle", g["max_isometric_force"], g["optimal_fiber_length"],
                                    g["tendon_slack_length"], g["pennation_angle_at_optimal"])
        for key, value in params.items():
            getattr(mus, f"set_{key}")(value)
        model, state, coord = one_muscle_model(mus)
        h = g["optimal_fiber_length"] * math.sin(g["pennation_angle_at_optimal"])
        for a in (1.0, 0.5, 0.05):
            for l_norm in (0.55, 0.8, 1.0, 1.15, 1.4, 1.7):
                lce = l_norm * g["optimal_fiber_length"]
                cos_a = math.sqrt(max(0.0, 1.0 - (h / lce) ** 2))
                for strain in np.linspace(-0.01, 0.09, 21):
                    l_mt = g["tendon_slack_length"] * (1.0 + strain) + lce * cos_a
                    coord.setValue(state, l_mt)
                    mus.setActivation(state, a)
                    mus.setFiberLength(state, lce)
                    model.realizeDynamics(state)
                    vals = (m_idx, a, mus.getLength(state), mus.getFiberLength(state),
                            mus.getNormalizedFiberLength(state), mus.getPennationAngle(state),
                            mus.getTendonStrain(state), mus.getActiveForceLengthMultiplier(state),
                            mus.getPassiveForceMultiplier(state), mus.getTendonForce(state) / g["max_isometric_force"],
                            mus.getForceVelocityMultiplier(state), mus.getNormalizedFiberVelocity(state))
                    for k, v in zip(samples, vals):
                        samples[k].append(v if k == "muscle" else fl(v))
    return {"params": THELEN_SETS, "geometry": g, "samples": samples}


def pennation_reference() -> dict:
    l0, alpha0, max_pen = 0.1, 0.3, math.acos(0.1)
    model = osim.MuscleFixedWidthPennationModel(l0, alpha0, max_pen)
    model.finalizeFromProperties()
    l_m = [fl(x) for x in np.linspace(0.02, 0.25, 24)]
    l_mt = [fl(x) for x in np.linspace(0.22, 0.45, 24)]
    l_ts = 0.2
    return {"l0": l0, "alpha0": alpha0, "maximum_pennation_angle": max_pen,
            "minimum_fiber_length": fl(model.getMinimumFiberLength()), "l_M": l_m,
            "alpha": [fl(model.calcPennationAngle(x)) for x in l_m],
            "l_TS": l_ts, "l_MT": l_mt, "rigid_l_M": [fl(model.calcFiberLength(x, l_ts)) for x in l_mt]}


# ------------------------------------------------------------------------------------------------
# DeGrooteFregly2016Muscle curve functions
# ------------------------------------------------------------------------------------------------
DEGROOTE_SETS = [
    {},
    {"active_force_width_scale": 1.5, "passive_fiber_strain_at_one_norm_force": 0.5,
     "tendon_strain_at_one_norm_force": 0.033},
    {"active_force_width_scale": 1.2, "passive_fiber_strain_at_one_norm_force": 0.8,
     "tendon_strain_at_one_norm_force": 0.1},
]


def degroote_reference() -> dict:
    pts = {"l_norm": np.linspace(0.3, 1.9, 33), "v_norm": np.linspace(-1.2, 1.2, 25),
           "f_v": np.linspace(0.05, 1.7, 23), "strain": np.linspace(-0.02, 0.1, 25),
           "f_t": np.linspace(0.0, 1.5, 16)}
    out = {"params": DEGROOTE_SETS, "points": {k: v.tolist() for k, v in pts.items()}}
    rows = {k: [] for k in ("fL", "dfL", "fPE", "dfPE", "fV", "fV_inverse", "fT", "dfT", "tendon_strain")}
    for params in DEGROOTE_SETS:
        mus = osim.DeGrooteFregly2016Muscle()
        for key, value in params.items():
            getattr(mus, f"set_{key}")(value)
        mus.finalizeFromProperties()
        cls = osim.DeGrooteFregly2016Muscle
        rows["fL"].append([fl(mus.calcActiveForceLengthMultiplier(x)) for x in pts["l_norm"]])
        rows["dfL"].append([fl(mus.calcActiveForceLengthMultiplierDerivative(x)) for x in pts["l_norm"]])
        rows["fPE"].append([fl(mus.calcPassiveForceMultiplier(x)) for x in pts["l_norm"]])
        rows["dfPE"].append([fl(mus.calcPassiveForceMultiplierDerivative(x)) for x in pts["l_norm"]])
        rows["fV"].append([fl(cls.calcForceVelocityMultiplier(x)) for x in pts["v_norm"]])
        rows["fV_inverse"].append([fl(cls.calcForceVelocityInverseCurve(x)) for x in pts["f_v"]])
        rows["fT"].append([fl(mus.calcTendonForceMultiplier(1.0 + x)) for x in pts["strain"]])
        rows["dfT"].append([fl(mus.calcTendonForceMultiplierDerivative(1.0 + x)) for x in pts["strain"]])
        rows["tendon_strain"].append([fl(mus.calcTendonForceLengthInverseCurve(x) - 1.0) for x in pts["f_t"]])
    out.update(rows)
    return out


# ------------------------------------------------------------------------------------------------
# Millard2012EquilibriumMuscle curves
# ------------------------------------------------------------------------------------------------
CURVES = ("ActiveForceLengthCurve", "FiberForceLengthCurve", "TendonForceLengthCurve", "ForceVelocityCurve")
FULL_MILLARD = {
    "ActiveForceLengthCurve": {"min_norm_active_fiber_length": 0.5, "transition_norm_fiber_length": 0.75,
                               "max_norm_active_fiber_length": 1.7, "shallow_ascending_slope": 0.7,
                               "minimum_value": 0.05},
    "FiberForceLengthCurve": {"strain_at_zero_force": 0.02, "strain_at_one_norm_force": 0.6,
                              "stiffness_at_low_force": 0.3, "stiffness_at_one_norm_force": 4.0, "curviness": 0.6},
    "TendonForceLengthCurve": {"strain_at_one_norm_force": 0.04, "stiffness_at_one_norm_force": 40.0,
                               "norm_force_at_toe_end": 0.5, "curviness": 0.7},
    "ForceVelocityCurve": {"concentric_slope_at_vmax": 0.05, "concentric_slope_near_vmax": 0.3,
                           "isometric_slope": 4.0, "eccentric_slope_at_vmax": 0.05,
                           "eccentric_slope_near_vmax": 0.2, "max_eccentric_velocity_force_multiplier": 1.6,
                           "concentric_curviness": 0.5, "eccentric_curviness": 0.8},
    "ForceVelocityInverseCurve": {"concentric_slope_at_vmax": 0.05, "concentric_slope_near_vmax": 0.3,
                                  "isometric_slope": 4.0, "eccentric_slope_at_vmax": 0.05,
                                  "eccentric_slope_near_vmax": 0.2, "max_eccentric_velocity_force_multiplier": 1.6,
                                  "concentric_curviness": 0.5, "eccentric_curviness": 0.8},
}
FV_ARGS = ("concentric_slope_at_vmax", "concentric_slope_near_vmax", "isometric_slope", "eccentric_slope_at_vmax",
           "eccentric_slope_near_vmax", "max_eccentric_velocity_force_multiplier", "concentric_curviness",
           "eccentric_curviness")


def xml_muscle_params(path: Path, muscle_name: str) -> dict:
    """A Millard muscle's curve elements as nested dicts of floats (what an .osim parser gives)."""
    root = ET.parse(path).getroot()
    for m in root.iter("Millard2012EquilibriumMuscle"):
        if m.get("name") == muscle_name:
            out = {"name": muscle_name}
            for curve in CURVES:
                e = m.find(curve)
                if e is not None:
                    out[curve] = {c.tag: float(c.text) for c in e}
            for key in ("max_contraction_velocity",):
                e = m.find(key)
                if e is not None:
                    out[key] = float(e.text)
            return out
    raise KeyError(muscle_name)


def model_curves(path: Path, muscle_name: str, fiber_damping: float | None = None):
    model = osim.Model(str(path))
    mus = osim.Millard2012EquilibriumMuscle.safeDownCast(model.getMuscles().get(muscle_name))
    if fiber_damping is not None:
        # An undamped elastic-tendon Millard muscle raises some curve settings at initSystem.
        mus.set_fiber_damping(fiber_damping)
        model.finalizeFromProperties()
        model.initSystem()
    # The curves must outlive the model object: keep the model alive alongside them.
    return model, (mus.getActiveForceLengthCurve(), mus.getFiberForceLengthCurve(),
                   mus.getTendonForceLengthCurve(), mus.getForceVelocityCurve())


def full_curves():
    q = FULL_MILLARD
    a = q["ActiveForceLengthCurve"]
    f = q["FiberForceLengthCurve"]
    t = q["TendonForceLengthCurve"]
    return (osim.ActiveForceLengthCurve(a["min_norm_active_fiber_length"], a["transition_norm_fiber_length"],
                                        a["max_norm_active_fiber_length"], a["shallow_ascending_slope"],
                                        a["minimum_value"]),
            osim.FiberForceLengthCurve(f["strain_at_zero_force"], f["strain_at_one_norm_force"],
                                       f["stiffness_at_low_force"], f["stiffness_at_one_norm_force"], f["curviness"]),
            osim.TendonForceLengthCurve(t["strain_at_one_norm_force"], t["stiffness_at_one_norm_force"],
                                        t["norm_force_at_toe_end"], t["curviness"]),
            osim.ForceVelocityCurve(*[q["ForceVelocityCurve"][k] for k in FV_ARGS]))


def millard_reference() -> dict:
    pts = {"l_active": np.linspace(0.2, 2.1, 39), "l_passive": np.linspace(0.9, 2.0, 34),
           "strain": np.linspace(-0.01, 0.08, 37), "v_norm": np.linspace(-1.3, 1.3, 53),
           "f_v": np.linspace(-0.1, 1.7, 37)}
    keep = []  # models owning the curves
    sets = []
    gait_model, gait = model_curves(GAIT2392_MILLARD, "glut_med1_r")
    raj_model, raj = model_curves(RAJAGOPAL, "soleus_r")
    undamped_model, undamped = model_curves(GAIT2392_MILLARD, "glut_med1_r", fiber_damping=0.0)
    keep += [gait_model, raj_model, undamped_model]
    sets.append(({}, (osim.ActiveForceLengthCurve(), osim.FiberForceLengthCurve(), osim.TendonForceLengthCurve(),
                      osim.ForceVelocityCurve()), "OpenSim class defaults"))
    sets.append((xml_muscle_params(GAIT2392_MILLARD, "glut_med1_r"), gait, "gait2392_millard2012muscle.osim glut_med1_r"))
    sets.append((xml_muscle_params(RAJAGOPAL, "soleus_r"), raj, "Rajagopal2016.osim soleus_r"))
    sets.append(({k: v for k, v in FULL_MILLARD.items() if k != "ForceVelocityInverseCurve"}, full_curves(),
                 "every parameter given"))
    sets.append(({**xml_muscle_params(GAIT2392_MILLARD, "glut_med1_r"), "fiber_damping": 0.0}, undamped,
                 "gait2392_millard2012muscle.osim glut_med1_r with fiber_damping = 0"))
    out = {"points": {k: v.tolist() for k, v in pts.items()}, "params": [], "source": []}
    for key in ("fL", "dfL", "fPE", "dfPE", "fT", "dfT", "fV", "dfV"):
        out[key] = []
    for params, (afl, ffl, tfl, fv), source in sets:
        out["params"].append(params)
        out["source"].append(source)
        out["fL"].append([fl(afl.calcValue(x)) for x in pts["l_active"]])
        out["dfL"].append([fl(afl.calcDerivative(x, 1)) for x in pts["l_active"]])
        out["fPE"].append([fl(ffl.calcValue(x)) for x in pts["l_passive"]])
        out["dfPE"].append([fl(ffl.calcDerivative(x, 1)) for x in pts["l_passive"]])
        out["fT"].append([fl(tfl.calcValue(1.0 + x)) for x in pts["strain"]])
        out["dfT"].append([fl(tfl.calcDerivative(1.0 + x, 1)) for x in pts["strain"]])
        out["fV"].append([fl(fv.calcValue(x)) for x in pts["v_norm"]])
        out["dfV"].append([fl(fv.calcDerivative(x, 1)) for x in pts["v_norm"]])
    inverse_sets = [{}, FULL_MILLARD["ForceVelocityInverseCurve"]]
    out["inverse_params"] = inverse_sets
    out["fV_inverse"], out["dfV_inverse"] = [], []
    for q in inverse_sets:
        curve = osim.ForceVelocityInverseCurve(*[q[k] for k in FV_ARGS]) if q else osim.ForceVelocityInverseCurve()
        out["fV_inverse"].append([fl(curve.calcValue(x)) for x in pts["f_v"]])
        out["dfV_inverse"].append([fl(curve.calcDerivative(x, 1)) for x in pts["f_v"]])
    return out


# ------------------------------------------------------------------------------------------------
# Static optimisation's force per unit activation on gait2392 subject01
# ------------------------------------------------------------------------------------------------
def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def so_reference() -> dict:
    model = osim.Model(str(SUBJECT01))
    state = model.initSystem()
    muscles = model.getMuscles()
    names = [muscles.get(i).getName() for i in range(muscles.getSize())]
    coords = model.getCoordinateSet()
    out = {"model": "subject01_simbody", "muscles": names, "poses": {}, "frames": {}}

    # (a) the poses of muscles/poses.csv, zero speeds
    for row in read_csv(REFERENCE / "muscles" / "poses.csv"):
        if row["model"] != "subject01_simbody" or row["pose"] not in ("default", "ik_t0.6", "ik_t1.0"):
            continue
        model.initStateWithoutRecreatingSystem(state)
        for i in range(coords.getSize()):
            c = coords.get(i)
            c.setValue(state, float(row[c.getName()]), False)
            c.setSpeedValue(state, 0.0)
        model.realizeVelocity(state)
        out["poses"][row["pose"]] = {
            "mt_length": [fl(muscles.get(j).getLength(state)) for j in range(len(names))],
            "inextensible_tendon_active_fiber_force": [
                fl(muscles.get(j).calcInextensibleTendonActiveFiberForce(state, 1.0)) for j in range(len(names))]}

    # (b) SO frames, state as AnalyzeTool builds it (so_unit_force_check.py)
    so_rows = read_csv(REFERENCE / "SO" / "so_force_per_unit_activation.csv")
    sto = osim.Storage(str(IK))
    sto.pad(sto.getSize() // 2)
    sto.lowpassIIR(6.0)
    if sto.isInDegrees():
        model.getSimbodyEngine().convertDegreesToRadians(sto)
    splines = osim.GCVSplineSet(5, sto)
    for k in SO_FRAMES:
        t = float(so_rows[k]["time"])
        model.initStateWithoutRecreatingSystem(state)
        state.setTime(t)
        for i in range(coords.getSize()):
            c = coords.get(i)
            sp = splines.get(c.getName())
            c.setValue(state, sp.calcValue(osim.Vector(1, t)), False)
            c.setSpeedValue(state, sp.calcDerivative(osim.StdVectorInt([0]), osim.Vector(1, t)))
        model.realizeVelocity(state)
        out["frames"][str(k)] = {
            "time": t,
            "mt_length": [fl(muscles.get(j).getLength(state)) for j in range(len(names))],
            "mt_lengthening_speed": [fl(muscles.get(j).getLengtheningSpeed(state)) for j in range(len(names))],
            "inextensible_tendon_active_fiber_force": [
                fl(muscles.get(j).calcInextensibleTendonActiveFiberForce(state, 1.0)) for j in range(len(names))]}
    return out


def main() -> None:
    ref = {
        "meta": {"opensim_version": osim.GetVersion(), "script": "scripts/make_curve_reference.py"},
        "pennation": pennation_reference(),
        "thelen2003": thelen_reference(),
        "degroote2016": degroote_reference(),
        "millard2012": millard_reference(),
        "so_gait2392": so_reference(),
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with open(OUT, "w") as f:
        json.dump(ref, f, separators=(",", ":"))
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e3:.0f} kB)")


if __name__ == "__main__":
    main()
