"""Reading joints and coordinates (see :mod:`torchmsk.model.osim`)."""
from __future__ import annotations

import math

import numpy as np

from ...io.xmltree import Node
from ..spec import Constant, CoordinateSpec, JointSpec, Linear, TransformAxis
from .reader import FUNCTION_TYPES


class _Joints:
    """Joints and coordinates: OpenSim's SpatialTransform and the joint types that are special
    cases of it."""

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
