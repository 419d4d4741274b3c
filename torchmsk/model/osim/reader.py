"""The ``.osim`` reader's general parts (see :mod:`torchmsk.model.osim`)."""
from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from ...errors import ModelError
from ...io.xmltree import Node
from ..spec import (BodySpec, Constant, FrameRef, Function, Linear, MeshSpec, Multiplier,
                   Polynomial, Spline, WrapObjectSpec)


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


class _ReaderBase:
    """The reader's state and its general parts: unknown-element policy, sets, frames, functions,
    display meshes, wrap objects and bodies."""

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
