"""Reader of OpenSim 4 ``.osim`` model files into a :class:`~torchmsk.model.spec.ModelSpec`.

Plain Python, no torch. It understands what the OpenSim models of the field use (gait2392,
Rajagopal2016, Hamner2010, arm26 and their kin): bodies, ``CustomJoint`` with a ``SpatialTransform``
and every joint type that is a special case of one (Pin, Slider, Universal, Gimbal, Ball, Free,
Planar, Weld), coordinates, ``CoordinateCouplerConstraint``, markers, muscles with geometry paths
(PathPoint, ConditionalPathPoint, MovingPathPoint) and wrap objects (cylinder, sphere, ellipsoid),
coordinate/point/torque actuators.

Every element is either *understood*, *known and irrelevant* to what torchmsk computes (display
geometry, controllers, probes — listed in ``spec.ignored``), or *unknown*. An unknown element is a
:class:`~torchmsk.errors.ModelError` naming it and its line, unless the caller lists its tag in
``skip=`` (or passes ``skip_unknown=True``); skipped elements are listed in ``spec.skipped``, so a
model is never silently wrong.

The package: ``reader`` (the reader's state, unknown-element policy, frames, functions, meshes,
wrap objects, bodies), ``joints`` (joints and coordinates), ``forces`` (paths, muscles, actuators,
markers, couplers) and, here, the model as a whole.
"""
from __future__ import annotations

import os
from collections.abc import Iterable

from ...errors import ModelError
from ...io.xmltree import Node, parse_xml
from ..spec import CoordinateSpec, FrameRef, JointSpec, ModelSpec
from .forces import _Forces
from .joints import _Joints
from .reader import ACTUATOR_TYPES, JOINT_TYPES, MUSCLE_TYPES, _ReaderBase, body_fixed_xyz

__all__ = ["read_osim", "MUSCLE_TYPES", "JOINT_TYPES", "body_fixed_xyz"]


class _Reader(_Joints, _Forces, _ReaderBase):
    """Reads one ``.osim`` file's elements into spec records (one instance per file)."""


def read_osim(path: str | os.PathLike, *, skip: Iterable[str] = (), skip_unknown: bool = False
              ) -> ModelSpec:
    """Read an OpenSim 4 ``.osim`` file.

    Args:
        path: the model file.
        skip: element tags (e.g. ``"CoordinateLimitForce"``) to leave out instead of failing.
        skip_unknown: leave out every element torchmsk does not understand (each is listed in
            ``spec.skipped``).
    """
    path = os.fspath(path)
    root = parse_xml(path)
    if root.tag != "OpenSimDocument":
        raise root.error("not an OpenSim document (root element is not <OpenSimDocument>)")
    try:
        version = int(root.attrib.get("Version", "0") or 0)
    except ValueError:
        raise root.error(f"Version={root.attrib['Version']!r} is not a number") from None
    if version < 40000:
        raise root.error(f"OpenSim document version {version} (OpenSim 3.x format); open the model "
                         f"in OpenSim 4 and save it to convert it to the 4.0 format torchmsk reads")
    mnode = root.find("Model")
    if mnode is None:
        raise root.error("no <Model> element")
    r = _Reader(path, skip, skip_unknown)
    try:
        spec = _read_model(r, root, mnode)
    except ModelError as e:
        raise (r.unknown_error(after=e) or e) from None
    error = r.unknown_error()
    if error is not None:
        raise error
    return spec


def _read_model(r: _Reader, root: Node, mnode: Node) -> ModelSpec:
    path = r.path
    model_known = {"Ground", "gravity", "credits", "publications", "length_units", "force_units",
                   "BodySet", "JointSet", "ConstraintSet", "ForceSet", "MarkerSet",
                   "ContactGeometrySet", "ControllerSet", "ProbeSet", "ComponentSet", "defaults",
                   "assembly_accuracy", "ModelVisualPreferences", "WrapObjectSet"}
    r.check_children(mnode, model_known)
    for tag, unit in (("length_units", "meters"), ("force_units", "N")):
        value = (mnode.child_text(tag) or unit).strip()
        if value.lower() not in (unit.lower(), "m" if unit == "meters" else "newtons", "newton"):
            raise mnode.find(tag).error(f"<{tag}> is {value!r}; torchmsk needs {unit}")
    for tag in ("ContactGeometrySet", "ControllerSet", "ProbeSet"):
        n = len(r.objects(mnode.find(tag)))
        if n:
            r.ignored.append(f"{tag}: {n} object(s) (not used by kinematics, paths or inverse dynamics)")
    if mnode.find("defaults") is not None:
        r.ignored.append("<defaults> (OpenSim 3.x default objects)")

    # bodies first: frames refer to them by path
    body_nodes = r.objects(mnode.find("BodySet"))
    for b in body_nodes:
        if b.tag != "Body":
            r.unknown(b, "body")
    body_nodes = [b for b in body_nodes if b.tag == "Body"]
    names = [b.name for b in body_nodes]
    dup = {n for n in names if names.count(n) > 1}
    if dup or "ground" in names:
        raise mnode.error(f"duplicate body names {sorted(dup | ({'ground'} & set(names)))}")
    r.bodies = set(names)
    bodies = [r.body(b) for b in body_nodes]
    ground = mnode.find("Ground")
    if ground is not None:
        r.check_children(ground, {"WrapObjectSet", "components"})
        if ground.find("components") is not None:
            r.components(ground.find("components"), "/ground")
    for b in body_nodes:
        if b.find("components") is not None:
            r.components(b.find("components"), f"/bodyset/{b.name}")
    if mnode.find("ComponentSet") is not None:
        for c in r.objects(mnode.find("ComponentSet")):
            if c.tag == "PhysicalOffsetFrame":
                r.add_offset_frame(c, "/componentset")
            else:
                r.unknown(c, "component")

    # joints and coordinates
    joints: list[JointSpec] = []
    coordinates: list[CoordinateSpec] = []
    jnodes = []
    for j in r.objects(mnode.find("JointSet")):
        if j.tag not in JOINT_TYPES:
            r.unknown(j, "joint type")
            continue
        spec, coords = r.joint(j)
        joints.append(spec)
        coordinates += coords
        jnodes.append(j)
    for spec, j in zip(joints, jnodes):  # frames of all joints are known now
        owner = f"/jointset/{j.name}"
        spec.parent = r.socket_frame(j, "socket_parent_frame", owner)
        spec.child = r.socket_frame(j, "socket_child_frame", owner)
        if spec.child.body == "ground":
            raise j.error("a joint's child frame cannot be on ground")
    cnames = [c.name for c in coordinates]
    dup = {n for n in cnames if cnames.count(n) > 1}
    if dup:
        raise mnode.error(f"duplicate coordinate names {sorted(dup)}")
    coord_set = set(cnames)

    # wrap objects, display meshes
    for b, spec in zip(body_nodes, bodies):
        spec.wrap_objects = r.wrap_objects(b, spec.name)
        spec.meshes = r.meshes(b, FrameRef.identity(spec.name))
    by_name = {b.name: b for b in bodies}
    ground_meshes = r.meshes(ground, FrameRef.identity("ground")) if ground is not None else []
    for fpath, (_, _, _, fnode) in r.frames.items():  # meshes attached to offset frames
        for m in r.meshes(fnode, r.frame(fpath, fnode)):
            (ground_meshes if m.frame.body == "ground" else by_name[m.frame.body].meshes).append(m)
    ground_wraps = r.wrap_objects(ground, "ground") if ground is not None else []

    # constraints
    couplers = []
    for c in r.objects(mnode.find("ConstraintSet")):
        if c.tag == "CoordinateCouplerConstraint":
            cp = r.coupler(c, coord_set)
            if cp is not None:
                couplers.append(cp)
        else:
            r.unknown(c, "constraint")

    # forces
    muscles, actuators = [], []
    for f in r.objects(mnode.find("ForceSet")):
        if f.tag in MUSCLE_TYPES:
            muscles.append(r.muscle(f, coord_set))
        elif f.tag in ACTUATOR_TYPES:
            actuators.append(r.actuator(f))
        else:
            r.unknown(f, "force")
    wrap_names = {w.name for b in bodies for w in b.wrap_objects} | {w.name for w in ground_wraps}
    for m in muscles:
        for w in m.wraps:
            if w.wrap_object not in wrap_names:
                raise ModelError(f"{m.where}: muscle {m.name!r} wraps over {w.wrap_object!r}, "
                                 f"which no body defines")

    markers = []
    for mk in r.objects(mnode.find("MarkerSet")):
        if mk.tag == "Marker":
            markers.append(r.marker(mk))
        else:
            r.unknown(mk, "marker")

    gravity = tuple(mnode.floats("gravity", 3, [0.0, -9.80665, 0.0]))
    return ModelSpec(name=mnode.name or os.path.basename(path), file=path, gravity=gravity,
                     bodies=bodies, joints=joints, coordinates=coordinates, couplers=couplers,
                     markers=markers, muscles=muscles, actuators=actuators,
                     ground_meshes=ground_meshes, ground_wrap_objects=ground_wraps,
                     credits=mnode.child_text("credits", "") or "",
                     skipped=r.skipped, ignored=r.ignored)
