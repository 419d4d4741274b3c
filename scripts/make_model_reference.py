"""OpenSim 4.6 reference numbers for torchmsk's model reader, forward kinematics, muscle paths
and OpenSim function classes.

What it writes (compact JSON, floats rounded to 12 significant digits):

  tests/data/opensim/<model>.json   one file per model (file stem of the .osim): coordinates,
                                    bodies, markers, constraints, muscles, and for each of six
                                    poses the assembled coordinate vector, every body's origin,
                                    rotation and centre of mass in ground, every marker in
                                    ground, every muscle's musculotendon length and its moment
                                    arms; plus self-checks (finite-difference moment arms,
                                    locked / clamped coordinate behaviour, a conditional path
                                    point boundary).
  tests/data/opensim/functions.json OpenSim's values and first / second derivatives of
                                    SimmSpline, PiecewiseLinearFunction, LinearFunction,
                                    PolynomialFunction, MultiplierFunction and Constant at
                                    sample points inside, at the knots of and outside their
                                    range; the XML of each; and what OpenSim does with
                                    NaturalCubicSpline and with CustomJoint motion types.

The schema is described in tests/data/opensim/README.md (written by this script too).

How: every pose is set with ``Coordinate.setValue(state, v, False)`` for all coordinates, then
``Model.assemble(state)`` and ``Model.realizePosition(state)``, on a fresh copy of the state
``Model.initSystem()`` returned. Moment arms are ``Muscle.computeMomentArm(state, coordinate)``
(OpenSim's MomentArmSolver: r = -dL/dq, with coordinates coupled by constraints moving along).

Run (deterministic; about ten seconds on one core):

    TORCHMSK_DATA=/work/shared/data /work/osimenv/bin/python scripts/make_model_reference.py

``TORCHMSK_DATA`` is the shared data root holding ``opensim-models/`` (default
``/work/shared/data``).
"""
from __future__ import annotations

import json
import math
import os
import re
import tempfile
import zlib
from pathlib import Path

import numpy as np
import opensim as osim

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "tests" / "data" / "opensim"
DATA = Path(os.environ.get("TORCHMSK_DATA", "/work/shared/data"))
MODELS_DIR = "opensim-models"

GAIT_IK = "Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot"
RUN_IK = "Pipelines/Hamner/outputReference/ResultsIK/subject02_running_ik.mot"
GAIT_TIMES = (0.6, 1.0, 1.4)
# Right leg of the running trial: near foot strike, loaded stance (knee most flexed in stance),
# mid-swing (knee most flexed overall).
RUN_TIMES = (0.40, 0.50, 0.85)
ARM_POSES = (
    {"r_shoulder_elev": 0.3, "r_elbow_flex": 0.4},
    {"r_shoulder_elev": 0.8, "r_elbow_flex": 1.0},
    {"r_shoulder_elev": 1.2, "r_elbow_flex": 1.8},
)

# key (= file stem) -> (path under opensim-models/, walk-pose source)
MODELS = {
    "gait2392_thelen2003muscle": ("Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim", "gait"),
    "subject01_simbody": ("Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim", "gait"),
    "gait2392_millard2012muscle": ("Models/Gait2392_Simbody/gait2392_millard2012muscle.osim", "gait"),
    "Rajagopal2016": ("Models/Rajagopal/Rajagopal2016.osim", "gait"),
    "FullBodyModel_Hamner2010_v2_0": ("Models/Hamner/FullBodyModel_Hamner2010_v2_0.osim", "run"),
    "arm26": ("Models/Arm26/arm26.osim", "arm"),
}

FD_STEP = 1e-6              # rad or m, central difference
ROOT_TRANSLATION_JITTER = 0.05  # m, random poses: pelvis translations near the walk values
MOTION_TYPES = {1: "rotational", 2: "translational", 3: "coupled"}
SIG_DIGITS = 12


# ----------------------------------------------------------------------------- small helpers
def rounded(obj):
    """Round every float in a nested structure to SIG_DIGITS significant digits."""
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ValueError(f"non-finite value {obj} in reference output")
        return float(f"{obj:.{SIG_DIGITS}g}")
    if isinstance(obj, dict):
        return {k: rounded(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [rounded(v) for v in obj]
    return obj


def dump_json(path: Path, doc: dict) -> None:
    """Write one top-level key per line and one list element per line for lists of dicts,
    so the committed files stay compact yet diff readably."""
    doc = rounded(doc)
    compact = dict(separators=(",", ":"))
    lines = ["{"]
    items = list(doc.items())
    for n, (key, value) in enumerate(items):
        tail = "," if n < len(items) - 1 else ""
        if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            lines.append(f"{json.dumps(key)}:[")
            lines += [json.dumps(v, **compact) + ("," if i < len(value) - 1 else "")
                      for i, v in enumerate(value)]
            lines.append("]" + tail)
        else:
            lines.append(f"{json.dumps(key)}:{json.dumps(value, **compact)}{tail}")
    lines.append("}")
    path.write_text("\n".join(lines) + "\n")


def vec3(v) -> list[float]:
    return [v.get(0), v.get(1), v.get(2)]


def mat33(rotation) -> list[list[float]]:
    m = rotation.asMat33()
    return [[m.get(i, j) for j in range(3)] for i in range(3)]


def base_frame_name(frame) -> str:
    return frame.findBaseFrame().getName()


def xml_of(obj) -> str:
    """OpenSim's own XML serialisation of one object (without the OpenSimDocument wrapper)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "obj.xml")
        obj.printToXML(path)
        text = Path(path).read_text()
    body = re.search(r"<OpenSimDocument[^>]*>\s*(.*?)\s*</OpenSimDocument>", text, re.S).group(1)
    return re.sub(r"\s+", " ", re.sub(r">\s+<", "><", body)).strip()


# ----------------------------------------------------------------------------- model structure
def coordinate_list(model):
    cs = model.getCoordinateSet()
    return [cs.get(i) for i in range(cs.getSize())]


def coupler_list(model, names):
    """CoordinateCouplerConstraints as (dependent index, independent indices, function, scale)."""
    out = []
    cons = model.getConstraintSet()
    for i in range(cons.getSize()):
        c = osim.CoordinateCouplerConstraint.safeDownCast(cons.get(i))
        if c is None:
            continue
        indep = c.getIndependentCoordinateNames()
        scale = osim.PropertyHelper.getValueDouble(c.getPropertyByName("scale_factor"))
        out.append((names.index(c.getDependentCoordinateName()),
                    [names.index(indep.get(k)) for k in range(indep.getSize())],
                    c.getFunction(), scale, c))
    return out


def joint_parents(model):
    """child body -> (parent body, [coordinate names of the joint])."""
    parents = {}
    js = model.getJointSet()
    for i in range(js.getSize()):
        j = js.get(i)
        coords = [j.get_coordinates(k).getName() for k in range(j.numCoordinates())]
        parents[base_frame_name(j.getChildFrame())] = (base_frame_name(j.getParentFrame()), coords)
    return parents


def chain_to_ground(body, parents):
    chain = [body]
    while chain[-1] in parents:
        chain.append(parents[chain[-1]][0])
    return chain


def spanned_coordinates(muscle, parents, couplers, names, locked):
    """Coordinates a muscle's path can depend on: those of every joint between the path's bodies
    (path points and wrap objects) and their lowest common ancestor, the coordinates driving its
    ConditionalPathPoints / MovingPathPoints, and the independent coordinates of any coupled one.
    Locked coordinates are left out. Returned in CoordinateSet order."""
    gp = osim.GeometryPath.safeDownCast(muscle.getPath())
    bodies, explicit = set(), set()
    pps = gp.getPathPointSet()
    for k in range(pps.getSize()):
        pp = pps.get(k)
        bodies.add(base_frame_name(pp.getParentFrame()))
        cond = osim.ConditionalPathPoint.safeDownCast(pp)
        if cond is not None:
            explicit.add(cond.getCoordinate().getName())
        moving = osim.MovingPathPoint.safeDownCast(pp)
        if moving is not None:
            for has, get in ((moving.hasXCoordinate, moving.getXCoordinate),
                             (moving.hasYCoordinate, moving.getYCoordinate),
                             (moving.hasZCoordinate, moving.getZCoordinate)):
                if has():
                    explicit.add(get().getName())
    ws = gp.getWrapSet()
    for k in range(ws.getSize()):
        bodies.add(base_frame_name(ws.get(k).getWrapObject().getFrame()))
    chains = [chain_to_ground(b, parents) for b in bodies]
    common = set(chains[0]).intersection(*chains[1:])
    found = set(explicit)
    for chain in chains:
        for body in chain:
            if body in common:
                break
            found.update(parents[body][1])
    # computeMomentArm moves coupled coordinates together (MomentArmSolver's coupling vector),
    # so a coupler's dependent and independent coordinates count as one.
    for dep, indep, _, _, _ in couplers:
        group = {names[dep]} | {names[i] for i in indep}
        if group & found:
            found |= group
    return [n for n in names if n in found and not locked[n]]


# ----------------------------------------------------------------------------- poses
def read_ik_rows(path: Path, times):
    """Rows of an IK .mot nearest each requested time, as (time, row index, {label: value})."""
    sto = osim.Storage(str(path))
    labels = sto.getColumnLabels()
    labels = [labels.get(i) for i in range(labels.getSize())]
    tcol = osim.ArrayDouble()
    sto.getTimeColumn(tcol)
    tvals = [tcol.get(i) for i in range(tcol.getSize())]
    rows = []
    for t in times:
        idx = min(range(len(tvals)), key=lambda i: abs(tvals[i] - t))
        data = sto.getStateVector(idx).getData()
        rows.append((t, tvals[idx], idx, {labels[j + 1]: data.get(j) for j in range(data.getSize())}))
    return rows, sto.isInDegrees()


def q_from_ik(coords, values, in_degrees):
    """OpenSim's rule (SimbodyEngine::convertDegreesToRadians): only Rotational coordinates are
    in degrees; coordinates the file lacks keep their defaults."""
    q = []
    for c in coords:
        v = values.get(c.getName(), c.getDefaultValue())
        if in_degrees and c.getName() in values and c.getMotionType() == 1:
            v = math.radians(v)
        q.append(v)
    return q


def walk_poses(kind, coords):
    if kind == "arm":
        return [({"kind": "preset", **p}, [p.get(c.getName(), c.getDefaultValue()) for c in coords])
                for p in ARM_POSES]
    rel, times = (GAIT_IK, GAIT_TIMES) if kind == "gait" else (RUN_IK, RUN_TIMES)
    rows, in_deg = read_ik_rows(DATA / MODELS_DIR / rel, times)
    return [({"kind": "ik", "file": f"{MODELS_DIR}/{rel}", "time_requested": t, "time": tt, "row": idx,
              "in_degrees": bool(in_deg)}, q_from_ik(coords, vals, in_deg))
            for t, tt, idx, vals in rows]


def random_poses(key, coords, is_root_translation, dependent, q_walk, n=2):
    """Uniform in each unlocked, independent coordinate's range; root translations uniform within
    ROOT_TRANSLATION_JITTER of the middle walk pose; locked and dependent ones at default."""
    seed = zlib.crc32(key.encode())
    rng = np.random.default_rng(seed)
    poses = []
    for k in range(n):
        q = []
        for i, c in enumerate(coords):
            if c.getDefaultLocked() or dependent[i]:
                q.append(c.getDefaultValue())
            elif is_root_translation[i]:
                q.append(q_walk[i] + rng.uniform(-ROOT_TRANSLATION_JITTER, ROOT_TRANSLATION_JITTER))
            else:
                q.append(rng.uniform(c.getRangeMin(), c.getRangeMax()))
        poses.append(({"kind": "random", "seed": seed, "draw": k}, q))
    return poses


def assembled_state(model, s0, coords, q):
    s = osim.State(s0)
    for c, v in zip(coords, q):
        c.setValue(s, v, False)
    model.assemble(s)
    model.realizePosition(s)
    return s


def set_direct(model, s, coords, couplers, q):
    """Set q without assembly; dependent coordinates follow their coupler functions exactly.
    Used for the finite differences, where assembly's 1e-10 tolerance would dominate."""
    for c, v in zip(coords, q):
        c.setValue(s, v, False)
    for dep, indep, func, scale, _ in couplers:
        x = osim.Vector(len(indep), 0.0)
        for k, i in enumerate(indep):
            x.set(k, q[i])
        coords[dep].setValue(s, scale * func.calcValue(x), False)
    model.realizePosition(s)


# ----------------------------------------------------------------------------- observations
def observe(model, s, coords, muscles, ma_coords):
    bodies = model.getBodySet()
    markers = model.getMarkerSet()
    cs = model.getCoordinateSet()
    out = {"q": [c.getValue(s) for c in coords], "body_origin": [], "body_rotation": [], "body_com": []}
    for i in range(bodies.getSize()):
        b = bodies.get(i)
        t = b.getTransformInGround(s)
        out["body_origin"].append(vec3(t.p()))
        out["body_rotation"].append(mat33(t.R()))
        out["body_com"].append(vec3(b.findStationLocationInGround(s, b.getMassCenter())))
    out["marker_location"] = [vec3(markers.get(i).getLocationInGround(s)) for i in range(markers.getSize())]
    out["muscle_length"] = [m.getLength(s) for m in muscles]
    out["wrapping_muscles"] = [k for k, m in enumerate(muscles) if wrapping_active(m, s)]
    out["moment_arm"] = [[m.computeMomentArm(s, cs.get(c)) for c in ma_coords[m.getName()]] for m in muscles]
    return out


def wrapping_active(muscle, s) -> bool:
    """True when the current path contains a wrap tangent point (some wrap object is touched)."""
    path = osim.GeometryPath.safeDownCast(muscle.getPath()).getCurrentPath(s)
    return any(path.get(k).getConcreteClassName() == "PathWrapPoint" for k in range(path.getSize()))


def fd_check(model, s, coords, couplers, muscles, ma_coords, obs, pose_name, dependent, acc):
    """Central-difference -dL/dq of OpenSim's own path length for every recorded pair (None for
    dependent coordinates), and its largest difference to computeMomentArm, kept apart for
    muscles that touch a wrap object in this pose (OpenSim's wrap tangent-point forces are not
    exactly the derivative of its wrapped length)."""
    q = obs["q"]
    wrapping = set(obs["wrapping_muscles"])
    r_fd = [[None] * len(ma_coords[m.getName()]) for m in muscles]
    for i, c in enumerate(coords):
        name = c.getName()
        users = [k for k, m in enumerate(muscles) if name in ma_coords[m.getName()]]
        if not users or dependent[i]:
            continue
        qp, qm = list(q), list(q)
        qp[i] += FD_STEP
        qm[i] -= FD_STEP
        set_direct(model, s, coords, couplers, qp)
        lp = [muscles[k].getLength(s) for k in users]
        set_direct(model, s, coords, couplers, qm)
        lm = [muscles[k].getLength(s) for k in users]
        for k, a, b in zip(users, lp, lm):
            j = ma_coords[muscles[k].getName()].index(name)
            r_fd[k][j] = -(a - b) / (2 * FD_STEP)
            r = obs["moment_arm"][k][j]
            bucket = acc["wrapping" if k in wrapping else "not_wrapping"]
            bucket["n_checked"] += 1
            if abs(r_fd[k][j] - r) > bucket["max_abs_err_m"]:
                bucket["max_abs_err_m"] = abs(r_fd[k][j] - r)
                bucket["where"] = {"pose": pose_name, "muscle": muscles[k].getName(), "coordinate": name,
                                   "r_opensim": r, "r_fd": r_fd[k][j]}
    return r_fd


def outside_check(model, s, coords, muscles, ma_coords, locked, wrapping, pose_name, acc):
    """Largest |computeMomentArm| over unlocked coordinates NOT listed for a muscle (listed
    omissions mean exact zeros; OpenSim returns round-off ~1e-16 there, except for muscles touching
    a wrap object, whose MomentArmSolver forces can give spurious values, kept apart)."""
    for k, m in enumerate(muscles):
        listed = set(ma_coords[m.getName()])
        bucket = acc["wrapping" if k in wrapping else "not_wrapping"]
        for c in coords:
            if c.getName() in listed or locked[c.getName()]:
                continue
            r = abs(m.computeMomentArm(s, c))
            if r > bucket["max_abs_m"]:
                bucket["max_abs_m"] = r
                bucket["where"] = {"pose": pose_name, "muscle": m.getName(), "coordinate": c.getName()}


def locked_probe(model, s0, coords):
    """What setValue + assemble does to a locked coordinate."""
    out = []
    for c in coords:
        if not c.getDefaultLocked():
            continue
        s = osim.State(s0)
        v = c.getDefaultValue() + 0.1
        if v > c.getRangeMax():
            v = c.getDefaultValue() - 0.1
        c.setValue(s, v, False)
        after_set = c.getValue(s)
        model.assemble(s)
        out.append({"coordinate": c.getName(), "default": c.getDefaultValue(), "set_to": v,
                    "after_setValue": after_set, "after_assemble": c.getValue(s)})
    return out


def clamp_probe(model, s0, coords, is_root_translation, dependent):
    """What setValue + assemble does to one coordinate set 0.2 beyond its range maximum."""
    for i, c in enumerate(coords):
        if c.getDefaultLocked() or dependent[i] or is_root_translation[i] or c.getMotionType() != 1:
            continue
        s = osim.State(s0)
        v = c.getRangeMax() + 0.2
        c.setValue(s, v, False)
        after_set = c.getValue(s)
        model.assemble(s)
        return {"coordinate": c.getName(), "clamped": bool(c.getDefaultClamped()),
                "model_has_constraints": model.getConstraintSet().getSize() > 0,
                "range": [c.getRangeMin(), c.getRangeMax()], "set_to": v,
                "after_setValue": after_set, "after_assemble": c.getValue(s)}
    return None


def conditional_probe(model, s0, coords, muscles):
    """Length and isActive of the first ConditionalPathPoint found around both ends of its range
    (default pose otherwise). OpenSim's ConditionalPathPoint::isActive is
    range[0] - 1e-5 <= q <= range[1] + 1e-5; the samples straddle that tolerance."""
    for m in muscles:
        pps = osim.GeometryPath.safeDownCast(m.getPath()).getPathPointSet()
        for k in range(pps.getSize()):
            cond = osim.ConditionalPathPoint.safeDownCast(pps.get(k))
            if cond is None:
                continue
            coord = cond.getCoordinate()
            lo, hi = cond.get_range(0), cond.get_range(1)
            samples = []
            for x in (lo - 2e-5, lo - 0.9e-5, lo, hi, hi + 0.9e-5, hi + 2e-5):
                s = osim.State(s0)
                coord.setValue(s, x, False)
                model.realizePosition(s)
                samples.append({"q": x, "length": m.getLength(s), "active": bool(cond.isActive(s))})
            return {"muscle": m.getName(), "path_point": cond.getName(), "coordinate": coord.getName(),
                    "range": [lo, hi], "samples": samples}
    return None


# ----------------------------------------------------------------------------- one model
def model_reference(key: str, rel: str, walk_kind: str) -> dict:
    model = osim.Model(str(DATA / MODELS_DIR / rel))
    s0 = model.initSystem()
    coords = coordinate_list(model)
    names = [c.getName() for c in coords]
    couplers = coupler_list(model, names)
    dependent = [c.isDependent(s0) for c in coords]
    locked = {c.getName(): bool(c.getDefaultLocked()) for c in coords}
    parents = joint_parents(model)
    root_joint = {c.getName(): base_frame_name(c.getJoint().getParentFrame()) == "ground" for c in coords}
    is_root_translation = [root_joint[c.getName()] and c.getMotionType() != 1 for c in coords]
    ms = model.getMuscles()
    muscles = [ms.get(i) for i in range(ms.getSize())]
    ma_coords = {m.getName(): spanned_coordinates(m, parents, couplers, names, locked) for m in muscles}

    doc = {"schema_version": 1, "generator": "scripts/make_model_reference.py",
           "opensim_version": osim.GetVersion(), "model": key, "model_file": f"{MODELS_DIR}/{rel}",
           "units": "SI: m, rad, kg, kg*m^2",
           "gravity": vec3(model.getGravity())}
    doc["coordinates"] = [{
        "name": c.getName(), "joint": c.getJoint().getName(),
        "motion_type": MOTION_TYPES[c.getMotionType()], "default": c.getDefaultValue(),
        "range": [c.getRangeMin(), c.getRangeMax()], "locked": bool(c.getDefaultLocked()),
        "clamped": bool(c.getDefaultClamped()), "dependent": bool(dependent[i])}
        for i, c in enumerate(coords)]
    bodies = model.getBodySet()
    doc["bodies"] = []
    for i in range(bodies.getSize()):
        b = bodies.get(i)
        inertia = b.getInertia()
        parent = parents.get(b.getName(), (None, []))[0]
        doc["bodies"].append({"name": b.getName(), "parent": parent, "mass": b.getMass(),
                              "mass_center": vec3(b.getMassCenter()),
                              "inertia": vec3(inertia.getMoments()) + vec3(inertia.getProducts())})
    markers = model.getMarkerSet()
    doc["markers"] = [{"name": markers.get(i).getName(), "body": base_frame_name(markers.get(i).getParentFrame()),
                       "location": vec3(markers.get(i).get_location())} for i in range(markers.getSize())]
    doc["constraints"] = [{"name": c.getName(), "class": c.getConcreteClassName(),
                           "dependent_coordinate": names[dep],
                           "independent_coordinates": [names[i] for i in indep],
                           "function_xml": xml_of(func), "scale_factor": scale,
                           "enforced": bool(c.get_isEnforced())}
                          for dep, indep, func, scale, c in couplers]
    doc["muscles"] = [{"name": m.getName(), "class": m.getConcreteClassName(),
                       "moment_arm_coordinates": ma_coords[m.getName()]} for m in muscles]

    default_q = [c.getDefaultValue() for c in coords]
    poses = [("default", {"kind": "default"}, default_q)]
    walks = walk_poses(walk_kind, coords)
    poses += [(f"walk{k}", src, q) for k, (src, q) in enumerate(walks)]
    poses += [(f"random{k}", src, q) for k, (src, q) in
              enumerate(random_poses(key, coords, is_root_translation, dependent, walks[1][1]))]

    fd = {"definition": "moment_arm_fd = -dL/dq by central differences (step h) on the assembled "
                        "pose; dependent coordinates follow their CoordinateCouplerConstraint "
                        "exactly; pairs with a dependent coordinate are not checked (null)",
          "h": FD_STEP,
          "not_wrapping": {"n_checked": 0, "max_abs_err_m": 0.0, "where": None},
          "wrapping": {"n_checked": 0, "max_abs_err_m": 0.0, "where": None}}
    outside = {"not_wrapping": {"max_abs_m": 0.0, "where": None},
               "wrapping": {"max_abs_m": 0.0, "where": None}}
    coupler_residual = 0.0
    doc["poses"] = []
    for name, src, q_req in poses:
        s = assembled_state(model, s0, coords, q_req)
        obs = observe(model, s, coords, muscles, ma_coords)
        for dep, indep, func, scale, _ in couplers:
            x = osim.Vector(len(indep), 0.0)
            for k, i in enumerate(indep):
                x.set(k, obs["q"][i])
            coupler_residual = max(coupler_residual, abs(obs["q"][dep] - scale * func.calcValue(x)))
        outside_check(model, s, coords, muscles, ma_coords, locked, set(obs["wrapping_muscles"]), name, outside)
        obs["moment_arm_fd"] = fd_check(model, osim.State(s), coords, couplers, muscles, ma_coords,
                                        obs, name, dependent, fd)
        doc["poses"].append({"name": name, "source": src, "q_requested": q_req, **obs})

    doc["checks"] = {
        "moment_arm_fd": fd,
        "moment_arm_outside_listed": outside,
        "coupler_residual_max": coupler_residual,
        "locked_probe": locked_probe(model, s0, coords),
        "clamp_probe": clamp_probe(model, s0, coords, is_root_translation, dependent),
        "conditional_path_point_boundary": conditional_probe(model, s0, coords, muscles),
    }
    return doc


# ----------------------------------------------------------------------------- functions
def vector(x: float):
    return osim.Vector(1, float(x))


def spline_from(points, cls):
    f = cls()
    for x, y in points:
        f.addPoint(float(x), float(y))
    return f


def sample_points(xs):
    """Knots, midpoints between knots, and points outside the range (extrapolation)."""
    xs = sorted(xs)
    mids = [(a + b) / 2 for a, b in zip(xs[:-1], xs[1:])]
    width = xs[-1] - xs[0]
    outside = [xs[0] - 0.5 * width, xs[0] - 1e-3, xs[-1] + 1e-3, xs[-1] + 0.5 * width]
    return sorted(set(xs + mids + outside))


def evaluate(func, xs):
    max_order = func.getMaxDerivativeOrder()
    entry = {"x": xs, "value": [func.calcValue(vector(x)) for x in xs],
             "d1": [func.calcDerivative(osim.StdVectorInt([0]), vector(x)) for x in xs]}
    if max_order >= 2:
        entry["d2"] = [func.calcDerivative(osim.StdVectorInt([0, 0]), vector(x)) for x in xs]
    return entry


def knots_of(func):
    return [func.getX(i) for i in range(func.getSize())], [func.getY(i) for i in range(func.getSize())]


def owned_clone(func):
    """A clone whose ownership passes to the C++ object it is handed to (MultiplierFunction
    adopts its inner function; without this Python frees it twice at exit)."""
    c = func.clone()
    c.thisown = False
    return c


def model_splines():
    """Real SimmSplines from gait2392 (17-knot MovingPathPoint function with a cluster of knots
    0.00017 apart; knee translation) and subject01's scaled MultiplierFunction(SimmSpline)."""
    g = osim.Model(str(DATA / MODELS_DIR / MODELS["gait2392_thelen2003muscle"][0]))
    pps = osim.GeometryPath.safeDownCast(g.getMuscles().get("rect_fem_r").getPath()).getPathPointSet()
    moving = next(osim.MovingPathPoint.safeDownCast(pps.get(k)) for k in range(pps.getSize())
                  if pps.get(k).getConcreteClassName() == "MovingPathPoint")
    rf_x = osim.SimmSpline.safeDownCast(moving.get_x_location()).clone()
    knee = osim.CustomJoint.safeDownCast(g.getJointSet().get("knee_r"))
    knee_tx = osim.SimmSpline.safeDownCast(knee.getSpatialTransform().getTransformAxis(3).getFunction()).clone()
    sub = osim.Model(str(DATA / MODELS_DIR / MODELS["subject01_simbody"][0]))
    sknee = osim.CustomJoint.safeDownCast(sub.getJointSet().get("knee_r"))
    s_tx = osim.MultiplierFunction.safeDownCast(sknee.getSpatialTransform().getTransformAxis(3).getFunction()).clone()
    return ([("simmspline_gait2392_rect_fem_r_P3_x", rf_x, f"{moving.getName()} x_location, gait2392"),
             ("simmspline_gait2392_knee_r_translation1", knee_tx, "knee_r translation1, gait2392")],
            [("multiplier_subject01_knee_r_translation1", s_tx, "knee_r translation1, subject01_simbody")])


def function_reference() -> dict:
    entries = []

    def add(name, func, params, xs, note=""):
        entries.append({"name": name, "class": func.getConcreteClassName(), "note": note,
                        "params": params, "xml": xml_of(func), **evaluate(func, xs)})

    simm_sets = {
        "simmspline_2": [(-1.0, 0.2), (1.5, -0.4)],
        "simmspline_3": [(-1.0, 0.5), (0.3, -0.2), (1.2, 0.9)],
        "simmspline_4": [(-1.0, 0.1), (-0.2, 0.5), (0.4, -0.3), (1.1, 0.2)],
        "simmspline_5_uneven": [(0.0, 0.0), (0.05, 0.3), (0.5, 0.2), (0.6, -0.4), (2.0, 1.0)],
    }
    for name, pts in simm_sets.items():
        f = spline_from(pts, osim.SimmSpline)
        x, y = knots_of(f)
        add(name, f, {"x": x, "y": y}, sample_points(x))
    real_splines, real_multipliers = model_splines()
    for name, f, note in real_splines:
        x, y = knots_of(f)
        add(name, f, {"x": x, "y": y}, sample_points(x), note)

    pl = spline_from([(-1.0, 0.0), (0.0, 1.0), (0.5, 0.5), (2.0, 2.0)], osim.PiecewiseLinearFunction)
    x, y = knots_of(pl)
    add("piecewise_linear_4", pl, {"x": x, "y": y}, sample_points(x),
        "d1 at a knot is the slope of the segment to its right (last knot: last segment)")

    lin = osim.LinearFunction(1.7, -0.3)
    add("linear", lin, {"slope": lin.getSlope(), "intercept": lin.getIntercept()}, [-2.0, -0.5, 0.0, 0.7, 3.0],
        "XML <coefficients> is 'slope intercept'")

    coeffs = [0.5, -1.0, 2.0, 0.25]
    poly = osim.PolynomialFunction()
    cv = osim.Vector(len(coeffs), 0.0)
    for i, c in enumerate(coeffs):
        cv.set(i, c)
    poly.setCoefficients(cv)
    xs = [-2.0, -0.5, 0.0, 0.7, 3.0]
    highest_first = all(abs(poly.calcValue(vector(x)) - np.polyval(coeffs, x)) < 1e-12 for x in xs)
    lowest_first = all(abs(poly.calcValue(vector(x)) - np.polyval(coeffs[::-1], x)) < 1e-12 for x in xs)
    add("polynomial_cubic", poly, {"coefficients": coeffs,
                                   "order": "highest_first" if highest_first else
                                   ("lowest_first" if lowest_first else "unknown")}, xs,
        "value = sum_i c[i] * x**(n-1-i), as numpy.polyval" if highest_first else "")

    const = osim.Constant(0.42)
    add("constant", const, {"value": const.getValue()}, [-1.0, 0.0, 2.5])

    inner = spline_from(simm_sets["simmspline_4"], osim.SimmSpline)
    mult = osim.MultiplierFunction(owned_clone(inner), 1.3)
    x, y = knots_of(inner)
    add("multiplier_simmspline_4", mult, {"scale": mult.getScale(), "function": "simmspline_4"}, sample_points(x))
    for name, f, note in real_multipliers:
        inner = osim.SimmSpline.safeDownCast(f.getFunction())
        x, y = knots_of(inner)
        add(name, f, {"scale": f.getScale(), "function": {"class": "SimmSpline", "x": x, "y": y}},
            sample_points(x), note)
    lin_mult = osim.MultiplierFunction(owned_clone(lin), 1.05)
    add("multiplier_linear", lin_mult, {"scale": lin_mult.getScale(), "function": "linear"}, [-2.0, 0.0, 0.7, 3.0])

    return {"schema_version": 1, "generator": "scripts/make_model_reference.py",
            "opensim_version": osim.GetVersion(), "functions": entries,
            "xml_probe": xml_probe(), "motion_type_probe": motion_type_probe()}


# ----------------------------------------------------------------------------- XML probes
AXES = ("1 0 0", "0 1 0", "0 0 1") * 2
AXIS_NAMES = ("rotation1", "rotation2", "rotation3", "translation1", "translation2", "translation3")
ZERO = "<Constant><value>0</value></Constant>"


def probe_model_xml(func_xml: str, axis: int) -> str:
    """A one-body model: ground --CustomJoint(q)--> b, q driving only TransformAxis `axis`."""
    ax = "".join(
        f'<TransformAxis name="{n}"><coordinates>{"q" if i == axis else ""}</coordinates>'
        f'<axis>{AXES[i]}</axis>{func_xml if i == axis else ZERO}</TransformAxis>'
        for i, n in enumerate(AXIS_NAMES))
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><Model name="probe"><gravity>0 -9.80665 0</gravity>
<BodySet name="bodyset"><objects><Body name="b"><mass>1</mass><mass_center>0 0 0</mass_center>
<inertia>0.1 0.1 0.1 0 0 0</inertia></Body></objects></BodySet>
<JointSet name="jointset"><objects><CustomJoint name="j">
<socket_parent_frame>/ground</socket_parent_frame><socket_child_frame>/bodyset/b</socket_child_frame>
<coordinates><Coordinate name="q"><default_value>0</default_value><range>-10 10</range>
<clamped>false</clamped><locked>false</locked></Coordinate></coordinates>
<SpatialTransform>{ax}</SpatialTransform></CustomJoint></objects></JointSet>
</Model></OpenSimDocument>
"""


def load_probe(func_xml: str, axis: int):
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "probe.osim")
        Path(path).write_text(probe_model_xml(func_xml, axis))
        model = osim.Model(path)
        state = model.initSystem()
    return model, state


def xml_probe() -> dict:
    """NaturalCubicSpline is not a Python class in 4.6; read it through a model's TransformAxis
    and compare the body's x position with SimmSpline's value on the same knots."""
    x = [-1.0, -0.2, 0.4, 1.1]
    y = [0.1, 0.5, -0.3, 0.2]
    xs = sample_points(x)
    ref = spline_from(list(zip(x, y)), osim.SimmSpline)
    knots = f"<x>{' '.join(map(repr, x))}</x><y>{' '.join(map(repr, y))}</y>"
    out = {"knots": {"x": x, "y": y}, "x": xs,
           "simmspline_value": [ref.calcValue(vector(v)) for v in xs], "results": []}
    for cls in ("NaturalCubicSpline", "natCubicSpline", "SimmSpline"):
        model, state = load_probe(f"<{cls}>{knots}</{cls}>", 3)
        joint = osim.CustomJoint.safeDownCast(model.getJointSet().get(0))
        func = joint.getSpatialTransform().getTransformAxis(3).getFunction()
        coord = model.getCoordinateSet().get(0)
        body = model.getBodySet().get(0)
        pos = []
        for v in xs:
            coord.setValue(state, v, False)
            model.realizePosition(state)
            pos.append(body.getPositionInGround(state).get(0))
        out["results"].append({
            "xml_class": cls, "loaded_as": func.getConcreteClassName(), "body_x": pos,
            "max_abs_diff_to_simmspline": max(abs(a - b) for a, b in zip(pos, out["simmspline_value"]))})
    out["finding"] = ("OpenSim 4.6 has no NaturalCubicSpline class: osimCommon registers "
                      "renameType('NaturalCubicSpline'/'natCubicSpline' -> 'SimmSpline'), so such XML "
                      "is read and evaluated as a SimmSpline (identical values, see results).")
    return out


def motion_type_probe() -> list[dict]:
    """Motion type CustomJoint gives a coordinate that drives one axis through a function."""
    funcs = {
        "LinearFunction(1,0)": "<LinearFunction><coefficients>1 0</coefficients></LinearFunction>",
        "LinearFunction(-1,0)": "<LinearFunction><coefficients>-1 0</coefficients></LinearFunction>",
        "LinearFunction(1,0.5)": "<LinearFunction><coefficients>1 0.5</coefficients></LinearFunction>",
        "LinearFunction(2,0)": "<LinearFunction><coefficients>2 0</coefficients></LinearFunction>",
        "MultiplierFunction(LinearFunction(1,0),1.05)":
            "<MultiplierFunction><function><LinearFunction><coefficients>1 0</coefficients>"
            "</LinearFunction></function><scale>1.05</scale></MultiplierFunction>",
        "SimmSpline": "<SimmSpline><x>-1 0 1</x><y>-1 0 1</y></SimmSpline>",
        "Constant(1)": "<Constant><value>1</value></Constant>",
    }
    out = []
    for axis in (0, 3):
        for label, fx in funcs.items():
            model, _ = load_probe(fx, axis)
            out.append({"axis": AXIS_NAMES[axis], "function": label,
                        "motion_type": MOTION_TYPES[model.getCoordinateSet().get(0).getMotionType()]})
    return out


# ----------------------------------------------------------------------------- README
README = """# OpenSim 4.6 reference files

Generated by `scripts/make_model_reference.py` (run it with `/work/osimenv/bin/python`); do not
edit by hand. All values SI (m, rad, kg, kg m^2), floats rounded to 12 significant digits.
See the script's docstring and the lead's report for the full schema; in short:

`<model>.json`: `coordinates`, `bodies`, `markers`, `constraints`, `muscles` (lists in OpenSim's
CoordinateSet / BodySet / MarkerSet / getMuscles order) and `poses` (`default`, `walk0..2`,
`random0..1`). Per pose: `q_requested` (what was passed to `Coordinate.setValue`), `q` (after
`Model.assemble`; use this as the input), `body_origin` / `body_com` `(n_bodies, 3)` in ground,
`body_rotation` `(n_bodies, 3, 3)` with v_ground = R @ v_body, `marker_location`
`(n_markers, 3)`, `muscle_length` `(n_muscles,)`, `moment_arm[i][j]` = computeMomentArm of
muscle i about `muscles[i].moment_arm_coordinates[j]` and `moment_arm_fd[i][j]` = -dL/dq of
OpenSim's getLength by central differences (null for dependent coordinates); any other unlocked
coordinate has moment arm 0 (checked: `checks.moment_arm_outside_listed`). Locked coordinates
have no moment arms. `wrapping_muscles` lists the muscles touching a wrap object in that pose:
for them computeMomentArm is NOT -dL/dq (up to 1.8e-2 m off in Rajagopal2016); compare a
derivative of the length with `moment_arm_fd` there.

`functions.json`: per function `x`, `value`, `d1` (and `d2` where OpenSim provides it), its
`params` and OpenSim's `xml`; `xml_probe` (NaturalCubicSpline) and `motion_type_probe`.
"""


def main() -> None:
    osim.Logger.setLevelString("error")
    osim.Logger.removeFileSink()
    OUT.mkdir(parents=True, exist_ok=True)
    for key, (rel, walk_kind) in MODELS.items():
        doc = model_reference(key, rel, walk_kind)
        path = OUT / f"{key}.json"
        dump_json(path, doc)
        fd = doc["checks"]["moment_arm_fd"]
        nw, w = fd["not_wrapping"], fd["wrapping"]
        print(f"{path.relative_to(ROOT)}: {path.stat().st_size / 1024:.0f} KiB; |r - r_fd| max "
              f"{nw['max_abs_err_m']:.1e} m over {nw['n_checked']} pairs without wrapping, "
              f"{w['max_abs_err_m']:.1e} m over {w['n_checked']} wrapping; outside-listed max "
              f"{doc['checks']['moment_arm_outside_listed']['not_wrapping']['max_abs_m']:.1e} / "
              f"{doc['checks']['moment_arm_outside_listed']['wrapping']['max_abs_m']:.1e} wrapping")
    path = OUT / "functions.json"
    dump_json(path, function_reference())
    (OUT / "README.md").write_text(README)
    print(f"{path.relative_to(ROOT)}: {path.stat().st_size / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
