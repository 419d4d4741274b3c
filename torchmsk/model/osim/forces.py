"""Reading geometry paths, muscles, actuators, markers and couplers (see
:mod:`torchmsk.model.osim`)."""
from __future__ import annotations

import math

from ...io.xmltree import Node
from ..spec import (ActuatorSpec, Constant, CouplerSpec, MarkerSpec, MuscleSpec, PathPointSpec,
                   PathWrapSpec)
from .reader import _DISPLAY, MILLARD_CURVES


class _Forces:
    """Geometry paths, muscles, actuators, markers and coordinate couplers."""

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
