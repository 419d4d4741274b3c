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
"""
from __future__ import annotations

import math
import os
from collections.abc import Iterable

import numpy as np

from ..errors import ModelError
from ..io.xmltree import Node, parse_xml
from .spec import (ActuatorSpec, BodySpec, Constant, CoordinateSpec, CouplerSpec, FrameRef, Function,
                   JointSpec, Linear, MarkerSpec, MeshSpec, ModelSpec, Multiplier, MuscleSpec,
                   PathPointSpec, PathWrapSpec, Polynomial, Spline, TransformAxis, WrapObjectSpec)

__all__ = ["read_osim", "MUSCLE_TYPES", "JOINT_TYPES", "body_fixed_xyz"]

MUSCLE_TYPES = ("Thelen2003Muscle", "Millard2012EquilibriumMuscle", "Millard2012AccelerationMuscle",
                "DeGrooteFregly2016Muscle", "RigidTendonMuscle")
ACTUATOR_TYPES = ("CoordinateActuator", "PointActuator", "TorqueActuator",
                  "ActivationCoordinateActuator")
JOINT_TYPES = ("CustomJoint", "PinJoint", "SliderJoint", "UniversalJoint", "GimbalJoint",
               "BallJoint", "FreeJoint", "PlanarJoint", "WeldJoint")
SPLINE_KINDS = {"SimmSpline": "simm", "NaturalCubicSpline": "natural_cubic",
                "PiecewiseLinearFunction": "piecewise_linear",
                "PiecewiseConstantFunction": "piecewise_constant"}
FUNCTION_TYPES = ("Constant", "LinearFunction", "PolynomialFunction", "MultiplierFunction",
                  *SPLINE_KINDS)
MILLARD_CURVES = ("ActiveForceLengthCurve", "FiberForceLengthCurve", "TendonForceLengthCurve",
                  "ForceVelocityCurve", "ForceVelocityInverseCurve")
# Display-only children that may appear on any component.
_DISPLAY = {"FrameGeometry", "attached_geometry", "Appearance", "VisibleObject", "display_preference",
            "color", "opacity", "visible"}
_SET = {"objects", "groups"}


def body_fixed_xyz(angles) -> np.ndarray:
    """Rotation matrix of body-fixed X-Y-Z Euler angles (OpenSim's ``orientation`` and
    ``xyz_body_rotation``): R = Rx(a) @ Ry(b) @ Rz(c)."""
    a, b, c = angles
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rx @ ry @ rz


class _Reader:
    def __init__(self, path: str, skip: Iterable[str], skip_unknown: bool):
        self.path = path
        self.skip = set(skip)
        self.skip_unknown = skip_unknown
        self.skipped: list[str] = []
        self.ignored: list[str] = []
        self.unknowns: list[tuple[Node, str]] = []   # reported together once the file is read
        self.frames: dict[str, tuple[str, np.ndarray, np.ndarray, Node]] = {}  # path -> parent, R, p
        self.bodies: set[str] = set()

    # -- policy for unknown content ------------------------------------------------------------
    def unknown(self, node: Node, what: str = "element") -> None:
        """Leave out an element torchmsk does not understand: listed in ``skipped`` when the user
        asked for it, else collected for :meth:`unknown_error` (the reading goes on, so that one
        error names every unknown element type at once)."""
        if self.skip_unknown or node.tag in self.skip:
            self.skipped.append(f"{node.tag} {node.name or ''} at {node.where()}".replace("  ", " "))
            return
        self.unknowns.append((node, what))

    def unknown_error(self, after: ModelError | None = None) -> ModelError | None:
        """One error listing every unknown element, grouped by tag (first 3 of each), or None;
        ``after``: an error the reader met later (likely a consequence), mentioned at the end."""
        if not self.unknowns:
            return None
        by_tag: dict[str, list[tuple[Node, str]]] = {}
        for node, what in self.unknowns:
            by_tag.setdefault(node.tag, []).append((node, what))
        items = []
        for tag, found in by_tag.items():
            named = [f"{n.name or '(unnamed)'} at line {n.line}" for n, _ in found[:3]]
            more = f" and {len(found) - 3} more" if len(found) > 3 else ""
            items.append(f"<{tag}> ({found[0][1]}) {', '.join(named)}{more}")
        tags = list(by_tag)
        msg = (f"{self.unknowns[0][0].where()}: {len(self.unknowns)} element(s) of {len(tags)} "
               f"type(s) torchmsk cannot read faithfully: {'; '.join(items)}. Pass skip={tags!r} (CLI: "
               f"{' '.join('--skip ' + t for t in tags)}) to load the model without them, or remove "
               f"them from the file")
        if after is not None:
            msg += f" (reading on without them then failed: {after})"
        return ModelError(msg)

    def check_children(self, node: Node, known: set[str]) -> None:
        for c in node.children:
            if c.tag not in known and c.tag not in _DISPLAY:
                self.unknown(c, f"element in <{node.tag}>")

    def objects(self, set_node: Node | None) -> list[Node]:
        """Members of an OpenSim Set (``<XSet><objects>...</objects><groups/></XSet>``)."""
        if set_node is None:
            return []
        self.check_children(set_node, _SET)
        objs = set_node.find("objects")
        return [] if objs is None else list(objs.children)

    # -- component paths and frames ------------------------------------------------------------
    @staticmethod
    def join(base: str, rel: str) -> str:
        if rel.startswith("/"):
            parts: list[str] = []
            rel = rel[1:]
        else:
            parts = [p for p in base.split("/") if p]
        for seg in rel.split("/"):
            if seg in ("", "."):
                continue
            if seg == "..":
                if parts:
                    parts.pop()
            else:
                parts.append(seg)
        return "/" + "/".join(parts)

    def add_offset_frame(self, node: Node, owner: str) -> None:
        self.check_children(node, {"socket_parent", "translation", "orientation", "components",
                                   "WrapObjectSet"})
        here = self.join(owner, node.name or "")
        parent_rel = node.child_text("socket_parent")
        if not parent_rel:
            raise node.error("PhysicalOffsetFrame without <socket_parent>")
        parent = self.join(here, parent_rel) if not parent_rel.startswith("/") else parent_rel
        R = body_fixed_xyz(node.floats("orientation", 3, [0, 0, 0]))
        p = np.array(node.floats("translation", 3, [0, 0, 0]))
        self.frames[here] = (parent, R, p, node)
        comps = node.find("components")
        if comps is not None:
            self.components(comps, here)

    def components(self, node: Node, owner: str) -> None:
        for c in node.children:
            if c.tag == "PhysicalOffsetFrame":
                self.add_offset_frame(c, owner)
            else:
                self.unknown(c, "component")

    def frame(self, path: str, node: Node, _depth: int = 0) -> FrameRef:
        """Resolve a frame path to (body, offset)."""
        if path in ("/ground",):
            return FrameRef.identity("ground")
        if path.startswith("/bodyset/") and path.count("/") == 2:
            name = path.split("/")[2]
            if name not in self.bodies:
                raise node.error(f"frame {path!r} names a body {name!r} that is not in the BodySet")
            return FrameRef.identity(name)
        if path in self.frames and _depth < 32:
            parent, R, p, fnode = self.frames[path]
            return self.frame(parent, fnode, _depth + 1).compose(R, p)
        raise node.error(f"frame {path!r} not found (no such body or PhysicalOffsetFrame)")

    def socket_frame(self, node: Node, tag: str, owner: str) -> FrameRef:
        rel = node.child_text(tag)
        if not rel:
            raise node.error(f"missing <{tag}>")
        return self.frame(self.join(owner, rel), node)

    # -- functions ----------------------------------------------------------------------------
    def function(self, node: Node) -> Function:
        tag = node.tag
        if tag == "Constant":
            self.check_children(node, {"value"})
            return Constant(node.float("value", 0.0))
        if tag == "LinearFunction":
            self.check_children(node, {"coefficients"})
            slope, intercept = node.floats("coefficients", 2, [1.0, 0.0])
            return Linear(slope, intercept)
        if tag == "PolynomialFunction":
            self.check_children(node, {"coefficients"})
            coeffs = node.floats("coefficients")
            if not coeffs:
                raise node.error("PolynomialFunction without coefficients")
            return Polynomial(tuple(coeffs))
        if tag in SPLINE_KINDS:
            self.check_children(node, {"x", "y"})
            x, y = node.floats("x"), node.floats("y")
            if len(x) != len(y) or len(x) < 1:
                raise node.error(f"{tag} needs as many x as y values (got {len(x)} and {len(y)})")
            if any(b <= a for a, b in zip(x, x[1:])):
                raise node.error(f"{tag} x values must increase strictly: {x}")
            return Spline(SPLINE_KINDS[tag], tuple(x), tuple(y))
        if tag == "MultiplierFunction":
            self.check_children(node, {"function", "scale"})
            inner = node.find("function")
            if inner is None or len(inner.children) != 1:
                raise node.error("MultiplierFunction needs exactly one function in <function>")
            return Multiplier(self.function(inner.children[0]), node.float("scale", 1.0))
        raise node.error(f"unsupported function type <{tag}> (torchmsk reads {', '.join(FUNCTION_TYPES)})")

    def function_in(self, node: Node, tag: str) -> Function | None:
        """The single function inside ``<tag>`` (e.g. ``<x_location><SimmSpline>...``)."""
        holder = node.find(tag)
        if holder is None or not holder.children:
            return None
        if len(holder.children) != 1:
            raise holder.error(f"<{tag}> must hold exactly one function")
        return self.function(holder.children[0])

    # -- geometry for display -----------------------------------------------------------------
    def meshes(self, node: Node, frame: FrameRef) -> list[MeshSpec]:
        out: list[MeshSpec] = []
        ag = node.find("attached_geometry")
        for g in ([] if ag is None else ag.children):
            if g.tag != "Mesh":
                self.ignored.append(f"display geometry <{g.tag}> {g.name} at {g.where()}")
                continue
            appearance = g.find("Appearance")
            color = tuple(appearance.floats("color", 3, [1, 1, 1])) if appearance else (1, 1, 1)
            opacity = appearance.float("opacity", 1.0) if appearance else 1.0
            out.append(MeshSpec(g.child_text("mesh_file", ""), frame,
                                tuple(g.floats("scale_factors", 3, [1, 1, 1])), color, opacity))
        return out

    # -- bodies and wrap objects ----------------------------------------------------------------
    def wrap_objects(self, node: Node, body: str) -> list[WrapObjectSpec]:
        out = []
        for w in self.objects(node.find("WrapObjectSet")):
            kinds = {"WrapCylinder": "cylinder", "WrapSphere": "sphere", "WrapEllipsoid": "ellipsoid"}
            if w.tag not in kinds:
                self.unknown(w, "wrap object")
                continue
            self.check_children(w, {"active", "xyz_body_rotation", "translation", "quadrant",
                                    "radius", "length", "dimensions"})
            frame = FrameRef(body, body_fixed_xyz(w.floats("xyz_body_rotation", 3, [0, 0, 0])),
                             np.array(w.floats("translation", 3, [0, 0, 0])))
            spec = WrapObjectSpec(w.name or "", kinds[w.tag], frame,
                                  quadrant=(w.child_text("quadrant") or "all").strip(),
                                  active=w.bool("active", True), where=w.where())
            if spec.kind in ("cylinder", "sphere"):
                spec.radius = w.float("radius", 0.05 if spec.kind == "cylinder" else 1.0)
                if spec.radius <= 0:
                    raise w.error(f"radius must be positive, got {spec.radius}")
            if spec.kind == "cylinder":
                spec.length = w.float("length", 1.0)
            if spec.kind == "ellipsoid":
                spec.dimensions = tuple(w.floats("dimensions", 3, [0.05, 0.05, 0.05]))
                if min(spec.dimensions) <= 0:
                    raise w.error(f"dimensions must be positive, got {spec.dimensions}")
            out.append(spec)
        return out

    def body(self, node: Node) -> BodySpec:
        self.check_children(node, {"mass", "mass_center", "inertia", "WrapObjectSet", "components"})
        name = node.name or ""
        mass = node.float("mass", 0.0)
        if mass < 0 or not math.isfinite(mass):
            raise node.error(f"body mass must be >= 0, got {mass}")
        inertia = node.floats("inertia", None, [0, 0, 0, 0, 0, 0])
        if len(inertia) == 3:
            inertia = inertia + [0.0, 0.0, 0.0]
        if len(inertia) != 6:
            raise node.error(f"<inertia> needs 6 numbers (xx yy zz xy xz yz), got {len(inertia)}")
        return BodySpec(name, mass, tuple(node.floats("mass_center", 3, [0, 0, 0])), tuple(inertia))

    # -- joints -------------------------------------------------------------------------------
    def coordinate(self, node: Node, joint: str) -> CoordinateSpec:
        self.check_children(node, {"default_value", "default_speed_value", "range", "clamped",
                                   "locked", "prescribed_function", "prescribed",
                                   "is_free_to_satisfy_constraints", "motion_type"})
        rng = node.floats("range", 2, [-math.inf, math.inf], allow_inf=True)
        if rng[0] > rng[1]:
            raise node.error(f"coordinate range is reversed: {rng}")
        return CoordinateSpec(node.name or "", joint, "coupled",
                              default_value=node.float("default_value", 0.0),
                              default_speed=node.float("default_speed_value", 0.0),
                              range=(rng[0], rng[1]), clamped=node.bool("clamped", False),
                              locked=node.bool("locked", False),
                              prescribed=node.bool("prescribed", False))

    def spatial_transform(self, node: Node, coords: list[str]) -> list[TransformAxis]:
        st = node.find("SpatialTransform")
        if st is None:
            raise node.error("CustomJoint without <SpatialTransform>")
        order = ["rotation1", "rotation2", "rotation3", "translation1", "translation2", "translation3"]
        self.check_children(st, {"TransformAxis"})
        found = {a.name: a for a in st.findall("TransformAxis")}
        unknown = set(found) - set(order)
        if unknown:
            raise st.error(f"unknown TransformAxis names {sorted(unknown)} (expected {order})")
        defaults = [(1, 0, 0), (0, 1, 0), (0, 0, 1)] * 2
        axes: list[TransformAxis] = []
        for i, name in enumerate(order):
            a = found.get(name)
            if a is None:
                axes.append(TransformAxis(defaults[i], None, Constant(0.0)))
                continue
            self.check_children(a, {"coordinates", "axis", *FUNCTION_TYPES})
            axis = np.array(a.floats("axis", 3, list(defaults[i])))
            norm = float(np.linalg.norm(axis))
            if norm == 0.0:
                raise a.error("TransformAxis <axis> is zero")
            names = (a.child_text("coordinates") or "").split()
            if len(names) > 1:
                raise a.error(f"TransformAxis driven by several coordinates {names} is not supported")
            coord = names[0] if names else None
            if coord is not None and coord not in coords:
                raise a.error(f"TransformAxis names coordinate {coord!r}, which joint "
                              f"{node.name!r} does not define (it has {coords})")
            fnodes = [c for c in a.children if c.tag in FUNCTION_TYPES]
            if len(fnodes) > 1:
                raise a.error("TransformAxis with more than one function")
            if fnodes:
                func = self.function(fnodes[0])
            else:  # OpenSim: a LinearFunction(1, 0) if a coordinate is named, else Constant 0
                func = Linear(1.0, 0.0) if coord is not None else Constant(0.0)
            axes.append(TransformAxis(tuple(axis / norm), coord, func))
        self._independent_axes(axes, st)
        return axes

    @staticmethod
    def _independent_axes(axes: list[TransformAxis], node: Node) -> None:
        """OpenSim's SpatialTransform::constructIndependentAxes: unused trailing axes are replaced
        so that each triple spans space; collinear used axes are an error (as in OpenSim)."""
        for start in (0, 3):
            trio = axes[start:start + 3]
            used = [a.coordinate is not None or not isinstance(a.function, Constant) or a.function.value != 0
                    for a in trio]
            v = [np.array(a.axis) for a in trio]
            for i in range(3):
                for j in range(i + 1, 3):
                    if used[i] and used[j] and np.linalg.norm(np.cross(v[i], v[j])) < 1e-5:
                        raise node.error(f"SpatialTransform axes {start + i + 1} and {start + j + 1} "
                                         f"are collinear")

    def joint_axes(self, node: Node, coords: list[str]) -> list[TransformAxis]:
        """Every joint type as the six axes of an equivalent CustomJoint (Simbody mobilizers)."""
        t = node.tag
        ex, ey, ez = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
        zero = [TransformAxis(ax, None, Constant(0.0)) for ax in (ex, ey, ez)]

        def drive(ax, c):
            return TransformAxis(ax, c, Linear(1.0, 0.0))
        need = {"PinJoint": 1, "SliderJoint": 1, "UniversalJoint": 2, "GimbalJoint": 3,
                "BallJoint": 3, "FreeJoint": 6, "PlanarJoint": 3, "WeldJoint": 0}[t]
        if len(coords) != need:
            raise node.error(f"{t} needs {need} coordinates, the file defines {len(coords)}")
        if t == "WeldJoint":
            return zero + [TransformAxis(a.axis, None, Constant(0.0)) for a in zero]
        if t == "PinJoint":
            return [drive(ez, coords[0]), TransformAxis(ex, None, Constant(0.0)),
                    TransformAxis(ey, None, Constant(0.0))] + zero
        if t == "SliderJoint":
            return zero + [drive(ex, coords[0]), TransformAxis(ey, None, Constant(0.0)),
                           TransformAxis(ez, None, Constant(0.0))]
        if t == "UniversalJoint":
            return [drive(ex, coords[0]), drive(ey, coords[1]),
                    TransformAxis(ez, None, Constant(0.0))] + zero
        if t in ("GimbalJoint", "BallJoint"):
            return [drive(ex, coords[0]), drive(ey, coords[1]), drive(ez, coords[2])] + zero
        if t == "FreeJoint":
            return [drive(ex, coords[0]), drive(ey, coords[1]), drive(ez, coords[2]),
                    drive(ex, coords[3]), drive(ey, coords[4]), drive(ez, coords[5])]
        # PlanarJoint: rotation about z, translation along x and y
        return [drive(ez, coords[0]), TransformAxis(ex, None, Constant(0.0)),
                TransformAxis(ey, None, Constant(0.0)), drive(ex, coords[1]), drive(ey, coords[2]),
                TransformAxis(ez, None, Constant(0.0))]

    @staticmethod
    def motion_type(coord: str, axes: list[TransformAxis]) -> str:
        """OpenSim's rule: a coordinate that drives a rotation (translation) axis through a
        LinearFunction of slope ±1 is rotational (translational); otherwise coupled."""
        for i, a in enumerate(axes):
            if a.coordinate == coord and isinstance(a.function, Linear) and abs(a.function.slope) == 1.0:
                return "rotational" if i < 3 else "translational"
        return "coupled"

    def joint(self, node: Node) -> tuple[JointSpec, list[CoordinateSpec]]:
        owner = f"/jointset/{node.name}"
        self.check_children(node, {"socket_parent_frame", "socket_child_frame", "coordinates",
                                   "frames", "reverse", "SpatialTransform", "components"})
        if node.bool("reverse", False):
            raise node.error("reversed joints (<reverse>true</reverse>) are not supported")
        coord_nodes = []
        cs = node.find("coordinates")
        if cs is not None:
            for c in cs.children:
                if c.tag != "Coordinate":
                    self.unknown(c, "element in <coordinates>")
                else:
                    coord_nodes.append(c)
        coords = [self.coordinate(c, node.name or "") for c in coord_nodes]
        names = [c.name for c in coords]
        if node.tag == "CustomJoint":
            axes = self.spatial_transform(node, names)
            used = {a.coordinate for a in axes if a.coordinate}
            unused = [n for n in names if n not in used]
            if unused:
                raise node.error(f"coordinates {unused} are defined but drive no TransformAxis")
        else:
            if node.find("SpatialTransform") is not None:
                raise node.find("SpatialTransform").error(f"{node.tag} cannot have a SpatialTransform")
            axes = self.joint_axes(node, names)
        for c in coords:
            c.motion_type = self.motion_type(c.name, axes)
        frames = node.find("frames")
        for f in ([] if frames is None else frames.children):
            if f.tag == "PhysicalOffsetFrame":
                self.add_offset_frame(f, owner)
            else:
                self.unknown(f, "joint frame")
        comps = node.find("components")
        if comps is not None:
            self.components(comps, owner)
        return JointSpec(node.name or "", node.tag, None, None, names, axes, node.where()), coords  # type: ignore[arg-type]

    # -- paths and muscles ----------------------------------------------------------------------
    def coordinate_socket(self, node: Node, tag: str, coords: set[str]) -> str:
        text = node.child_text(tag)
        if not text:
            raise node.error(f"missing <{tag}>")
        name = text.rstrip("/").split("/")[-1]
        if name not in coords:
            raise node.error(f"<{tag}> names coordinate {text!r}, which the model does not have")
        return name

    def path_point(self, node: Node, owner: str, coords: set[str]) -> PathPointSpec | None:
        frame = self.socket_frame(node, "socket_parent_frame", owner)
        if node.tag == "PathPoint":
            self.check_children(node, {"socket_parent_frame", "location"})
            return PathPointSpec(node.name or "", "fixed", frame, tuple(node.floats("location", 3)))
        if node.tag == "ConditionalPathPoint":
            self.check_children(node, {"socket_parent_frame", "location", "socket_coordinate", "range"})
            rng = node.floats("range", 2)
            return PathPointSpec(node.name or "", "conditional", frame, tuple(node.floats("location", 3)),
                                 coordinate=self.coordinate_socket(node, "socket_coordinate", coords),
                                 range=(rng[0], rng[1]))
        if node.tag == "MovingPathPoint":
            self.check_children(node, {"socket_parent_frame", "location", "x_location", "y_location",
                                       "z_location", "socket_x_coordinate", "socket_y_coordinate",
                                       "socket_z_coordinate"})
            loc = node.floats("location", 3, [0, 0, 0])
            funcs, cnames = [], []
            for i, ax in enumerate("xyz"):
                f = self.function_in(node, f"{ax}_location")
                c = (self.coordinate_socket(node, f"socket_{ax}_coordinate", coords)
                     if node.child_text(f"socket_{ax}_coordinate") else None)
                funcs.append(f if f is not None else Constant(loc[i]))
                cnames.append(c if f is not None else None)
            return PathPointSpec(node.name or "", "moving", frame, tuple(loc),
                                 functions=tuple(funcs), coordinates=tuple(cnames))
        self.unknown(node, "path point")
        return None

    def geometry_path(self, node: Node, owner: str, coords: set[str]) -> tuple[list[PathPointSpec], list[PathWrapSpec]]:
        self.check_children(node, {"PathPointSet", "PathWrapSet", "default_color"})
        here = self.join(owner, node.name or "geometrypath")
        points = [p for p in (self.path_point(n, here, coords)
                              for n in self.objects(node.find("PathPointSet"))) if p is not None]
        if len(points) < 2:
            raise node.error(f"a GeometryPath needs at least 2 path points, found {len(points)}")
        if points[0].kind == "conditional" or points[-1].kind == "conditional":
            raise node.error("the first and last path points cannot be ConditionalPathPoints")
        wraps = []
        for w in self.objects(node.find("PathWrapSet")):
            if w.tag != "PathWrap":
                self.unknown(w, "path wrap")
                continue
            self.check_children(w, {"wrap_object", "method", "range"})
            rng = w.floats("range", 2, [-1, -1])
            wraps.append(PathWrapSpec((w.child_text("wrap_object") or "").strip(),
                                      (w.child_text("method") or "hybrid").strip(),
                                      (int(rng[0]), int(rng[1]))))
        return points, wraps

    @staticmethod
    def scalar(text: str):
        try:
            return float(text)
        except ValueError:
            low = text.lower()
            if low in ("true", "false"):
                return low == "true"
            parts = text.split()
            try:
                return [float(p) for p in parts] if len(parts) > 1 else text
            except ValueError:
                return text

    def leaf_params(self, node: Node, skip: set[str]) -> dict[str, object]:
        out: dict[str, object] = {}
        for c in node.children:
            if c.tag in skip or c.tag in _DISPLAY:
                continue
            if c.children:
                raise c.error(f"unexpected structured element <{c.tag}> in <{node.tag}>")
            out[c.tag] = self.scalar(c.text)
        return out

    def muscle(self, node: Node, coords: set[str]) -> MuscleSpec:
        owner = f"/forceset/{node.name}"
        gp = node.find("GeometryPath")
        if gp is None:
            raise node.error(f"{node.tag} without a <GeometryPath> (FunctionBasedPath is not supported)")
        points, wraps = self.geometry_path(gp, owner, coords)
        curves = {}
        for c in node.children:
            if c.tag in MILLARD_CURVES:
                curves[c.tag] = self.leaf_params(c, set())
            elif c.children and c.tag not in ("GeometryPath",) and c.tag not in _DISPLAY:
                self.unknown(c, f"element in <{node.tag}>")
        params = self.leaf_params(node, {"GeometryPath", *MILLARD_CURVES,
                                         *[c.tag for c in node.children if c.children]})
        for key in ("max_isometric_force", "optimal_fiber_length", "tendon_slack_length"):
            if key not in params:
                raise node.error(f"muscle lacks <{key}>")
            value = params[key]
            if not isinstance(value, float) or not value > 0 or not math.isfinite(value):
                raise node.error(f"<{key}> must be a positive number, got {value!r}")
        alpha = params.get("pennation_angle_at_optimal", 0.0)
        if not isinstance(alpha, float) or not 0.0 <= alpha < math.pi / 2:
            raise node.error(f"<pennation_angle_at_optimal> must be in [0, pi/2), got {alpha!r}")
        applies = bool(params.pop("appliesForce", True))
        return MuscleSpec(node.name or "", node.tag, points, wraps, params, curves, applies, node.where())

    def actuator(self, node: Node) -> ActuatorSpec:
        for c in node.children:
            if c.children and c.tag not in _DISPLAY:
                self.unknown(c, f"element in <{node.tag}>")
        return ActuatorSpec(node.name or "", node.tag,
                            self.leaf_params(node, {c.tag for c in node.children if c.children}),
                            node.where())

    # -- markers and constraints ----------------------------------------------------------------
    def marker(self, node: Node) -> MarkerSpec:
        self.check_children(node, {"socket_parent_frame", "location", "fixed"})
        frame = self.socket_frame(node, "socket_parent_frame", f"/markerset/{node.name}")
        return MarkerSpec(node.name or "", frame, tuple(node.floats("location", 3)),
                          node.bool("fixed", False))

    def coupler(self, node: Node, coords: set[str]) -> CouplerSpec | None:
        self.check_children(node, {"isEnforced", "coupled_coordinates_function",
                                   "independent_coordinate_names", "dependent_coordinate_name",
                                   "scale_factor"})
        if not node.bool("isEnforced", True):
            self.ignored.append(f"CoordinateCouplerConstraint {node.name} (not enforced) at {node.where()}")
            return None
        ind = (node.child_text("independent_coordinate_names") or "").split()
        dep = (node.child_text("dependent_coordinate_name") or "").strip()
        if len(ind) != 1:
            raise node.error(f"only single independent coordinates are supported, got {ind}")
        for c in (*ind, dep):
            if c not in coords:
                raise node.error(f"coupler names coordinate {c!r}, which the model does not have")
        func = self.function_in(node, "coupled_coordinates_function")
        if func is None:
            raise node.error("missing <coupled_coordinates_function>")
        return CouplerSpec(node.name or "", dep, ind[0], func, node.float("scale_factor", 1.0))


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
