"""Wrapping's shared pieces: OpenSim's status codes, object kinds, methods and tolerances, small
guarded vector helpers (finite values and gradients for any input), and the per-segment result."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ...shapes import broadcast_shapes as _broadcast_shapes  # noqa: F401 (wrap modules use it)
from torch import Tensor

from ..kinematics import cross


# WrapObject::WrapAction
NO_WRAP = 0
INSIDE_RADIUS = 1
WRAPPED = 2
MANDATORY_WRAP = 3

# wrap object kinds in WrapObjectTable.kind
CYLINDER = 0
SPHERE = 1
ELLIPSOID = 2
_KIND_BY_NAME = {"WrapCylinder": CYLINDER, "cylinder": CYLINDER,
                 "WrapSphere": SPHERE, "sphere": SPHERE,
                 "WrapEllipsoid": ELLIPSOID, "ellipsoid": ELLIPSOID}

# PathWrap::WrapMethod
HYBRID = 0
MIDPOINT = 1
AXIAL = 2

_ROUNDOFF_ERROR = 2e-13  # SimmMacros.h ROUNDOFF_ERROR, used by EQUAL_WITHIN_ERROR
_LINE_EPSILON = 1e-5  # WrapMath.cpp
_CYL_TANGENCY_THRESHOLD = 0.1 * math.pi / 180.0  # WrapCylinder.cpp TANGENCY_THRESHOLD
_CYL_MAX_ITERATIONS = 100  # WrapCylinder.cpp MAX_ITERATIONS
_CYL_SEGMENT = 0.002  # WrapCylinder/WrapSphere: "each muscle segment ... 0.002 meters long"
_ELL_MU_BLEND_MIN = 0.7073
_ELL_MU_BLEND_MAX = 0.9
_ELL_NUM_FAN_SAMPLES = 300
_ELL_SV_BOUNDARY_BLEND = 0.3
_ELL_SEGMENT = 0.001  # CalcDistanceOnEllipsoid desiredSegLength
_ELL_MAX_SEGMENTS = 499
_NEWTON_STEPS = 64  # findClosestPoint / closestPointToEllipse
_NEWTON_STEP_TOL = 1e-14  # we converge fully (OpenSim stops at |f| < 1e-9), see module notes
_PATH_MAX_PASSES = 8  # GeometryPath::applyWrapObjects maxIterations (>= 2 wrap objects)
_PATH_LENGTH_TOL = 0.0005

# --------------------------------------------------------------------------------------------
# small guarded vector helpers (finite values and gradients for any input)
# --------------------------------------------------------------------------------------------
def _eps2(x: Tensor) -> float:
    return float(torch.finfo(x.dtype).eps) ** 2


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(-1)


def _norm(v: Tensor) -> Tensor:
    return torch.sqrt(torch.clamp(_dot(v, v), min=_eps2(v)))


def _normalize(v: Tensor) -> Tensor:
    """WrapMath::NormalizeOrZero: unit vector, or zero for a (near) zero vector."""
    n2 = _dot(v, v)[..., None]
    ok = n2 > _eps2(v)
    return torch.where(ok, v / torch.sqrt(torch.where(ok, n2, 1.0)), 0.0)


def _sqrt(x: Tensor) -> Tensor:
    return torch.sqrt(torch.clamp(x, min=_eps2(x)))


def _div(a: Tensor | float, b: Tensor, fallback: float = 0.0) -> Tensor:
    ok = b.abs() > _eps2(b)
    return torch.where(ok, a / torch.where(ok, b, 1.0), fallback)


def _angle(u: Tensor, v: Tensor) -> Tensor:
    """Angle between two vectors in [0, pi] (acos of the normalised dot, computed stably)."""
    return torch.atan2(_norm(cross(u, v)), _dot(u, v))


def _dsign(x: Tensor) -> Tensor:
    """SimmMacros DSIGN: +1 for x >= 0, -1 otherwise."""
    return torch.where(x >= 0, 1, -1)


def _component(v: Tensor, axis: Tensor) -> Tensor:
    """v[..., axis] for a per-element axis (..., ) int64; axis < 0 reads component 0."""
    return torch.gather(v, -1, axis.clamp(min=0)[..., None]).squeeze(-1)


def _unit(axis: int, like: Tensor) -> Tensor:
    e = torch.zeros(3, dtype=like.dtype, device=like.device)
    e[axis] = 1.0
    return e


def _where3(cond: Tensor, a: Tensor, b: Tensor) -> Tensor:
    return torch.where(cond[..., None], a, b)


def _intersect_lines(p1: Tensor, p2: Tensor, p3: Tensor, p4: Tensor):
    """WrapMath::IntersectLines: closest points of lines p1p2 and p3p4.

    Returns ``(pint1, s, pint2, t, ok)``; s and t are fractions of |p2-p1| and |p4-p3|;
    ``ok`` is False for parallel lines (OpenSim then leaves the points undefined).
    """
    vec1 = p2 - p1
    mag1 = _norm(vec1)
    vec1 = _normalize(vec1)
    vec2 = p4 - p3
    mag2 = _norm(vec2)
    vec2 = _normalize(vec2)
    cp = cross(vec1, vec2)
    denom = _dot(cp, cp)
    ok = denom > _ROUNDOFF_ERROR
    safe = torch.where(ok, denom, torch.ones_like(denom))
    d31 = p3 - p1
    t = _dot(d31, cross(vec1, cp)) / safe
    s = _dot(d31, cross(vec2, cp)) / safe
    pint2 = p3 + t[..., None] * vec2
    pint1 = p1 + s[..., None] * vec1
    return pint1, s / mag1, pint2, t / mag2, ok


@dataclass
class SegmentWrap:
    """Result of wrapping one straight path segment p -> s over one wrap object.

    status: (...,) int64 WrapObject::WrapAction (0 noWrap, 1 insideRadius, 2 wrapped,
        3 mandatoryWrap).
    r1: (..., 3) tangent point on the side of p (equal to p where not wrapped).
    r2: (..., 3) tangent point on the side of s (equal to s where not wrapped).
    arc_length: (...,) OpenSim's wrap_path_length from r1 to r2 over the surface (0 where not
        wrapped). The path through the object is |p - r1| + arc_length + |r2 - s|.
    """

    status: Tensor
    r1: Tensor
    r2: Tensor
    arc_length: Tensor

    @property
    def wrapped(self) -> Tensor:
        """(...,) bool: the segment wraps (status wrapped or mandatoryWrap)."""
        return self.status >= WRAPPED


def _finish(status: Tensor, p: Tensor, s: Tensor, r1: Tensor, r2: Tensor,
            arc: Tensor) -> SegmentWrap:
    ok = status >= WRAPPED
    return SegmentWrap(status=status, r1=_where3(ok, r1, p), r2=_where3(ok, r2, s),
                       arc_length=torch.where(ok, arc, torch.zeros_like(arc)))


def _broadcast_segment(p: Tensor, s: Tensor, quadrant: Tensor, *params: Tensor):
    quadrant = torch.as_tensor(quadrant, device=p.device)
    params = [torch.as_tensor(x, dtype=p.dtype, device=p.device) for x in params]
    batch = _broadcast_shapes(p.shape[:-1], s.shape[:-1], quadrant.shape[:-1],
                              *[x.shape for x in params])
    p = p.expand(*batch, 3)
    s = s.expand(*batch, 3)
    quadrant = quadrant.expand(*batch, 2)
    params = [x.expand(batch) for x in params]
    return p, s, quadrant[..., 0].long(), quadrant[..., 1].long(), params
