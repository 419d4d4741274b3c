"""Generate OpenSim 4.6 reference values for muscle-path wrapping (tests/test_wrap.py).

What: musculotendon path lengths, moment arms, path-point positions and wrap-object frames in
ground, computed by OpenSim 4.6 for
  - synthetic models: ground + one body on a PinJoint, PathActuators whose paths wrap over
    WrapCylinder / WrapSphere / WrapEllipsoid objects with every kind of quadrant, PathWrap
    ranges and methods, a ConditionalPathPoint, an inactive wrap object and multi-wrap paths,
    swept over the joint angle (lengths also at q +- 1e-5 for finite differences);
  - arm26 (all muscles with PathWraps) at 10 poses of r_shoulder_elev / r_elbow_flex, with the
    path points also at +-1e-4 rad of each coordinate for finite-difference moment arms;
  - Rajagopal2016, a few cylinder-wrapping muscles at a few poses.
Wrap-object parameters are read back from OpenSim (not from our parser) and stored with them.

How: /work/osimenv/bin/python scripts/make_wrap_reference.py
     (reads the models under $TORCHMSK_DATA, default /work/shared/data; writes
     tests/data/wrap_reference.json). Deterministic: no random numbers.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import opensim as osim

osim.Logger.setLevelString("error")

DATA = Path(os.environ.get("TORCHMSK_DATA", "/work/shared/data"))
OUT = Path(__file__).resolve().parents[1] / "tests" / "data" / "wrap_reference.json"
FD_STEP = 1e-4  # real models: coordinate step of the recorded +-h path points
SYN_FD_STEP = 1e-5  # synthetic models: step of the recorded +-h lengths


def vec(v) -> list[float]:
    return [float(v.get(i)) for i in range(3)]


def rounded(x):
    """15 significant digits: well below the 1e-6 m length checks, and a smaller file."""
    if isinstance(x, float):
        return float(f"{x:.15g}")
    if isinstance(x, list):
        return [rounded(y) for y in x]
    if isinstance(x, dict):
        return {k: rounded(v) for k, v in x.items()}
    return x


def transform(frame, state) -> tuple[list[list[float]], list[float]]:
    X = frame.getTransformInGround(state)
    R = [[float(X.R().get(i, j)) for j in range(3)] for i in range(3)]
    return R, vec(X.p())


def wrap_object_record(wo, body: str) -> dict:
    kind = wo.getConcreteClassName()
    rec = dict(name=wo.getName(), kind=kind, frame=body, quadrant=wo.get_quadrant(),
               active=bool(wo.get_active()), xyz_body_rotation=vec(wo.get_xyz_body_rotation()),
               translation=vec(wo.get_translation()), radius=0.0, length=0.0,
               dimensions=[0.0, 0.0, 0.0])
    if kind == "WrapCylinder":
        c = osim.WrapCylinder.safeDownCast(wo)
        rec.update(radius=c.get_radius(), length=c.get_length())
    elif kind == "WrapSphere":
        rec.update(radius=osim.WrapSphere.safeDownCast(wo).get_radius())
    elif kind == "WrapEllipsoid":
        rec.update(dimensions=vec(osim.WrapEllipsoid.safeDownCast(wo).get_dimensions()))
    return rec


def collect_objects(model) -> list[dict]:
    objs = []
    for frame in [model.getGround()] + [model.getBodySet().get(i)
                                        for i in range(model.getBodySet().getSize())]:
        ws = frame.getWrapObjectSet()
        for k in range(ws.getSize()):
            objs.append(wrap_object_record(ws.get(k), frame.getName()))
    return objs


def wrap_object_frames(model, objects, state):
    """Each wrap object's frame in ground: its body's pose composed with WrapObject's pose."""
    Rs, ps = [], []
    for rec in objects:
        frame = (model.getGround() if rec["frame"] == model.getGround().getName()
                 else model.getBodySet().get(rec["frame"]))
        wo = frame.getWrapObject(rec["name"])
        Xo = frame.getTransformInGround(state).compose(wo.getTransform())
        Rs.append([[float(Xo.R().get(i, j)) for j in range(3)] for i in range(3)])
        ps.append(vec(Xo.p()))
    return Rs, ps


def path_record(force) -> dict:
    path = force.getGeometryPath()
    pps = path.getPathPointSet()
    points = []
    for k in range(pps.getSize()):
        pt = pps.get(k)
        points.append(dict(name=pt.getName(), kind=pt.getConcreteClassName(),
                           frame=pt.getParentFrame().getName()))
    wraps = []
    ws = path.getWrapSet()
    for k in range(ws.getSize()):
        pw = ws.get(k)
        wraps.append(dict(object=pw.getWrapObjectName(), range=[pw.get_range(0), pw.get_range(1)],
                          method=pw.get_method()))
    return dict(name=force.getName(), points=points, wraps=wraps)


def path_state(force, state) -> tuple[list[list[float]], list[bool]]:
    pps = force.getGeometryPath().getPathPointSet()
    pts, act = [], []
    for k in range(pps.getSize()):
        pt = pps.get(k)
        pts.append(vec(pt.getLocationInGround(state)))
        act.append(bool(pt.isActive(state)))
    return pts, act


# --------------------------------------------------------------------------------------------
# synthetic pin-joint models
# --------------------------------------------------------------------------------------------
PIN_PARENT_LOCATION = [0.01, -0.02, 0.005]
PIN_PARENT_ORIENTATION = [0.2, -0.1, 0.05]


def make_object(kind, name, radius=0.0, length=0.0, dims=(0.0, 0.0, 0.0), quadrant="all",
                rot=(0.0, 0.0, 0.0), tr=(0.0, 0.0, 0.0), active=True):
    if kind == "cyl":
        w = osim.WrapCylinder()
        w.set_radius(radius)
        w.set_length(length)
    elif kind == "sph":
        w = osim.WrapSphere()
        w.set_radius(radius)
    else:
        w = osim.WrapEllipsoid()
        w.set_dimensions(osim.Vec3(*dims))
    w.setName(name)
    w.set_quadrant(quadrant)
    w.set_xyz_body_rotation(osim.Vec3(*rot))
    w.set_translation(osim.Vec3(*tr))
    w.set_active(active)
    return w


# Most objects sit on the joint axis (ground objects posed like the joint's parent frame, arm
# objects at the arm's origin), so that the paths wrap over a wide range of joint angles.
AXIS = dict(rot=tuple(PIN_PARENT_ORIENTATION), tr=tuple(PIN_PARENT_LOCATION))

# (name, on-body ('ground'/'arm'), kind, params)
SYN_OBJECTS = [
    ("cyl_all", "ground", "cyl", dict(radius=0.04, length=0.2, **AXIS)),
    ("cyl_px", "arm", "cyl", dict(radius=0.035, length=0.15, quadrant="x", rot=(0.05, -0.03, 0.3))),
    ("cyl_ny", "ground", "cyl", dict(radius=0.045, length=0.2, quadrant="-y", **AXIS)),
    ("cyl_short", "ground", "cyl", dict(radius=0.04, length=0.03, rot=AXIS["rot"],
                                        tr=(0.01, -0.02, 0.035))),
    ("cyl_z", "arm", "cyl", dict(radius=0.03, length=0.2, quadrant="-z", rot=(0.1, 0.2, 0.0))),
    ("sph_all", "arm", "sph", dict(radius=0.045, tr=(0.004, -0.003, 0.002))),
    ("sph_py", "ground", "sph", dict(radius=0.04, quadrant="+y", **AXIS)),
    ("sph_nx", "ground", "sph", dict(radius=0.042, quadrant="-x", **AXIS)),
    ("sph_in", "arm", "sph", dict(radius=0.03, tr=(0.08, 0.0, 0.0))),
    ("ell_all", "ground", "ell", dict(dims=(0.05, 0.04, 0.06), rot=(0.3, -0.2, 0.5),
                                      tr=AXIS["tr"])),
    ("ell_nx", "arm", "ell", dict(dims=(0.045, 0.035, 0.05), quadrant="-x", rot=(-0.2, 0.1, 0.0))),
    ("ell_py", "ground", "ell", dict(dims=(0.04, 0.05, 0.045), quadrant="y", rot=(0.1, 0.4, -0.3),
                                     tr=AXIS["tr"])),
    ("cyl_off", "ground", "cyl", dict(radius=0.04, length=0.2, active=False, **AXIS)),
    ("cyl_a", "ground", "cyl", dict(radius=0.025, length=0.2, quadrant="-x", **AXIS)),
    ("cyl_b", "arm", "cyl", dict(radius=0.012, length=0.2, rot=(0.05, -0.04, 0.0),
                                 tr=(0.06, 0.0, 0.0))),
    ("ell_m", "arm", "ell", dict(dims=(0.02, 0.015, 0.03), tr=(0.11, 0.01, 0.0))),
]


def ground_point(radius: float, angle: float, height: float) -> tuple[float, float, float]:
    """A ground point at a given radius, angle and height in the joint's parent frame."""
    R = osim.Rotation(osim.BodyRotationSequence,
                      PIN_PARENT_ORIENTATION[0], osim.CoordinateAxis(0),
                      PIN_PARENT_ORIENTATION[1], osim.CoordinateAxis(1),
                      PIN_PARENT_ORIENTATION[2], osim.CoordinateAxis(2))
    local = osim.Vec3(radius * math.cos(angle), radius * math.sin(angle), height)
    g = R.multiply(local)
    return tuple(float(g.get(i)) + PIN_PARENT_LOCATION[i] for i in range(3))


def arm_point(radius: float, angle: float, height: float) -> tuple[float, float, float]:
    return (radius * math.cos(angle), radius * math.sin(angle), height)


def two_point(name, ground, arm, *wraps):
    """A muscle from ground_point(*ground) to arm_point(*arm) over the given PathWraps."""
    return (name, [("ground", ground_point(*ground)), ("arm", arm_point(*arm))], list(wraps))


# muscles: (name, [(frame, location[, conditional range])], [(object, range[, method])])
SYN_MUSCLES = [
    two_point("m_cyl_all", (0.08, 1.6, 0.03), (0.08, 0.0, -0.02), ("cyl_all", (-1, -1))),
    two_point("m_cyl_px", (0.07, 1.4, -0.01), (0.075, 0.2, 0.02), ("cyl_px", (-1, -1))),
    two_point("m_cyl_ny", (0.08, 2.0, 0.02), (0.08, -0.3, -0.015), ("cyl_ny", (-1, -1))),
    two_point("m_cyl_short", (0.08, 1.5, 0.06), (0.08, 0.0, -0.02), ("cyl_short", (-1, -1))),
    two_point("m_cyl_z", (0.07, 1.0, 0.02), (0.07, 0.5, -0.03), ("cyl_z", (-1, -1))),
    two_point("m_sph_all", (0.08, 1.5, 0.01), (0.08, 0.1, -0.01), ("sph_all", (-1, -1))),
    two_point("m_sph_py", (0.075, 0.3, 0.01), (0.08, 1.7, 0.02), ("sph_py", (-1, -1))),
    two_point("m_sph_nx", (0.08, 1.2, -0.005), (0.07, -0.4, 0.01), ("sph_nx", (-1, -1))),
    two_point("m_sph_in", (0.085, 0.0, 0.005), (0.09, 2.5, 0.0), ("sph_in", (-1, -1))),
    two_point("m_ell_all", (0.09, 1.5, 0.02), (0.09, 0.0, -0.01), ("ell_all", (-1, -1))),
    two_point("m_ell_nx", (0.08, 1.3, -0.02), (0.085, 0.3, 0.015), ("ell_nx", (-1, -1))),
    two_point("m_ell_py", (0.085, 0.2, 0.005), (0.08, 1.9, -0.01), ("ell_py", (-1, -1))),
    ("m_range", [("ground", ground_point(0.14, 1.7, 0.0)),
                 ("ground", ground_point(0.08, 1.6, 0.02)),
                 ("arm", arm_point(0.08, 0.0, -0.02)), ("arm", arm_point(0.14, 0.1, 0.0))],
     [("cyl_all", (2, 3))]),
    ("m_conditional", [("ground", ground_point(0.09, 1.6, 0.02)),
                       ("arm", arm_point(0.08, 2.8, 0.01), (-1.0, 0.6)),
                       ("arm", arm_point(0.08, 0.0, -0.01))],
     [("cyl_all", (2, 3))]),
    two_point("m_ell_midpoint", (0.09, 1.5, 0.02), (0.09, 0.0, -0.01),
              ("ell_all", (-1, -1), "midpoint")),
    two_point("m_swap", (0.085, 0.0, 0.005), (0.09, 2.5, 0.0),
              ("cyl_short", (-1, -1)), ("sph_in", (-1, -1))),
    two_point("m_inactive", (0.08, 1.6, 0.0), (0.08, 0.0, 0.0), ("cyl_off", (-1, -1))),
    ("m_multi", [("ground", ground_point(0.12, 1.2, 0.01)), ("arm", (0.09, 0.035, 0.004)),
                 ("arm", (0.17, 0.0, -0.01))],
     [("cyl_a", (-1, -1)), ("ell_m", (-1, -1)), ("cyl_b", (-1, -1))]),
    ("m_two_cyl", [("ground", ground_point(0.12, 1.5, 0.015)), ("arm", (0.15, 0.0, -0.01))],
     [("cyl_a", (-1, -1)), ("cyl_b", (-1, -1))]),
]

SYN_Q = [-math.pi + 0.25 + k * (2 * math.pi - 0.5) / 30 for k in range(31)]


def build_pin_model():
    model = osim.Model()
    model.setName("wrap_reference_pin")
    arm = osim.Body("arm", 1.0, osim.Vec3(0), osim.Inertia(0.01, 0.01, 0.01))
    model.addBody(arm)
    joint = osim.PinJoint("pin", model.getGround(), osim.Vec3(*PIN_PARENT_LOCATION),
                          osim.Vec3(*PIN_PARENT_ORIENTATION), arm, osim.Vec3(0), osim.Vec3(0))
    joint.updCoordinate().setName("q")
    joint.updCoordinate().setRangeMin(-10)
    joint.updCoordinate().setRangeMax(10)
    model.addJoint(joint)
    frames = {"ground": model.getGround(), "arm": arm}
    objects = {}
    for name, body, kind, params in SYN_OBJECTS:
        w = make_object(kind, name, **params)
        frames[body].addWrapObject(w)
        objects[name] = w
    for name, points, wraps in SYN_MUSCLES:
        act = osim.PathActuator()
        act.setName(name)
        act.setOptimalForce(1.0)
        path = act.updGeometryPath()
        for k, spec in enumerate(points):
            frame, loc = frames[spec[0]], osim.Vec3(*spec[1])
            if len(spec) == 3:
                cp = osim.ConditionalPathPoint()
                cp.setName(f"{name}-P{k + 1}")
                cp.setParentFrame(frame)
                cp.setLocation(loc)
                cp.setCoordinate(joint.getCoordinate())
                cp.setRangeMin(spec[2][0])
                cp.setRangeMax(spec[2][1])
                path.updPathPointSet().adoptAndAppend(cp)
            else:
                path.appendNewPathPoint(f"{name}-P{k + 1}", frame, loc)
        model.addForce(act)
        for obj, rng, *method in wraps:
            path.addPathWrap(objects[obj])
            pw = path.getWrapSet().get(path.getWrapSet().getSize() - 1)
            pw.set_range(0, rng[0])
            pw.set_range(1, rng[1])
            if method:
                pw.set_method(method[0])
    model.finalizeConnections()
    return model


def synthetic_reference() -> dict:
    model = build_pin_model()
    state = model.initSystem()
    coord = model.getCoordinateSet().get("q")
    objects = collect_objects(model)
    forces = [model.getForceSet().get(name) for name, _, _ in SYN_MUSCLES]
    actuators = [osim.PathActuator.safeDownCast(f) for f in forces]
    muscles = [path_record(a) for a in actuators]
    for rec, (_, points, _) in zip(muscles, SYN_MUSCLES):
        for pt, spec in zip(rec["points"], points):
            pt["location"] = list(spec[1])
            if len(spec) == 3:
                pt["active_range"] = list(spec[2])
    frames = []
    for q in SYN_Q:
        fd_length = []
        for delta in (SYN_FD_STEP, -SYN_FD_STEP):
            coord.setValue(state, q + delta)
            model.realizePosition(state)
            fd_length.append([a.getLength(state) for a in actuators])
        coord.setValue(state, q)
        model.realizePosition(state)
        Rs, ps = wrap_object_frames(model, objects, state)
        pts, act = zip(*[path_state(a, state) for a in actuators])
        frames.append(dict(q=q, points=list(pts), active=list(act), object_R=Rs, object_p=ps,
                           length=[a.getLength(state) for a in actuators],
                           moment_arm=[a.computeMomentArm(state, coord) for a in actuators],
                           length_plus=fd_length[0], length_minus=fd_length[1]))
    return dict(joint=dict(parent_location=PIN_PARENT_LOCATION,
                           parent_orientation=PIN_PARENT_ORIENTATION), fd_step=SYN_FD_STEP,
                objects=objects, muscles=muscles, frames=frames)


# --------------------------------------------------------------------------------------------
# real models
# --------------------------------------------------------------------------------------------
def real_reference(model_file: Path, muscle_names, poses, fd_coords=()) -> dict:
    model = osim.Model(str(model_file))
    state = model.initSystem()
    objects = collect_objects(model)
    muscles = [model.getMuscles().get(n) for n in muscle_names]
    records = [path_record(m) for m in muscles]
    cs = model.getCoordinateSet()

    def snapshot():
        model.realizePosition(state)
        Rs, ps = wrap_object_frames(model, objects, state)
        pts, act = zip(*[path_state(m, state) for m in muscles])
        return dict(points=list(pts), active=list(act), object_R=Rs, object_p=ps,
                    length=[m.getLength(state) for m in muscles])

    frames = []
    for pose in poses:
        for name, value in pose.items():
            cs.get(name).setValue(state, value, False)
        model.assemble(state)
        frame = snapshot()
        frame["pose"] = pose
        frame["moment_arm"] = {c: [m.computeMomentArm(state, cs.get(c)) for m in muscles]
                               for c in fd_coords}
        fd = {}
        for c in fd_coords:
            value = cs.get(c).getValue(state)
            sides = []
            for delta in (FD_STEP, -FD_STEP):
                cs.get(c).setValue(state, value + delta, False)
                snap = snapshot()
                sides.append(snap)
            cs.get(c).setValue(state, value, False)
            fd[c] = sides
        if fd:
            frame["fd"] = fd
        frames.append(frame)
    return dict(model=str(model_file.relative_to(DATA)), objects=objects, muscles=records,
                frames=frames, fd_step=FD_STEP)


def arm26_reference() -> dict:
    path = DATA / "opensim-models" / "Models" / "Arm26" / "arm26.osim"
    names = ["TRIlong", "TRIlat", "TRImed", "BIClong", "BRA"]
    poses = [dict(r_shoulder_elev=sh, r_elbow_flex=el)
             for sh, el in [(-0.5, 0.0), (0.0, 0.0), (0.3, 0.4), (0.6, 1.0), (1.0, 1.6),
                            (1.4, 2.2), (2.0, 0.3), (-0.3, 1.2), (0.8, 2.5), (1.6, 0.8)]]
    return real_reference(path, names, poses, fd_coords=("r_shoulder_elev", "r_elbow_flex"))


def rajagopal_reference() -> dict:
    path = DATA / "opensim-models" / "Models" / "Rajagopal" / "Rajagopal2016.osim"
    names = ["gasmed_r", "gaslat_r", "psoas_r", "vaslat_r", "semiten_r", "glmax1_r", "grac_r",
             "addmagIsch_r"]
    poses = [dict(hip_flexion_r=h, knee_angle_r=k, ankle_angle_r=a, hip_adduction_r=d)
             for h, k, a, d in [(0.0, 0.0, 0.0, 0.0), (0.6, 0.8, 0.2, -0.1),
                                (1.2, 1.6, -0.3, 0.15), (-0.3, 0.3, 0.35, 0.05),
                                (0.9, 2.0, 0.0, -0.2)]]
    return real_reference(path, names, poses)


def main() -> None:
    ref = dict(opensim_version=osim.GetVersionAndDate(), synthetic=synthetic_reference(),
               arm26=arm26_reference(), rajagopal=rajagopal_reference())
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(rounded(ref), separators=(",", ":")))
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e3:.0f} kB)")


if __name__ == "__main__":
    main()
