"""Plain descriptions of an OpenSim model, as the .osim reader produces them (no torch here).

A :class:`ModelSpec` holds everything torchmsk uses from a model file, in OpenSim's vocabulary:
bodies, joints (every joint type expressed as OpenSim's six-axis ``SpatialTransform``),
coordinates, coupler constraints, markers, muscles with their geometry paths, wrap objects and
other actuators. Frames are already resolved to ``(body, offset)`` pairs, so numeric code never
needs component paths. The numeric :class:`torchmsk.model.Model` is built from it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Union

import numpy as np

Vec3 = tuple[float, float, float]


# ---- OpenSim functions ------------------------------------------------------------------------
@dataclass(frozen=True)
class Constant:
    value: float


@dataclass(frozen=True)
class Linear:
    """OpenSim LinearFunction: ``slope * x + intercept`` (its ``coefficients`` are slope, intercept)."""
    slope: float
    intercept: float


@dataclass(frozen=True)
class Polynomial:
    """OpenSim PolynomialFunction: coefficients in order of *decreasing* powers (as SimTK)."""
    coefficients: tuple[float, ...]


@dataclass(frozen=True)
class Spline:
    """Tabulated functions: ``kind`` is ``simm`` (SimmSpline), ``natural_cubic``
    (NaturalCubicSpline), ``piecewise_linear`` or ``piecewise_constant``."""
    kind: str
    x: tuple[float, ...]
    y: tuple[float, ...]


@dataclass(frozen=True)
class Multiplier:
    """OpenSim MultiplierFunction: ``scale * function(x)`` (how ScaleTool scales joint functions)."""
    function: "Function"
    scale: float


Function = Union[Constant, Linear, Polynomial, Spline, Multiplier]


# ---- frames, bodies, joints ---------------------------------------------------------------------
@dataclass(frozen=True)
class FrameRef:
    """A frame fixed on a body: rotation ``R`` (3x3, frame axes in body) and origin ``p`` (body)."""
    body: str
    R: np.ndarray
    p: np.ndarray

    @staticmethod
    def identity(body: str) -> "FrameRef":
        return FrameRef(body, np.eye(3), np.zeros(3))

    def compose(self, R: np.ndarray, p: np.ndarray) -> "FrameRef":
        """This frame followed by an offset (R, p) expressed in it."""
        return FrameRef(self.body, self.R @ R, self.R @ p + self.p)


@dataclass
class MeshSpec:
    file: str
    frame: FrameRef
    scale: Vec3
    color: Vec3 = (1.0, 1.0, 1.0)
    opacity: float = 1.0


@dataclass
class WrapObjectSpec:
    """WrapCylinder / WrapSphere / WrapEllipsoid fixed on a body."""
    name: str
    kind: str                      # "cylinder" | "sphere" | "ellipsoid"
    frame: FrameRef                # the object's frame on its body (translation, xyz_body_rotation)
    quadrant: str = "all"
    active: bool = True
    radius: float = 0.0
    length: float = 0.0
    dimensions: Vec3 = (0.0, 0.0, 0.0)
    where: str = ""


@dataclass
class BodySpec:
    name: str
    mass: float
    mass_center: Vec3
    inertia: tuple[float, float, float, float, float, float]  # xx yy zz xy xz yz about the COM
    meshes: list[MeshSpec] = field(default_factory=list)
    wrap_objects: list[WrapObjectSpec] = field(default_factory=list)


@dataclass
class CoordinateSpec:
    name: str
    joint: str
    motion_type: str               # "rotational" | "translational" | "coupled" (OpenSim's rule)
    default_value: float = 0.0
    default_speed: float = 0.0
    range: tuple[float, float] = (-np.inf, np.inf)
    clamped: bool = False
    locked: bool = False
    prescribed: bool = False


@dataclass
class TransformAxis:
    """One of a joint's six axes: rotation1-3 (successive, body-fixed) then translation1-3 (in the
    parent frame). ``coordinate`` drives ``function``; None means the function of a constant 0."""
    axis: Vec3
    coordinate: str | None
    function: Function


@dataclass
class JointSpec:
    name: str
    type: str                      # the OpenSim class (CustomJoint, PinJoint, ...)
    parent: FrameRef
    child: FrameRef                # the child frame, on the child body
    coordinates: list[str]
    axes: list[TransformAxis]      # always six: rotation1..3, translation1..3
    where: str = ""


@dataclass
class CouplerSpec:
    """CoordinateCouplerConstraint: dependent = function(independent) * scale_factor."""
    name: str
    dependent: str
    independent: str
    function: Function
    scale_factor: float = 1.0


# ---- markers, muscles, actuators ----------------------------------------------------------------
@dataclass
class MarkerSpec:
    name: str
    frame: FrameRef
    location: Vec3
    fixed: bool = False


@dataclass
class PathPointSpec:
    """A GeometryPath point on ``frame``. ``kind``: ``fixed`` (PathPoint), ``conditional``
    (active while ``coordinate`` lies in ``range``) or ``moving`` (location = (fx(qx), fy(qy),
    fz(qz)) with ``functions`` and ``coordinates`` per axis)."""
    name: str
    kind: str
    frame: FrameRef
    location: Vec3 = (0.0, 0.0, 0.0)
    coordinate: str | None = None
    range: tuple[float, float] = (0.0, 0.0)
    functions: tuple[Function, Function, Function] | None = None
    coordinates: tuple[str | None, str | None, str | None] | None = None


@dataclass
class PathWrapSpec:
    wrap_object: str
    method: str = "hybrid"
    range: tuple[int, int] = (-1, -1)


@dataclass
class MuscleSpec:
    """A muscle: its OpenSim class, path, and every parameter the file gives (``params``: scalar
    properties by their XML names; ``curves``: nested curve objects such as Millard2012's
    ``ActiveForceLengthCurve``, each a dict of its scalar properties)."""
    name: str
    type: str
    path: list[PathPointSpec]
    wraps: list[PathWrapSpec]
    params: dict[str, object]
    curves: dict[str, dict[str, object]] = field(default_factory=dict)
    applies_force: bool = True
    where: str = ""

    @property
    def max_isometric_force(self) -> float:
        return float(self.params["max_isometric_force"])

    @property
    def optimal_fiber_length(self) -> float:
        return float(self.params["optimal_fiber_length"])

    @property
    def tendon_slack_length(self) -> float:
        return float(self.params["tendon_slack_length"])

    @property
    def pennation_angle_at_optimal(self) -> float:
        return float(self.params.get("pennation_angle_at_optimal", 0.0))

    @property
    def max_contraction_velocity(self) -> float:
        return float(self.params.get("max_contraction_velocity", 10.0))


@dataclass
class ActuatorSpec:
    """CoordinateActuator, PointActuator, TorqueActuator ...: class and scalar properties."""
    name: str
    type: str
    params: dict[str, object]
    where: str = ""


@dataclass
class ModelSpec:
    name: str
    file: str
    gravity: Vec3
    bodies: list[BodySpec]                 # excluding ground, in BodySet order
    joints: list[JointSpec]                # JointSet order
    coordinates: list[CoordinateSpec]      # OpenSim's CoordinateSet order (joint by joint)
    couplers: list[CouplerSpec] = field(default_factory=list)
    markers: list[MarkerSpec] = field(default_factory=list)
    muscles: list[MuscleSpec] = field(default_factory=list)
    actuators: list[ActuatorSpec] = field(default_factory=list)
    ground_meshes: list[MeshSpec] = field(default_factory=list)
    ground_wrap_objects: list[WrapObjectSpec] = field(default_factory=list)
    credits: str = ""
    skipped: list[str] = field(default_factory=list)   # elements skipped at the user's request
    ignored: list[str] = field(default_factory=list)   # content read but not used (display, controllers)

    def body(self, name: str) -> BodySpec:
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(name)

    @property
    def coordinate_names(self) -> list[str]:
        return [c.name for c in self.coordinates]
