"""Muscle-path wrapping over OpenSim's wrap surfaces, batched and differentiable.

Reproduces OpenSim 4.6's ``WrapCylinder``, ``WrapSphere`` and ``WrapEllipsoid`` (``wrapLine``:
what one wrap object does to one straight path segment, in the object's own frame) and
``GeometryPath::applyWrapObjects`` / ``calcPathLength`` (which segment of a path wraps over which
object, in which order, with ``PathWrap`` ``range``, quadrants, mandatory vs optional wraps and up
to eight passes when a path has several PathWraps). Everything is vectorised over leading batch
dimensions; the Python loops run over wrap slots, OpenSim's passes and the iterations of its
solvers, and stop early only once every batch element is done (which changes no result).

Conventions follow OpenSim: a cylinder's axis is its frame's z axis and it is centred on z = 0;
quadrants are ``[axis, sign]`` (``axis = -1``: unconstrained, "all"); status codes are
``WrapObject::WrapAction`` (0 noWrap, 1 insideRadius, 2 wrapped, 3 mandatoryWrap).

OpenSim 4.6 behaviours reproduced on purpose (they decide its numbers):

- ``WrapCylinder::_make_spiral_path`` takes the signed angle atan2 from r1 to r2 about the axis
  and uses ``2 pi - angle`` for a long wrap, so a long wrap whose short way is clockwise sweeps
  more than a full turn. Its tangent points come from a plane construction, not a geodesic; with
  two or more PathWraps (``singleWrap`` false) they are then slid along the axis up to 100 times
  until the straight parts meet the spiral within 0.1 deg.
- ``WrapSphere`` reports a far-side wrap's length as ``-R (2 pi - angle)``.
- ``WrapEllipsoid``: the wrapping plane through p, s and a surface point c1 from OpenSim's
  "Frans" and "fan" (298 closest-point samples) estimates; c1 mirrored into the active quadrant
  (the fan-weight shrink only applies when the fan ran, because ``EQUAL_WITHIN_ERROR(-inf, -inf)``
  is false); the length of the polyline of ~1 mm pieces OpenSim samples (at most 499).
- ``Point::getLocationInGround`` caches a wrap point's ground location the first time it is read
  in a state, although later passes of ``applyWrapObjects`` move the point. Straight-segment
  lengths in ``calcPathLength`` / ``calcPathLengthChange`` read the cached value, wrapping reads
  the current one (see _GroundCache). This only matters for paths with several PathWraps.
- ``applyWrapObjects`` returns early (later slots unevaluated) when a ``range`` holds no active
  path point; so do we, per batch element.

Deviations from OpenSim (path lengths within 1e-6 m in the reference tests, usually 1e-15 m for
cylinders and spheres and 1e-8 m for ellipsoids):

- ``WrapEllipsoid::calcTangentPoint`` finds the tangent point by a damped Gauss-Newton search
  from c1 that stops at a residual of 1e-8. We run that search without gradients only to learn
  which of the two tangent points it reaches, and return that point from the closed-form solution
  (exact and differentiable).
- Closest points on an ellipsoid (Eberly's Newton iteration): OpenSim stops at |f| < 1e-9, which
  leaves the root off by up to ~1e-5 (normalised) where f is flat and makes the result jump as
  the last step changes. We iterate (without gradients, at most 64 steps) until the step is below
  1e-14 and then take one Newton step with gradients, the implicit-function derivative of a
  smooth function.
- Wrapping methods: ``hybrid`` (OpenSim's default, the only one in arm26 and Rajagopal2016) and
  ``midpoint`` are reproduced; ``axial`` seeds the ellipsoid tangent points from OpenSim's
  previous wrap when the axial sample lies outside the chord, state history we do not keep: we
  seed from c1 as in the other methods.
- A sphere segment passing within 1e-5 (relative) of the centre makes OpenSim reuse the previous
  wrap's tangent points (state history again); we compute them as in the generic case.

Moment arms: autograd of these lengths equals the finite difference of OpenSim's lengths.
OpenSim's ``computeMomentArm`` uses the path's force directions instead and disagrees with its
own length derivative wherever its wrap is not a geodesic (long cylinder wraps, quadrant-flipped
ellipsoids, multi-wrap paths); elsewhere the two agree within 2 mm in the tests.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from torchmsk.errors import ModelError
from torchmsk.model.kinematics import cross

__all__ = [
    "NO_WRAP", "INSIDE_RADIUS", "WRAPPED", "MANDATORY_WRAP", "CYLINDER", "SPHERE", "ELLIPSOID",
    "HYBRID", "MIDPOINT", "AXIAL", "SegmentWrap", "WrapObjectTable", "WrappedPath",
    "parse_quadrant", "parse_wrap_method", "path_wrap_tables", "body_fixed_xyz_rotation",
    "wrap_object_frames", "wrap_cylinder", "wrap_sphere", "wrap_ellipsoid", "wrapped_path",
]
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
# parsing helpers
# --------------------------------------------------------------------------------------------
_QUADRANTS = {
    "-x": (0, -1), "-X": (0, -1),
    "x": (0, 1), "+x": (0, 1), "X": (0, 1), "+X": (0, 1),
    "-y": (1, -1), "-Y": (1, -1),
    "y": (1, 1), "+y": (1, 1), "Y": (1, 1), "+Y": (1, 1),
    "-z": (2, -1), "-Z": (2, -1),
    "z": (2, 1), "+z": (2, 1), "Z": (2, 1), "+Z": (2, 1),
    "all": (-1, 0), "ALL": (-1, 0), "All": (-1, 0), "Unassigned": (-1, 0),
}


def parse_quadrant(text: str) -> tuple[int, int]:
    """OpenSim ``WrapObject`` quadrant string -> ``(axis, sign)``; ``(-1, 0)`` for "all".

    Accepts exactly the spellings of ``WrapObject::extendFinalizeFromProperties``.
    """
    key = text.strip()
    if key not in _QUADRANTS:
        raise ModelError(
            f"WrapObject quadrant '{text}' is not one of OpenSim's quadrants "
            f"(all, x, +x, -x, y, +y, -y, z, +z, -z, any case as OpenSim accepts); "
            "fix the <quadrant> element of the wrap object.")
    return _QUADRANTS[key]


def parse_wrap_method(text: str) -> int:
    """OpenSim ``PathWrap`` ``method`` string -> HYBRID / MIDPOINT / AXIAL."""
    key = text.strip()
    if key in ("hybrid", "Hybrid", "HYBRID", "Unassigned", ""):
        return HYBRID
    if key in ("midpoint", "Midpoint", "MIDPOINT"):
        return MIDPOINT
    if key in ("axial", "Axial", "AXIAL"):
        return AXIAL
    raise ModelError(f"PathWrap method '{text}' is not hybrid, midpoint or axial; "
                     "fix the <method> element of the PathWrap.")


# --------------------------------------------------------------------------------------------
# small guarded vector helpers (finite values and gradients for any input)
# --------------------------------------------------------------------------------------------
def _eps2(x: Tensor) -> float:
    return float(torch.finfo(x.dtype).eps) ** 2


def _broadcast_shapes(*shapes) -> tuple[int, ...]:
    """torch.broadcast_shapes without its (slow, first-call) symbolic-shape import."""
    ndim = max((len(sh) for sh in shapes), default=0)
    out = [1] * ndim
    for sh in shapes:
        for i, n in enumerate(sh, start=ndim - len(sh)):
            if n != 1:
                if out[i] not in (1, n):
                    raise ValueError(f"shapes {shapes} do not broadcast")
                out[i] = n
    return tuple(out)


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(-1)


def _norm(v: Tensor) -> Tensor:
    return torch.sqrt(torch.clamp(_dot(v, v), min=_eps2(v)))


def _normalize(v: Tensor) -> Tensor:
    """WrapMath::NormalizeOrZero: unit vector, or zero for a (near) zero vector."""
    n2 = _dot(v, v)[..., None]
    ok = n2 > _eps2(v)
    return torch.where(ok, v / torch.sqrt(torch.where(ok, n2, torch.ones_like(n2))),
                       torch.zeros_like(v))


def _sqrt(x: Tensor) -> Tensor:
    return torch.sqrt(torch.clamp(x, min=_eps2(x)))


def _div(a: Tensor | float, b: Tensor, fallback: float = 0.0) -> Tensor:
    ok = b.abs() > _eps2(b)
    out = a / torch.where(ok, b, torch.ones_like(b))
    return torch.where(ok, out, torch.full_like(out, fallback))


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


# --------------------------------------------------------------------------------------------
# per-segment wrapping
# --------------------------------------------------------------------------------------------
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


def wrap_cylinder(p: Tensor, s: Tensor, radius: Tensor, length: Tensor, quadrant: Tensor,
                  single_wrap: bool | Tensor = True) -> SegmentWrap:
    """OpenSim ``WrapCylinder::wrapLine`` for segments p -> s in the cylinder's frame.

    p, s: (..., 3); radius, length: (...,); quadrant: (..., 2) int64 ``[axis, sign]``.
    single_wrap: OpenSim's ``WrapResult::singleWrap`` (the path has exactly one PathWrap).
        When False, OpenSim slides the tangent points along the axis until the straight parts
        meet the spiral within 0.1 deg (``_adjust_tangent_point``, up to 100 passes); when True
        it keeps the first estimate. bool or (...,) bool tensor.
    """
    p, s, axis, sign, (R, L) = _broadcast_segment(p, s, quadrant, radius, length)
    single = torch.as_tensor(single_wrap, device=p.device).expand(R.shape)
    ez = _unit(2, p)
    r_sq = R * R
    constrained = axis >= 0

    rho1 = p[..., 0] ** 2 + p[..., 1] ** 2
    rho2 = s[..., 0] ** 2 + s[..., 1] ** 2
    inside = (rho1 < r_sq) | (rho2 < r_sq)

    # closest approach of the segment and the cylinder's finite axis
    half = torch.stack([torch.zeros_like(L), torch.zeros_like(L), 0.5 * L], -1)
    near12, t12, near00, _, ok = _intersect_lines(p, s, -half, half)
    hit = ok & (_dot(near12 - near00, near12 - near00) < r_sq) & (t12 > 0) & (t12 < 1)

    # preliminary tangent points in the planes z = p_z and z = s_z
    p11 = p * ez
    p22 = s * ez
    r1a, r1b, p11_dist = _cylinder_tangent_candidates(p, p11, R, ez)
    r2a, r2b, p22_dist = _cylinder_tangent_candidates(s, p22, R, ez)

    # constrained (quadrant) choice of tangent points
    s1 = _dsign(_component(p, axis))
    s2 = _dsign(_component(s, axis))
    either_on = (s1 == sign) | (s2 == sign)
    c_code = torch.where(
        either_on,
        torch.where(hit, MANDATORY_WRAP,
                    torch.where((s1 != s2) & (_dsign(_component(near12, axis)) != sign),
                                WRAPPED, NO_WRAP)),
        WRAPPED)
    alpha = _angle(r1a - p11, r2b - p22)
    beta = _angle(r1b - p11, r2a - p22)
    gt = alpha > beta
    A = _dsign(_component(r1a, axis)) == sign
    B = _dsign(_component(r1b, axis)) == sign
    C = _dsign(_component(r2a, axis)) == sign
    D = _dsign(_component(r2b, axis)) == sign
    none_active = ~A & ~B & ~C & ~D
    choose_a = torch.where(A & B, ~C, torch.where(A, True, torch.where(
        B, False, torch.where(C, False, torch.where(D, True, gt)))))
    far = torch.where(none_active, True, torch.where(choose_a, gt, ~gt))
    r1_c = _where3(choose_a, r1a, r1b)
    r2_c = _where3(choose_a, r2b, r2a)
    sum_musc = (r1_c - p) + (r2_c - s)
    sum_r = (r1_c - p11) + (r2_c - p22)
    long_c = _dot(sum_r, sum_musc) < 0

    # unconstrained choice: the pair with the most parallel radii
    n1a, n1b = _normalize(r1a - p11), _normalize(r1b - p11)
    n2a, n2b = _normalize(r2a - p22), _normalize(r2b - p22)
    d1, d2, d3, d4 = _dot(n1a, n2a), _dot(n1a, n2b), _dot(n1b, n2a), _dot(n1b, n2b)
    pick1 = (d1 > d2) & (d1 > d3) & (d1 > d4)
    pick2 = ~pick1 & (d2 > d3) & (d2 > d4)
    pick3 = ~pick1 & ~pick2 & (d3 > d4)
    r1_u = _where3(pick1 | pick2, r1a, r1b)
    r2_u = _where3(pick1 | pick3, r2a, r2b)

    r1 = _where3(constrained, r1_c, r1_u)
    r2 = _where3(constrained, r2_c, r2_u)
    far = constrained & far
    long_wrap = constrained & long_c

    r1, r2 = _cylinder_slide_tangents(p, s, r1, r2, p11, p22, p11_dist, p22_dist, R, far, ez)

    half_l = 0.5 * L
    out1 = (r1[..., 2] < -half_l) | (r1[..., 2] > half_l)
    out2 = (r2[..., 2] < -half_l) | (r2[..., 2] > half_l)

    code = torch.where(constrained, c_code, torch.where(hit, MANDATORY_WRAP, NO_WRAP))
    code = torch.where(inside, INSIDE_RADIUS,
                       torch.where((code != NO_WRAP) & out1 & out2, NO_WRAP, code))

    adjust = ((code >= WRAPPED) & ~single).reshape(-1)
    if bool(adjust.any()):
        idx = torch.nonzero(adjust).squeeze(-1)

        def pick(x: Tensor, width: int = 0) -> Tensor:
            return (x.reshape(-1, width) if width else x.reshape(-1))[idx]

        a1, a2 = _cylinder_adjust_tangents(pick(p, 3), pick(s, 3), pick(r1, 3), pick(r2, 3),
                                           pick(R), pick(long_wrap))
        r1 = r1.reshape(-1, 3).index_copy(0, idx, a1).reshape(r1.shape)
        r2 = r2.reshape(-1, 3).index_copy(0, idx, a2).reshape(r2.shape)
    arc = _cylinder_spiral_length(r1, r2, R, long_wrap)
    return _finish(code.long(), p, s, r1, r2, arc)


def _cylinder_tangent_candidates(pt: Tensor, axis_pt: Tensor, R: Tensor, ez: Tensor):
    """The two tangent points from pt to the circle of radius R in the plane z = pt_z."""
    vv = pt - axis_pt
    dist_axis = _norm(vv)
    vv = _normalize(vv)
    d = R * R / dist_axis
    pp = axis_pt + d[..., None] * vv
    h = _sqrt(R * R - d * d)[..., None]
    uu = cross(ez, vv)
    return pp + h * uu, pp - h * uu, dist_axis


def _cylinder_slide_tangents(p, s, r1, r2, p11, p22, p11_dist, p22_dist, R, far, ez):
    """Slide r1, r2 along the axis onto the plane through p, s and the wrap's apex line."""
    t = (p11_dist / (p11_dist + p22_dist))[..., None]
    mpt = p + t * (s - p)
    axispt = mpt * ez
    l1 = _normalize(p - axispt)
    l2 = _normalize(s - axispt)
    normal = _normalize(cross(l1, l2))
    vert1 = _normalize(cross(ez, normal))
    vert2 = _normalize(cross(normal, ez))
    apex1 = axispt + R[..., None] * vert1
    apex2 = axispt + R[..., None] * vert2
    dist1 = _dot(mpt - apex1, mpt - apex1)
    dist2 = _dot(mpt - apex2, mpt - apex2)
    first = dist1 < dist2
    apex = _where3(far, _where3(first, apex2, apex1), _where3(first, apex1, apex2))
    uu = _normalize(p - apex)
    vv = _normalize(s - apex)
    normal = _normalize(cross(uu, vv))
    d = -_dot(p, normal)
    z1, z2 = p[..., 2], s[..., 2]

    def slide(r: Tensor, z_self: Tensor, z_other: Tensor) -> Tensor:
        # WrapMath::IntersectLineSegPlane on the axial segment r -/+ 10 ez
        lo = r - 10.0 * ez
        dotprod = 20.0 * normal[..., 2]
        hit = dotprod.abs() >= _LINE_EPSILON
        tt = _div(-d - _dot(normal, lo), dotprod)
        hit = hit & (tt >= -_LINE_EPSILON) & (tt <= 1.0 + _LINE_EPSILON)
        rp = lo + (20.0 * tt)[..., None] * ez
        # keep the slide only if it moves r towards the other end's axial position
        closer = (rp[..., 2] - z_other) ** 2 < (z_self - z_other) ** 2
        return _where3(hit & closer & (z_other != 0), rp, r)

    return slide(r1, z1, z2), slide(r2, z2, z1)


def _cylinder_spiral_angle(r1: Tensor, r2: Tensor, long_wrap: Tensor) -> Tensor:
    """Angle swept about the axis from r1 to r2, as OpenSim 4.6 computes it.

    OpenSim takes the signed angle atan2((u x v) . z, u . v) in (-pi, pi] and, for a long wrap,
    uses 2 pi minus it; a long wrap whose short way is clockwise thus sweeps more than a turn.
    """
    cz = r1[..., 0] * r2[..., 1] - r1[..., 1] * r2[..., 0]
    cd = r1[..., 0] * r2[..., 0] + r1[..., 1] * r2[..., 1]
    theta = torch.atan2(cz, cd)
    return torch.where(long_wrap, 2 * math.pi - theta, theta)


def _cylinder_spiral_length(r1: Tensor, r2: Tensor, R: Tensor, long_wrap: Tensor) -> Tensor:
    """WrapCylinder::_make_spiral_path length: hypotenuse of arc and axial travel."""
    theta = _cylinder_spiral_angle(r1, r2, long_wrap)
    axial = r2[..., 2] - r1[..., 2]
    return _sqrt((R * theta) ** 2 + axial ** 2)


def _cylinder_adjust_tangents(p, s, r1, r2, R, long_wrap):
    """The tangency loop of WrapCylinder::_make_spiral_path (used when singleWrap is false).

    Each pass compares the direction of the straight part p -> r1 with the first spiral chord
    (the spiral sampled every 2 mm); when they differ by more than 0.1 deg r1 is moved along the
    axis, and likewise for r2 (whose chord OpenSim samples from the already moved r1), and the
    spiral is rebuilt. OpenSim stops after 100 passes. (n, 3) elements.
    """
    sense = torch.where(long_wrap, -1.0, 1.0).to(r1.dtype)
    active = torch.ones_like(long_wrap)
    for _ in range(_CYL_MAX_ITERATIONS):
        theta = _cylinder_spiral_angle(r1, r2, long_wrap)
        axial = r2[..., 2] - r1[..., 2]
        with torch.no_grad():
            n_seg = torch.clamp(torch.floor(torch.sqrt((R * theta) ** 2 + axial ** 2)
                                            / _CYL_SEGMENT), min=1)
            active = active & (n_seg >= 2)
            if not bool(active.any()):
                break
        t = 1.0 / n_seg
        new1, adj1 = _cylinder_adjust_point(p, r1, _spiral_point(r1, sense * t * theta, t * axial))
        new1 = _where3(adj1, new1, r1)
        new2, adj2 = _cylinder_adjust_point(
            s, r2, _spiral_point(new1, sense * (1.0 - t) * theta, (1.0 - t) * axial))
        r1 = _where3(active, new1, r1)
        r2 = _where3(active & adj2, new2, r2)
        active = active & (adj1 | adj2)
    return r1, r2


def _spiral_point(start: Tensor, angle: Tensor, rise: Tensor) -> Tensor:
    """start rotated by angle about the z axis and raised by rise along it."""
    c, sn = torch.cos(angle), torch.sin(angle)
    x, y = start[..., 0], start[..., 1]
    return torch.stack([x * c - y * sn, x * sn + y * c, start[..., 2] + rise], -1)


def _cylinder_adjust_point(pt: Tensor, r: Tensor, w: Tensor):
    """WrapCylinder::_adjust_tangent_point: move r along the axis toward tangency.

    OpenSim intersects the line pt -> w with the axial line through r (WrapMath::IntersectLines)
    and moves r 1.5 times the way to that point. The axial line is parallel to z, so the closest
    approach is where the line pt -> w is horizontally nearest to r.
    """
    with torch.no_grad():
        pr_z = _normalize(r - pt)[..., 2]
        rw_z = _normalize(w - r)[..., 2]
        alpha = torch.acos(torch.clamp(pr_z, -1.0, 1.0))
        omega = torch.acos(torch.clamp(rw_z, -1.0, 1.0))
        adjust = (alpha - omega).abs() > _CYL_TANGENCY_THRESHOLD
    d = w - pt
    dh2 = d[..., 0] ** 2 + d[..., 1] ** 2
    ok = dh2 > _ROUNDOFF_ERROR * _dot(d, d)
    s = _div(-((pt[..., 0] - r[..., 0]) * d[..., 0] + (pt[..., 1] - r[..., 1]) * d[..., 1]), dh2)
    z = pt[..., 2] + s * d[..., 2]
    moved = torch.stack([r[..., 0], r[..., 1], r[..., 2] + 1.5 * (z - r[..., 2])], -1)
    return moved, adjust & ok


def wrap_sphere(p: Tensor, s: Tensor, radius: Tensor, quadrant: Tensor) -> SegmentWrap:
    """OpenSim ``WrapSphere::wrapLine`` for segments p -> s in the sphere's frame.

    p, s: (..., 3); radius: (...,); quadrant: (..., 2) int64 ``[axis, sign]``.
    Reproduces OpenSim including its far-side convention, which reports the wrap length of a
    far-side wrap as ``-R (2 pi - angle)`` (negative).
    """
    p, s, axis, sign, (R,) = _broadcast_segment(p, s, quadrant, radius)
    constrained = axis >= 0
    np1 = _norm(p)
    np2 = _norm(s)
    inside = (np1 < R) | (np2 < R)

    ri = p - s
    mp = -s
    a = _dot(ri, ri)
    b = -2.0 * _dot(mp, ri)
    c = _dot(mp, mp) - R * R
    disc = b * b - 4.0 * a * c
    sq = _sqrt(disc)
    l1 = _div(-b + sq, 2.0 * a)
    l2 = _div(-b - sq, 2.0 * a)
    crosses = (disc >= 0) & (l1 > 0) & (l1 < 1) & (l2 > 0) & (l2 < 1) & (l1 >= l2)

    p1p2 = _normalize(ri)
    n = _normalize(cross(p1p2, _normalize(s)))
    r1a, r1b = _sphere_tangent_candidates(p, n, R, np1)
    r2a, r2b = _sphere_tangent_candidates(s, n, R, np2)
    n1a, n1b, n2a, n2b = (_normalize(x) for x in (r1a, r1b, r2a, r2b))

    d1, d2, d3, d4 = _dot(n1a, n2a), _dot(n1a, n2b), _dot(n1b, n2a), _dot(n1b, n2b)
    pick1 = (d1 > d2) & (d1 > d3) & (d1 > d4)
    pick2 = ~pick1 & (d2 > d3) & (d2 > d4)
    pick3 = ~pick1 & ~pick2 & (d3 > d4)
    use1a = pick1 | pick2
    use2a = pick1 | pick3
    r1 = _where3(use1a, r1a, r1b)
    r2 = _where3(use2a, r2a, r2b)

    # quadrant constraint
    s1 = _dsign(_component(p, axis))
    s2 = _dsign(_component(s, axis))
    either_on = (s1 == sign) | (s2 == sign)
    tt = _dot(p, p1p2)  # OpenSim's (unnormalised) line parameter of the closest approach
    mm = p - tt[..., None] * p1p2
    code_c = torch.where(
        either_on,
        torch.where((_dot(mm, mm) < R * R) & (tt > 0) & (tt < 1), MANDATORY_WRAP,
                    torch.where((s1 != s2) & (_dsign(_component(mm, axis)) != sign),
                                WRAPPED, NO_WRAP)),
        WRAPPED)
    rechoose = constrained & ((s1 != sign) | (s2 != sign))
    sum_musc = _normalize(-p - s)
    c1a = _dot(n1a, sum_musc) > _dot(n1b, sum_musc)
    c2a = _dot(n2a, sum_musc) > _dot(n2b, sum_musc)
    q1 = _where3(c1a, r1a, r1b)
    q2 = _where3(c2a, r2a, r2b)
    o1 = _where3(c1a, r1b, r1a)
    o2 = _where3(c2a, r2b, r2a)
    wrapaxis = torch.nn.functional.one_hot(axis.clamp(min=0), 3).to(p.dtype) * sign[..., None]
    flip = _dot(_normalize((q1 - p) + (q2 - s)), wrapaxis) < 0
    q1, q2 = _where3(flip, o1, q1), _where3(flip, o2, q2)
    far = _dot(q1 + q2, (q1 - p) + (q2 - s)) < 0
    r1 = _where3(rechoose, q1, r1)
    r2 = _where3(rechoose, q2, r2)
    far = rechoose & far

    angle = _angle(r1, r2)
    angle = torch.where(far, -(2 * math.pi - angle), angle)
    arc = R * angle

    code = torch.where(constrained, code_c, WRAPPED)
    code = torch.where(inside, INSIDE_RADIUS, torch.where(crosses, code, NO_WRAP))
    return _finish(code.long(), p, s, r1, r2, arc)


def _sphere_tangent_candidates(pt: Tensor, n: Tensor, R: Tensor, dist: Tensor):
    """Tangent points from pt to the sphere in the plane with normal n through the centre."""
    y = _normalize(-pt)
    z = cross(n, y)
    a1 = torch.asin(torch.clamp(R / dist, -1.0, 1.0 - float(torch.finfo(R.dtype).eps)))
    c = torch.cos(a1)[..., None]
    sn = torch.sin(a1)[..., None]
    reach = (dist * torch.cos(a1))[..., None]
    return pt + (c * y - sn * z) * reach, pt + (c * y + sn * z) * reach


def wrap_ellipsoid(p: Tensor, s: Tensor, dimensions: Tensor, quadrant: Tensor,
                   method: int | Tensor = HYBRID) -> SegmentWrap:
    """OpenSim ``WrapEllipsoid::wrapLine`` for segments p -> s in the ellipsoid's frame.

    p, s: (..., 3); dimensions: (..., 3) radii; quadrant: (..., 2) int64 ``[axis, sign]``;
    method: PathWrap method (HYBRID, MIDPOINT, AXIAL), int or (...,) int64.

    OpenSim's construction: the chord p -> s must cut the ellipsoid; a surface point c1 near the
    chord is found by blending "Frans" (closest point to where the chord crosses the coordinate
    plane most perpendicular to it) and "fan" (average direction from 298 chord samples to their
    closest surface points) estimates; c1 is mirrored to the active quadrant; the wrap lies in
    the plane through p, s and c1, with tangent points r1, r2 in that plane and the length of the
    polyline sampled on the ellipse every ~1 mm (as OpenSim, up to 499 pieces).
    """
    dimensions = torch.as_tensor(dimensions, dtype=p.dtype, device=p.device)
    quadrant = torch.as_tensor(quadrant, device=p.device)
    method = torch.as_tensor(method, device=p.device)
    batch = _broadcast_shapes(p.shape[:-1], s.shape[:-1], dimensions.shape[:-1],
                                   quadrant.shape[:-1], method.shape)
    p = p.expand(*batch, 3)
    s = s.expand(*batch, 3)
    dims = dimensions.expand(*batch, 3)
    axis = quadrant.expand(*batch, 2)[..., 0].long()
    sign = quadrant.expand(*batch, 2)[..., 1].long()
    method = method.expand(batch).long()

    # OpenSim works in coordinates scaled so that the radii average 1
    factor = 3.0 / dims.sum(-1)
    a = dims * factor[..., None]
    p1 = p * factor[..., None]
    p2 = s * factor[..., None]
    p1e = ((p1 / a) ** 2).sum(-1) - 1.0
    p2e = ((p2 / a) ** 2).sum(-1) - 1.0
    inside = (p1e < -0.0001) | (p2e < -0.0001)

    p1p2 = p1 - p2
    ppm = _dot(_normalize(p1), _normalize(p2)) - 1.0
    collinear = ppm.abs() < 0.0001
    f1 = p1p2 / a
    f2 = p2 / a
    aa = _dot(f1, f1)
    bb = 2.0 * _dot(f1, f2)
    cc = _dot(f2, f2) - 1.0
    disc = bb * bb - 4.0 * aa * cc
    sq = _sqrt(disc)
    l1 = _div(-bb + sq, 2.0 * aa)
    l2 = _div(-bb - sq, 2.0 * aa)
    crosses = (disc >= 0) & (l1 > 0) & (l1 < 1) & (l2 > 0) & (l2 < 1)
    code = torch.where(inside, INSIDE_RADIUS,
                       torch.where(~collinear & crosses, MANDATORY_WRAP, NO_WRAP)).long()

    # the construction below is costly: run it on the wrapping elements only
    flat = code.reshape(-1) == MANDATORY_WRAP
    r1 = torch.zeros(flat.shape[0], 3, dtype=p.dtype, device=p.device)
    r2 = torch.zeros_like(r1)
    length = torch.zeros(flat.shape[0], dtype=p.dtype, device=p.device)
    if bool(flat.any()):
        idx = torch.nonzero(flat).squeeze(-1)

        def pick(x: Tensor, width: int = 0) -> Tensor:
            return (x.reshape(-1, width) if width else x.reshape(-1))[idx]

        w_r1, w_r2, w_len = _ellipsoid_wrap(pick(p1, 3), pick(p2, 3), pick(a, 3), pick(factor),
                                            pick(p1e), pick(p2e), pick(l1), pick(l2),
                                            pick(axis), pick(sign), pick(method))
        r1 = r1.index_copy(0, idx, w_r1)
        r2 = r2.index_copy(0, idx, w_r2)
        length = length.index_copy(0, idx, w_len)
    inv = (1.0 / factor)[..., None]
    return _finish(code, p, s, r1.reshape(*batch, 3) * inv, r2.reshape(*batch, 3) * inv,
                   length.reshape(batch) / factor)


def _ellipsoid_wrap(p1, p2, a, factor, p1e, p2e, l1, l2, axis, sign, method):
    """WrapEllipsoid::wrapLine past its early exits, in normalised units (n, ...) elements.

    Returns r1, r2 (normalised) and the wrap length (normalised).
    """
    constrained = axis >= 0
    p1p2 = p1 - p2
    c_r1 = p2 + l1[..., None] * p1p2  # chord end points on the surface
    c_r2 = p2 + l2[..., None] * p1p2

    c1, mu_best, fan_weight = _ellipsoid_c1(a, c_r1, c_r2, p1p2, method)

    # mirror c1 into the active quadrant
    c1_ax = _component(c1, axis)
    flip = constrained & (_dsign(c1_ax) != sign)
    # OpenSim means to fill an unset fan weight in here, but its EQUAL_WITHIN_ERROR(-inf, -inf)
    # is false (inf - inf is NaN), so an unset weight stays -inf and c1 is only mirrored
    fw = torch.clamp(fan_weight, max=1.0)
    onehot = torch.nn.functional.one_hot(axis.clamp(min=0), 3).to(p1.dtype)
    mirrored = c1 - 2.0 * onehot * c1_ax[..., None]
    # bisection of the original and mirrored coordinate is 0: shrink it by the fan weight
    shrink = flip & (fw > 0)
    if bool(shrink.any()):
        shrunk = mirrored + onehot * (torch.clamp(fw, min=0) * c1_ax)[..., None]
        c1 = _where3(shrink, _closest_point_ellipsoid(a, shrunk), _where3(flip, mirrored, c1))
    else:
        c1 = _where3(flip, mirrored, c1)
    # the tangent-point searches start from the mirrored c1, before the fan-weight shrink
    start = _where3(flip, mirrored, c1)

    # wrapping plane through p1, p2 and c1
    vs = _normalize(cross(p1p2, p1 - c1))
    vs4 = -_dot(vs, c1)
    r1 = _ellipsoid_tangent_point(p1, p1e, start, a, vs, vs4)
    r2 = _ellipsoid_tangent_point(p2, p2e, start, a, vs, vs4)

    far = torch.zeros_like(constrained)
    length, w1, w2, n_seg = _ellipsoid_arc(r1, r2, a, vs, vs4, far, factor)
    wrong_way = ((_dot(_normalize(p1 - r1), _normalize(w1 - r1)) > 0)
                 | (_dot(_normalize(p2 - r2), _normalize(w2 - r2)) > 0))
    far = constrained & (n_seg >= 2) & wrong_way
    if bool(far.any()):
        length_far, _, _, _ = _ellipsoid_arc(r1, r2, a, vs, vs4, far, factor)
        length = torch.where(far, length_far, length)
    return r1, r2, length


def _ellipsoid_c1(a: Tensor, r1: Tensor, r2: Tensor, p1p2: Tensor, method: Tensor):
    """The surface point c1 that fixes the wrapping plane (hybrid / axial / midpoint).

    Returns ``(c1, mu_best, fan_weight)``; fan_weight is -inf where OpenSim leaves it unset.
    """
    r1r2 = r2 - r1
    mu = _normalize(p1p2).abs()
    # Frans: where the chord crosses each coordinate plane, and the 2-d closest point there
    # (a chord parallel to a coordinate plane never crosses it: OpenSim's t is NaN there, and
    # that axis, with mu = 0, is never the one used)
    crossing = r1r2.abs() > 1e-12
    t = torch.where(crossing, -r1 / torch.where(crossing, r1r2, torch.ones_like(r1r2)),
                    torch.zeros_like(r1))
    t_sv = r1[..., None, :] + t[..., :, None] * r1r2[..., None, :]  # (..., 3 planes, 3)
    t_c1 = torch.stack([_closest_point_ellipsoid(a, t_sv[..., i, :], special_axis=i)
                        for i in range(3)], -2)
    best = torch.argmax(mu, -1)  # first maximum, as OpenSim's strict '>' scan
    mu_best = torch.gather(mu, -1, best[..., None]).squeeze(-1)
    t_best = torch.gather(t, -1, best[..., None]).squeeze(-1)
    frans_c1 = torch.gather(t_c1, -2, best[..., None, None].expand(*best.shape, 1, 3)).squeeze(-2)

    hybrid = method == HYBRID
    axial = method == AXIAL
    # fade the Frans estimate out where its chord sample leaves the r1 -> r2 segment
    blend = _ELL_SV_BOUNDARY_BLEND
    s_fade = torch.where((t_best < 0) | (t_best > 1), 0.0,
                         torch.where(t_best < blend, t_best / blend,
                                     torch.where(t_best > 1 - blend, (1 - t_best) / blend, 1.0)))
    faded = _ELL_MU_BLEND_MIN + s_fade * (mu_best - _ELL_MU_BLEND_MIN)
    mu_best = torch.where(hybrid & (mu_best > _ELL_MU_BLEND_MIN) & (s_fade < 1), faded, mu_best)

    use_frans = axial | (hybrid & (mu_best > _ELL_MU_BLEND_MIN))
    c1 = torch.zeros_like(r1)
    c1 = _where3(use_frans, frans_c1, c1)
    fan_weight = torch.full_like(mu_best, -math.inf)

    use_fan = hybrid & (mu_best < _ELL_MU_BLEND_MAX)
    sv_mid = r1 + 0.5 * r1r2
    if bool(use_fan.any()):
        samples = torch.arange(1, _ELL_NUM_FAN_SAMPLES - 1, dtype=r1.dtype, device=r1.device)
        sv = r1[..., None, :] + (samples / _ELL_NUM_FAN_SAMPLES)[:, None] * r1r2[..., None, :]
        blades = _normalize(_closest_point_ellipsoid(a[..., None, :], sv) - sv)
        fan_c1 = _closest_point_ellipsoid(a, sv_mid + _normalize(blades.sum(-2)))
        tt = ((mu_best - _ELL_MU_BLEND_MIN) / (_ELL_MU_BLEND_MAX - _ELL_MU_BLEND_MIN))[..., None]
        blended = _closest_point_ellipsoid(a, tt * c1 + (1 - tt) * fan_c1)
        full_fan = mu_best <= _ELL_MU_BLEND_MIN
        c1 = _where3(use_fan, _where3(full_fan, fan_c1, blended), c1)
        fan_weight = torch.where(use_fan, torch.where(full_fan, 1.0, 1 - tt[..., 0]), fan_weight)

    midpoint = ~hybrid & ~axial
    c1 = _where3(midpoint, _closest_point_ellipsoid(a, sv_mid), c1)
    return c1, mu_best, fan_weight


def _closest_point_ellipsoid(a: Tensor, u: Tensor, special_axis: int = -1) -> Tensor:
    """WrapEllipsoid::findClosestPoint (Eberly, Graphics Gems IV) for radii a, point u.

    special_axis = i solves the 2-d problem in the plane u_i = const, as OpenSim's Frans step
    does; -1 picks that reduction automatically for points on a coordinate plane (the narrowest
    such cross-section) and otherwise solves the 3-d problem.
    """
    a, u = torch.broadcast_tensors(a, u)
    planes = [(1, 2), (2, 0), (0, 1)]  # OpenSim's argument order for each reduced axis
    if special_axis >= 0:
        i, j = planes[special_axis]
        x, y = _closest_point_ellipse(a[..., i], a[..., j], u[..., i], u[..., j])
        return torch.stack(_assemble(u, special_axis, i, j, x, y), -1)

    near = u.abs() <= _ROUNDOFF_ERROR
    result = _closest_point_ellipsoid_3d(a, u)
    if bool(near.any()):
        sums = a.sum(-1, keepdim=True) - a  # the cross-section radii left for each axis
        sums = torch.where(near, sums, torch.full_like(sums, math.inf))
        pick = torch.argmin(sums, -1)
        any_near = near.any(-1)
        for k in range(3):
            i, j = planes[k]
            x, y = _closest_point_ellipse(a[..., i], a[..., j], u[..., i], u[..., j])
            reduced = torch.stack(_assemble(u, k, i, j, x, y), -1)
            result = _where3(any_near & (pick == k), reduced, result)
    return result


def _assemble(u: Tensor, k: int, i: int, j: int, x: Tensor, y: Tensor) -> list[Tensor]:
    comps = [None, None, None]
    comps[k] = u[..., k]
    comps[i] = x
    comps[j] = y
    return comps


def _eberly_3d_residual(t, a2, au2):
    P = t[..., None] + a2
    f = (P[..., 0] * P[..., 1] * P[..., 2]) ** 2 - (
        au2[..., 0] * (P[..., 1] * P[..., 2]) ** 2 + au2[..., 1] * (P[..., 0] * P[..., 2]) ** 2
        + au2[..., 2] * (P[..., 0] * P[..., 1]) ** 2)
    PQ, PR, QR = P[..., 0] * P[..., 1], P[..., 0] * P[..., 2], P[..., 1] * P[..., 2]
    PQR = PQ * P[..., 2]
    fp = 2.0 * (PQR * (QR + PR + PQ) - au2[..., 0] * QR * (P[..., 1] + P[..., 2])
                - au2[..., 1] * PR * (P[..., 0] + P[..., 2])
                - au2[..., 2] * PQ * (P[..., 0] + P[..., 1]))
    return f, fp


def _closest_point_ellipsoid_3d(a: Tensor, u: Tensor) -> Tensor:
    a2 = a * a
    au2 = a2 * u * u
    outside = ((u / a) ** 2).sum(-1) >= 1.0
    t = torch.where(outside, a.amax(-1) * _norm(u), torch.zeros_like(u[..., 0])).detach()
    with torch.no_grad():
        done = torch.zeros_like(outside)
        for step in range(_NEWTON_STEPS):
            f, fp = _eberly_3d_residual(t, a2, au2)
            delta = _div(f, fp)
            done = done | (delta.abs() < _NEWTON_STEP_TOL)
            t = torch.where(done, t, t - delta)
            if step % 8 == 7 and bool(done.all()):
                break
    # one Newton step with gradients: the implicit-function derivative of the root
    f, fp = _eberly_3d_residual(t, a2, au2)
    t = t - _div(f, fp)
    return a2 * u / (t[..., None] + a2)


def _eberly_2d_residual(t, a2, b2, a2u2, b2v2):
    P = t + a2
    Q = t + b2
    f = P * P * Q * Q - a2u2 * Q * Q - b2v2 * P * P
    fp = 2.0 * (P * Q * (P + Q) - a2u2 * Q - b2v2 * P)
    return f, fp


def _closest_point_ellipse(a: Tensor, b: Tensor, u: Tensor, v: Tensor):
    """WrapEllipsoid::closestPointToEllipse: closest point on (x/a)^2 + (y/b)^2 = 1 to (u, v)."""
    a2, b2 = a * a, b * b
    a2u2, b2v2 = a2 * u * u, b2 * v * v
    near_x = u.abs() <= _ROUNDOFF_ERROR
    near_y = v.abs() <= _ROUNDOFF_ERROR

    outside = (u / a) ** 2 + (v / b) ** 2 >= 1.0
    t = torch.where(outside, torch.maximum(a, b) * torch.sqrt(u * u + v * v),
                    torch.zeros_like(u)).detach()
    with torch.no_grad():
        done = near_x | near_y
        for step in range(_NEWTON_STEPS):
            f, fp = _eberly_2d_residual(t, a2, b2, a2u2, b2v2)
            delta = _div(f, fp)
            done = done | (delta.abs() < _NEWTON_STEP_TOL)
            t = torch.where(done, t, t - delta)
            if step % 8 == 7 and bool(done.all()):
                break
    f, fp = _eberly_2d_residual(t, a2, b2, a2u2, b2v2)
    t = t - _div(f, fp)
    x = a2 * u / (t + a2)
    y = b2 * v / (t + b2)

    # points on the coordinate axes
    sgn_u = torch.where(u < 0, -1.0, 1.0).to(u.dtype)
    sgn_v = torch.where(v >= 0, 1.0, -1.0).to(u.dtype)
    both_x = torch.where(a < b, sgn_u * a, u)
    both_y = torch.where(a < b, v, torch.where(v < 0, -b, b))
    cap_x = (a >= b) | (v.abs() >= b - _div(a2, b))
    yx = _div(b2 * v, b2 - a2)
    nx_x = torch.where(cap_x, u, a * _sqrt((1 - (yx / b) ** 2).abs()))
    nx_y = torch.where(cap_x, sgn_v * b, yx)
    cap_y = (b >= a) | (u.abs() >= a - _div(b2, a))
    xy = _div(a2 * u, a2 - b2)
    sgn_u2 = torch.where(u >= 0, 1.0, -1.0).to(u.dtype)
    ny_x = torch.where(cap_y, sgn_u2 * a, xy)
    ny_y = torch.where(cap_y, v, b * _sqrt((1 - (xy / a) ** 2).abs()))

    both = near_x & near_y
    x = torch.where(both, both_x, torch.where(near_x, nx_x, torch.where(near_y, ny_x, x)))
    y = torch.where(both, both_y, torch.where(near_x, nx_y, torch.where(near_y, ny_y, y)))
    return x, y


def _ellipsoid_tangent_point(p: Tensor, pe: Tensor, start: Tensor, a: Tensor, vs: Tensor,
                             vs4: Tensor) -> Tensor:
    """Tangent point from p to the ellipse cut from the ellipsoid by the plane (vs, vs4).

    The tangent point lies on the polar plane of p, (p / a^2) . x = 1, and on the wrapping
    plane, so on their common line; intersecting that line with the ellipsoid gives the two
    candidates in closed form (differentiable). OpenSim's WrapEllipsoid::calcTangentPoint finds
    one of them by a damped Gauss-Newton search from ``start`` (c1, as mirrored into the active
    quadrant); we run that search (without gradients) only to learn which candidate it reaches,
    and return that candidate exactly.
    Where p lies on the surface (|p_e| < 1e-4) the tangent point is p itself.
    """
    n_p = p / (a * a)
    k = _dot(vs, n_p)
    nn = _dot(n_p, n_p)
    det = nn - k * k  # vs is unit
    alpha = _div(-vs4 * nn - k, det)
    beta = _div(1.0 + vs4 * k, det)
    q0 = alpha[..., None] * vs + beta[..., None] * n_p
    d = cross(vs, n_p)
    A = ((d / a) ** 2).sum(-1)
    B = 2.0 * (q0 * d / (a * a)).sum(-1)
    C = ((q0 / a) ** 2).sum(-1) - 1.0
    sq = _sqrt(B * B - 4.0 * A * C)
    ra = q0 + _div(-B + sq, 2.0 * A)[..., None] * d
    rb = q0 + _div(-B - sq, 2.0 * A)[..., None] * d
    with torch.no_grad():
        reached = _ellipsoid_tangent_search(p, start, a, vs, vs4)
        first = _dot(ra - reached, ra - reached) <= _dot(rb - reached, rb - reached)
    r = _where3(first, ra, rb)
    return _where3(pe.abs() < 0.0001, p, r)


def _solve_spd(A: Tensor, b: Tensor) -> Tensor:
    """Solve A x = b for small symmetric positive definite A (..., n, n) by elimination.

    Unpivoted elimination is stable for SPD matrices, and for the 4 x 4 systems of the
    tangent search it is far faster than a batched LAPACK call.
    """
    n = A.shape[-1]
    rows = [A[..., i, :] for i in range(n)]
    rhs = [b[..., i] for i in range(n)]
    for k in range(n):
        for i in range(k + 1, n):
            f = rows[i][..., k] / rows[k][..., k]
            rows[i] = rows[i] - f[..., None] * rows[k]
            rhs[i] = rhs[i] - f * rhs[k]
    x = [None] * n
    for i in reversed(range(n)):
        acc = rhs[i]
        for j in range(i + 1, n):
            acc = acc - rows[i][..., j] * x[j]
        x[i] = acc / rows[i][..., i]
    return torch.stack(x, -1)


def _ellipsoid_tangent_residual(r, d1, p, a, vs, vs4):
    nr = 2.0 * r / (a * a)
    ee = torch.stack([_dot(vs, r) + vs4, ((r / a) ** 2).sum(-1) - 1.0,
                      _dot(nr, r) + d1, _dot(nr, p) + d1], -1)
    return ee, (ee * ee).sum(-1)


def _ellipsoid_tangent_search(p, r, a, vs, vs4):
    """WrapEllipsoid::calcTangentPoint's search (no gradients), one evaluation per pass.

    The nested loops (outer Gauss-Newton passes, damping increase, step doubling) run as a
    per-element state machine so that every element follows OpenSim's own sequence of steps.
    """
    SETUP, DAMP, DOUBLE, DONE = 0, 1, 2, 3
    a2 = a * a
    d1 = -_dot(2.0 * r / a2, r)
    ee, ssq = _ellipsoid_tangent_residual(r, d1, p, a, vs, vs4)
    ssqo = ssq.clone()
    phase = torch.zeros_like(ssq, dtype=torch.long)
    nit = torch.zeros_like(phase)
    nit2 = torch.zeros_like(phase)
    lm = torch.full_like(ssq, 0.01)
    fakt = torch.ones_like(ssq)
    vt = torch.zeros(*ssq.shape, 4, dtype=r.dtype, device=r.device)
    v = torch.zeros_like(vt)
    jj = torch.zeros(*ssq.shape, 4, 4, dtype=r.dtype, device=r.device)
    dd = torch.ones_like(ssq)
    eye = torch.eye(4, dtype=r.dtype, device=r.device)
    pm = _normalize(p)
    for _ in range(4000):
        if not bool((phase != DONE).any()):
            break
        # SETUP: start an outer pass or finish
        setup = phase == SETUP
        finished = setup & ~((ssq > 1e-8) & (nit < 50))
        start = setup & ~finished
        jac = torch.zeros(*ssq.shape, 4, 4, dtype=r.dtype, device=r.device)
        jac[..., :3, 0] = vs
        jac[..., :3, 1] = 2.0 * r / a2
        jac[..., :3, 2] = 4.0 * r / a2
        jac[..., :3, 3] = 2.0 * p / a2
        jac[..., 3, 2] = 1.0
        jac[..., 3, 3] = 1.0
        pcos = _dot(_normalize(p - r), pm)
        dd = torch.where(start, torch.where(pcos > 0.1, 1.0 - pcos ** 100, 1.0), dd)
        v = torch.where(start[..., None], -(jac @ ee[..., None])[..., 0], v)
        jj = torch.where(start[..., None, None], jac @ jac.transpose(-1, -2), jj)
        nit = nit + start.long()
        nit2 = torch.where(start, 0, nit2)
        phase = torch.where(finished, DONE, torch.where(start, DAMP, phase))

        # DAMP: raise the damping until the residual drops
        damp = phase == DAMP
        damp_go = damp & ~start & (ssq >= ssqo) & (nit2 < 1000)
        damp_end = damp & ~start & ~damp_go
        diag = torch.diagonal(jj, dim1=-2, dim2=-1)
        mat = jj * (1 - eye) + torch.diag_embed(diag * (1.0 + lm[..., None]))
        mat = torch.where(damp_go[..., None, None], mat, eye)
        step = dd[..., None] * _solve_spd(mat, v) / 16.0
        vt = torch.where(damp_go[..., None], step, vt)
        lm = torch.where(damp_go, lm * 4.0, torch.where(damp_end, lm / 8.0, lm))
        nit2 = torch.where(damp_go, nit2 + 1, torch.where(damp_end, 0, nit2))
        fakt = torch.where(damp_end, 0.5, fakt)
        phase = torch.where(damp_end, DOUBLE, phase)

        # DOUBLE: double the step while the residual keeps dropping, then undo the last one
        dbl = (phase == DOUBLE) & ~damp_end
        dbl_go = dbl & (ssq <= ssqo) & (nit2 < 1000)
        dbl_end = dbl & ~dbl_go
        fakt = torch.where(dbl_go, fakt * 2.0, fakt)
        scale = torch.where(damp_go, 1.0,
                            torch.where(dbl_go, fakt, torch.where(dbl_end, -fakt, 0.0)))
        moved = damp_go | dbl_go | dbl_end
        r = r + (scale[..., None] * vt[..., :3]) * moved[..., None]
        d1 = d1 + scale * vt[..., 3] * moved
        ee_new, ssq_new = _ellipsoid_tangent_residual(r, d1, p, a, vs, vs4)
        ee = torch.where(moved[..., None], ee_new, ee)
        ssqo = torch.where(damp_go | dbl_go, ssq, torch.where(dbl_end, ssq_new, ssqo))
        ssq = torch.where(moved, ssq_new, ssq)
        nit2 = torch.where(dbl_go, nit2 + 1, nit2)
        phase = torch.where(dbl_end, SETUP, phase)
    return r


def _ellipsoid_arc(r1, r2, a, vs, vs4, far, factor):
    """WrapEllipsoid::CalcDistanceOnEllipsoid: polyline length from r1 to r2 in the plane.

    The polyline joins the rays from the plane point a0 (on the coordinate axis most normal to
    the plane) through equal angle steps, each cut with the ellipsoid, in N = |r1 - r2| / 1 mm
    pieces (1 <= N <= 499). Returns (length, w1, w2, N) with w1, w2 the second and the
    second-to-last polyline points (normalised units).
    """
    chord_len = _norm(r1 - r2) / factor
    n_seg = torch.clamp(torch.floor(chord_len.detach() / _ELL_SEGMENT), min=1,
                        max=_ELL_MAX_SEGMENTS)
    k_max = int(n_seg.max().item()) if n_seg.numel() else 1

    imax = torch.argmax(vs.abs(), -1)
    vs_i = torch.gather(vs, -1, imax[..., None]).squeeze(-1)
    mu = _div(-vs4, vs_i)
    a0 = torch.nn.functional.one_hot(imax, 3).to(r1.dtype) * mu[..., None]
    ar1 = _normalize(r1 - a0)
    ar2 = _normalize(r2 - a0)
    phi0 = _angle(ar1, ar2)
    dphi = torch.where(far, -(2 * math.pi - phi0), phi0) / n_seg
    vsz = _normalize(cross(ar1, ar2))
    vsy = cross(vsz, ar1)

    j = torch.arange(k_max + 1, dtype=r1.dtype, device=r1.device)
    phi = j * dphi[..., None]  # (..., k_max + 1)
    ray = (torch.cos(phi)[..., None] * ar1[..., None, :]
           + torch.sin(phi)[..., None] * vsy[..., None, :])
    f1 = ray / a[..., None, :]
    f2 = (a0 / a)[..., None, :]
    qa = _dot(f1, f1)
    qb = 2.0 * _dot(f1, f2)
    qc = _dot(f2, f2) - 1.0
    mu3 = _div(-qb + _sqrt(qb * qb - 4.0 * qa * qc), 2.0 * qa)
    pts = a0[..., None, :] + mu3[..., None] * ray
    jj = j.expand_as(phi)
    nn = n_seg[..., None]
    pts = torch.where((jj == 0)[..., None], r1[..., None, :], pts)
    pts = torch.where((jj >= nn)[..., None], r2[..., None, :], pts)
    length = _norm(pts[..., 1:, :] - pts[..., :-1, :])
    length = torch.where(jj[..., 1:] <= nn, length, torch.zeros_like(length)).sum(-1)
    idx_last = (n_seg - 1).long().clamp(min=0)
    w1 = pts[..., min(1, k_max), :]
    w2 = torch.gather(pts, -2, idx_last[..., None, None].expand(*idx_last.shape, 1, 3)).squeeze(-2)
    return length, w1, w2, n_seg


# --------------------------------------------------------------------------------------------
# wrap object table and frames
# --------------------------------------------------------------------------------------------
@dataclass
class WrapObjectTable:
    """The wrap objects of a model as tensors, indexed by object number.

    kind: (n,) int64 CYLINDER / SPHERE / ELLIPSOID; radius, length: (n,); dimensions: (n, 3);
    quadrant: (n, 2) int64 ``[axis, sign]``; active: (n,) bool; rotation: (n, 3, 3) and
    translation: (n, 3), each object's frame in its body's frame.
    """

    kind: Tensor
    radius: Tensor
    length: Tensor
    dimensions: Tensor
    quadrant: Tensor
    active: Tensor
    rotation: Tensor
    translation: Tensor

    @property
    def n_objects(self) -> int:
        return int(self.kind.shape[0])

    def to(self, device: torch.device | str | None = None,
           dtype: torch.dtype | None = None) -> "WrapObjectTable":
        """The table on another device and/or with another floating dtype."""
        def move(x: Tensor) -> Tensor:
            return x.to(device=device, dtype=dtype if x.is_floating_point() else None)
        return WrapObjectTable(*(move(getattr(self, f)) for f in _TABLE_FIELDS))

    def take(self, index: Tensor) -> "WrapObjectTable":
        """The objects at index (k,) int64, in that order (repeats allowed)."""
        index = torch.as_tensor(index, dtype=torch.long, device=self.kind.device)
        return WrapObjectTable(*(getattr(self, f)[index] for f in _TABLE_FIELDS))

    @classmethod
    def from_specs(cls, specs: Sequence, dtype: torch.dtype = torch.float64,
                   device: torch.device | str | None = None) -> "WrapObjectTable":
        """Build the table from parsed wrap objects (plain values, in model order).

        Each spec needs ``name``, ``kind`` ("cylinder" / "sphere" / "ellipsoid" or OpenSim's
        class names), ``quadrant``, ``active``, ``radius``, ``length``, ``dimensions`` and the
        object's pose in its body: either ``frame`` with ``R`` (3x3) and ``p`` (3) — the
        parser's :class:`torchmsk.model.spec.WrapObjectSpec` — or OpenSim's
        ``xyz_body_rotation`` and ``translation``. Raises ModelError for unknown kinds,
        quadrants or invalid sizes, naming the object (and ``where`` when the spec has it).
        """
        kinds, quads, rots, trans = [], [], [], []
        for spec in specs:
            where = f"{spec.where}: " if getattr(spec, "where", "") else ""
            label = f"{where}wrap object '{spec.name}'"
            if spec.kind not in _KIND_BY_NAME:
                raise ModelError(
                    f"{label} is a {spec.kind}; torchmsk wraps over WrapCylinder, WrapSphere and "
                    "WrapEllipsoid only (replace the object or remove its PathWraps).")
            kind = _KIND_BY_NAME[spec.kind]
            size_ok = {CYLINDER: spec.radius >= 0 and spec.length >= 0,
                       SPHERE: spec.radius >= 0,
                       ELLIPSOID: min(spec.dimensions) > 0}[kind]
            if not size_ok:
                raise ModelError(
                    f"{label} ({spec.kind}) has radius {spec.radius}, length {spec.length}, "
                    f"dimensions {tuple(spec.dimensions)}; OpenSim requires a non-negative "
                    "radius and length and positive ellipsoid dimensions.")
            try:
                quads.append(parse_quadrant(spec.quadrant))
            except ModelError as err:
                raise ModelError(f"{label}: {err}") from None
            kinds.append(kind)
            frame = getattr(spec, "frame", None)
            if hasattr(frame, "R") and hasattr(frame, "p"):
                rots.append(torch.as_tensor(frame.R, dtype=dtype, device=device).reshape(3, 3))
                trans.append(torch.as_tensor(frame.p, dtype=dtype, device=device).reshape(3))
            else:
                angles = torch.as_tensor(tuple(spec.xyz_body_rotation), dtype=dtype, device=device)
                rots.append(body_fixed_xyz_rotation(angles.reshape(3)))
                trans.append(torch.as_tensor(tuple(spec.translation), dtype=dtype,
                                             device=device).reshape(3))

        def t(values, **kw):
            return torch.tensor(values, device=device, **kw)

        n = len(specs)
        return cls(
            kind=t(kinds, dtype=torch.long).reshape(n),
            radius=t([float(s.radius) for s in specs], dtype=dtype).reshape(n),
            length=t([float(s.length) for s in specs], dtype=dtype).reshape(n),
            dimensions=t([tuple(map(float, s.dimensions)) for s in specs],
                         dtype=dtype).reshape(n, 3),
            quadrant=t(quads, dtype=torch.long).reshape(n, 2),
            active=t([bool(s.active) for s in specs], dtype=torch.bool).reshape(n),
            rotation=torch.stack(rots) if n else torch.zeros(0, 3, 3, dtype=dtype, device=device),
            translation=torch.stack(trans) if n else torch.zeros(0, 3, dtype=dtype, device=device),
        )


def path_wrap_tables(wraps: Sequence[Sequence], object_index: dict[str, int],
                     muscle_names: Sequence[str] | None = None,
                     device: torch.device | str | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """wrapped_path's per-muscle slot tables from parsed PathWraps.

    wraps: for each muscle, its PathWrapSet in order; each entry has ``wrap_object`` (a name),
        ``range`` (two ints) and ``method`` (string) — :class:`torchmsk.model.spec.PathWrapSpec`.
    object_index: wrap object name -> row of the WrapObjectTable.
    Returns ``(wrap_object (M, W), wrap_range (M, W, 2), wrap_method (M, W))`` int64, padded
    with -1 / -1 / HYBRID; W is the largest PathWrapSet (at least 1).
    """
    M = len(wraps)
    W = max([len(w) for w in wraps], default=0) or 1
    obj = torch.full((M, W), -1, dtype=torch.long)
    rng = torch.full((M, W, 2), -1, dtype=torch.long)
    meth = torch.full((M, W), HYBRID, dtype=torch.long)
    for m, row in enumerate(wraps):
        for k, pw in enumerate(row):
            who = f"muscle '{muscle_names[m]}'" if muscle_names else f"muscle {m}"
            if pw.wrap_object not in object_index:
                raise ModelError(f"{who} wraps over '{pw.wrap_object}', which is not a wrap "
                                 "object of the model; fix the PathWrap's <wrap_object>.")
            obj[m, k] = object_index[pw.wrap_object]
            rng[m, k, 0], rng[m, k, 1] = (int(v) for v in pw.range)
            try:
                meth[m, k] = parse_wrap_method(pw.method)
            except ModelError as err:
                raise ModelError(f"{who}: {err}") from None
    return obj.to(device), rng.to(device), meth.to(device)


_TABLE_FIELDS = ("kind", "radius", "length", "dimensions", "quadrant", "active", "rotation",
                 "translation")


def body_fixed_xyz_rotation(angles: Tensor) -> Tensor:
    """SimTK ``Rotation::setRotationToBodyFixedXYZ``: R = Rx(a0) Ry(a1) Rz(a2).

    angles: (..., 3) -> (..., 3, 3).
    """
    c, s = torch.cos(angles), torch.sin(angles)
    one, zero = torch.ones_like(c[..., 0]), torch.zeros_like(c[..., 0])
    rx = torch.stack([one, zero, zero, zero, c[..., 0], -s[..., 0], zero, s[..., 0], c[..., 0]],
                     -1).reshape(*angles.shape[:-1], 3, 3)
    ry = torch.stack([c[..., 1], zero, s[..., 1], zero, one, zero, -s[..., 1], zero, c[..., 1]],
                     -1).reshape(*angles.shape[:-1], 3, 3)
    rz = torch.stack([c[..., 2], -s[..., 2], zero, s[..., 2], c[..., 2], zero, zero, zero, one],
                     -1).reshape(*angles.shape[:-1], 3, 3)
    return rx @ ry @ rz


def wrap_object_frames(body_R: Tensor, body_p: Tensor,
                       objects: WrapObjectTable) -> tuple[Tensor, Tensor]:
    """Each wrap object's frame in ground from its body's pose.

    body_R: (..., n_objects, 3, 3), body_p: (..., n_objects, 3): the pose in ground of the body
    owning each object (gather body poses by the object's frame index first).
    Returns ``(object_R, object_p)`` with the same shapes.
    """
    R = body_R @ objects.rotation.to(body_R)
    p = body_p + (body_R @ objects.translation.to(body_p)[..., None])[..., 0]
    return R, p


# --------------------------------------------------------------------------------------------
# GeometryPath::applyWrapObjects
# --------------------------------------------------------------------------------------------
@dataclass
class WrappedPath:
    """Musculotendon paths after wrapping.

    length: (..., M) path length (straight parts plus wrap arcs), OpenSim's
        ``GeometryPath::getLength``.
    wrapped: (..., M, W) bool, whether PathWrap slot w of muscle m wraps.
    r1, r2: (..., M, W, 3) the slot's tangent points in ground (zero where not wrapped).
    arc_length: (..., M, W) length over the wrap surface (0 where not wrapped).
    """

    length: Tensor
    wrapped: Tensor
    r1: Tensor
    r2: Tensor
    arc_length: Tensor


def _gather_nodes(x: Tensor, idx: Tensor) -> Tensor:
    """x (B, M, N, ...) gathered along N by idx (B, M, K)."""
    extra = x.shape[3:]
    index = idx.reshape(*idx.shape, *([1] * len(extra))).expand(*idx.shape, *extra)
    return torch.gather(x, 2, index)


class _Nodes:
    """The current path of every muscle as a padded, compacted list of nodes.

    pos: (B, M, N, 3) ground positions; arc: (B, M, N) wrap length carried by a second wrap
    point; meta: (B, M, N, 5) int64 [valid, base point index (-1 for wrap points), owning slot
    (-1 for path points), wrap object id (-1 for path points), is second wrap point].
    """

    VALID, BASE, SLOT, OBJ, SECOND = range(5)

    def __init__(self, pos: Tensor, arc: Tensor, meta: Tensor):
        self.pos, self.arc, self.meta = pos, arc, meta

    def field(self, k: int) -> Tensor:
        return self.meta[..., k]

    @property
    def valid(self) -> Tensor:
        return self.field(self.VALID) == 1

    def permute(self, idx: Tensor) -> "_Nodes":
        return _Nodes(_gather_nodes(self.pos, idx), _gather_nodes(self.arc, idx),
                      _gather_nodes(self.meta, idx))

    def compact(self) -> "_Nodes":
        """Move valid nodes to the front, keeping their order."""
        idx = torch.sort((~self.valid).to(torch.uint8), dim=-1, stable=True).indices
        return self.permute(idx)

    def remove_slot(self, slot: Tensor, where: Tensor) -> "_Nodes":
        """Drop the wrap points of PathWrap slot (B, M) where (B, M) is True."""
        drop = where[..., None] & (self.field(self.SLOT) == slot[..., None])
        meta = self.meta.clone()
        meta[..., self.VALID] = torch.where(drop, 0, meta[..., self.VALID])
        return _Nodes(self.pos, self.arc, meta).compact()

    def insert_pair(self, at: Tensor, where: Tensor, pos1: Tensor, pos2: Tensor, arc: Tensor,
                    slot: Tensor, obj: Tensor) -> "_Nodes":
        """Insert the wrap points (pos1, pos2) of slot before node index at (B, M)."""
        B, M, N = self.meta.shape[:3]
        j = torch.arange(N, device=at.device).expand(B, M, N)
        a = at[..., None]
        src = torch.where(j < a, j, torch.where(j == a, N, torch.where(j == a + 1, N + 1, j - 2)))
        src = torch.where(where[..., None], src, j)
        zero = torch.zeros_like(slot)
        one = torch.ones_like(slot)
        meta1 = torch.stack([one, -one, slot, obj, zero], -1)
        meta2 = torch.stack([one, -one, slot, obj, one], -1)
        cat = _Nodes(torch.cat([self.pos, pos1[:, :, None], pos2[:, :, None]], 2),
                     torch.cat([self.arc, torch.zeros_like(arc)[:, :, None], arc[:, :, None]], 2),
                     torch.cat([self.meta, meta1[:, :, None], meta2[:, :, None]], 2))
        return cat.permute(src)

    def segments(self) -> tuple[Tensor, Tensor]:
        """Per segment k (node k -> k+1): (both nodes valid, both on the same wrap object)."""
        valid = self.valid[..., :-1] & self.valid[..., 1:]
        obj = self.field(self.OBJ)
        same = (obj[..., :-1] >= 0) & (obj[..., :-1] == obj[..., 1:])
        return valid, same


class _GroundCache:
    """OpenSim's Position-stage cache of each wrap point's location in ground.

    ``Point::getLocationInGround`` computes a PathWrapPoint's ground location the first time it
    is asked for in a state and then keeps it, although ``applyWrapObjects`` moves the point on
    later passes (``setLocation``). Straight-segment lengths (``calcPathLength``,
    ``calcPathLengthChange``) read that cached value, wrapping (``wrapPathSegment``) reads the
    current one. OpenSim 4.6's lengths of paths with several PathWraps depend on this, so we keep
    the same cache: pos (B, M, 2 W + 1, 3) and known (B, M, 2 W + 1), two entries per slot and
    a spare one that absorbs path points.
    """

    def __init__(self, B: int, M: int, W: int, like: Tensor):
        self.pos = torch.zeros(B, M, 2 * W + 1, 3, dtype=like.dtype, device=like.device)
        self.known = torch.zeros(B, M, 2 * W + 1, dtype=torch.bool, device=like.device)

    def _key(self, nodes: _Nodes, mask: Tensor) -> Tensor:
        """(B, M, N) cache slot of each wrap node (2 slot + second), the spare slot elsewhere."""
        spare = self.known.shape[-1] - 1
        key = 2 * nodes.field(_Nodes.SLOT) + nodes.field(_Nodes.SECOND)
        return torch.where(mask & nodes.valid & (nodes.field(_Nodes.SLOT) >= 0), key, spare)

    def touch(self, nodes: _Nodes, asked: Tensor) -> None:
        """Record the current ground location of wrap nodes asked (B, M, N) for the first time."""
        key = self._key(nodes, asked)
        current = self.pos.scatter(2, key[..., None].expand(*key.shape, 3), nodes.pos)
        asked_slot = torch.zeros_like(self.known).scatter(2, key, True)
        asked_slot[..., -1] = False
        fresh = asked_slot & ~self.known
        self.pos = torch.where(fresh[..., None], current, self.pos)
        self.known = self.known | asked_slot

    def positions(self, nodes: _Nodes) -> Tensor:
        """Node positions as straight-segment lengths see them: cached ones for wrap points."""
        key = self._key(nodes, torch.ones_like(nodes.valid))
        known = torch.gather(self.known, 2, key)
        cached = torch.gather(self.pos, 2, key[..., None].expand(*key.shape, 3))
        return torch.where(known[..., None], cached, nodes.pos)

    def path_length(self, nodes: _Nodes) -> Tensor:
        """GeometryPath::calcPathLength: straight parts (cached ends) plus the wrap lengths."""
        self.touch(nodes, nodes.valid)
        pos = self.positions(nodes)
        valid, same = nodes.segments()
        d = pos[..., 1:, :] - pos[..., :-1, :]
        straight = _norm(torch.where(valid[..., None], d, torch.ones_like(d)))
        seg = torch.where(same, nodes.arc[..., 1:], straight)
        return torch.where(valid, seg, torch.zeros_like(seg)).sum(-1)


def _take(x: Tensor, idx: Tensor, dim: int) -> Tensor:
    return torch.take_along_dim(x, idx, dim=dim)


def _to_local(R: Tensor, v: Tensor) -> Tensor:
    """R^T v for R (..., 3, 3), v (..., 3)."""
    return (R * v[..., :, None]).sum(-2)


def _to_ground(R: Tensor, v: Tensor) -> Tensor:
    """R v for R (..., 3, 3), v (..., 3)."""
    return (R * v[..., None, :]).sum(-1)


def _wrap_segments(kind: int, p: Tensor, s: Tensor, obj: Tensor, objects: WrapObjectTable,
                   single: Tensor, method: Tensor) -> SegmentWrap:
    """Dispatch one wrap object kind over segments p, s (..., 3) in object frames."""
    o = obj.clamp(min=0)
    quad = objects.quadrant.to(p.device)[o]
    if kind == CYLINDER:
        return wrap_cylinder(p, s, objects.radius.to(p)[o], objects.length.to(p)[o], quad,
                             single_wrap=single)
    if kind == SPHERE:
        return wrap_sphere(p, s, objects.radius.to(p)[o], quad)
    return wrap_ellipsoid(p, s, objects.dimensions.to(p)[o], quad, method=method)


def wrapped_path(points: Tensor, active: Tensor, wrap_object: Tensor, wrap_range: Tensor,
                 objects: WrapObjectTable, object_R: Tensor, object_p: Tensor,
                 wrap_method: Tensor | None = None) -> WrappedPath:
    """OpenSim ``GeometryPath`` length with wrapping (``computePath`` / ``applyWrapObjects``).

    points: (..., M, P, 3) path points of M muscles in ground, PathPointSet order, padded to P.
    active: (..., M, P) bool; False for inactive conditional points and for padding.
    wrap_object: (M, W) int64 object index per PathWrap slot, -1 for unused (trailing) slots.
    wrap_range: (M, W, 2) int64 PathWrap ``range``, 1-based into the PathPointSet counting
        inactive points, -1 (or < 1) for the first / last point.
    objects: the model's WrapObjectTable.
    object_R, object_p: (..., n_objects, 3, 3) and (..., n_objects, 3) object frames in ground.
    wrap_method: (M, W) int64 PathWrap methods (HYBRID default).

    For each slot in order (swapping the first two when OpenSim does), the slot's old tangent
    points are removed, every segment of the current path inside its range is wrapped, and the
    first mandatory wrap, else the wrap adding the least length, is inserted into the path. Paths
    with two or more PathWraps repeat this up to 8 times until the length changes by less than
    0.5 mm, with OpenSim's cached wrap-point locations (see _GroundCache). Returns a WrappedPath.
    """
    device, dtype = points.device, points.dtype
    M, P = points.shape[-3], points.shape[-2]
    W = wrap_object.shape[-1]
    batch = _broadcast_shapes(points.shape[:-3], active.shape[:-2], object_R.shape[:-3],
                                   object_p.shape[:-2])
    wrap_object = wrap_object.to(device).long()
    wrap_range = wrap_range.to(device).long()
    method = (torch.full_like(wrap_object, HYBRID) if wrap_method is None
              else wrap_method.to(device).long().expand(wrap_object.shape))
    used = wrap_object >= 0
    if bool((used[:, 1:] & ~used[:, :-1]).any()):
        raise ModelError("wrapped_path: wrap_object rows must list a muscle's PathWraps first "
                         "and pad with -1 after them (a used slot follows an unused one).")
    if bool((wrap_object >= objects.n_objects).any()):
        raise ModelError(f"wrapped_path: wrap_object refers to object numbers up to "
                         f"{int(wrap_object.max())} but the table has {objects.n_objects}.")
    n_wraps = used.sum(-1)  # (M,)

    B = int(math.prod(batch))
    pts = points.expand(*batch, M, P, 3).reshape(B, M, P, 3)
    act = active.expand(*batch, M, P).reshape(B, M, P)
    oR = object_R.expand(*batch, *object_R.shape[-3:]).reshape(B, -1, 3, 3)
    op = object_p.expand(*batch, *object_p.shape[-2:]).reshape(B, -1, 3)

    # paths with one PathWrap take a single pass, paths with several up to eight: solve the two
    # groups (and the unwrapped paths) separately so that neither pays for the other
    length = torch.zeros(B, M, dtype=dtype, device=device)
    wrapped = torch.zeros(B, M, W, dtype=torch.bool, device=device)
    arc = torch.zeros(B, M, W, dtype=dtype, device=device)
    r1s = torch.zeros(B, M, W, 3, dtype=dtype, device=device)
    r2s = torch.zeros_like(r1s)
    for group in (n_wraps == 0, n_wraps == 1, n_wraps >= 2):
        if not bool(group.any()):
            continue
        mi = torch.nonzero(group).squeeze(-1)
        Wg = int(n_wraps[mi].max())
        g_len, g_wr, g_arc, g_r1, g_r2 = _apply_wraps(
            pts[:, mi], act[:, mi], wrap_object[mi, :Wg], wrap_range[mi, :Wg], method[mi, :Wg],
            objects, oR, op)
        length = length.index_copy(1, mi, g_len)
        pad = W - Wg
        wrapped = wrapped.index_copy(1, mi, torch.nn.functional.pad(g_wr, (0, pad)))
        arc = arc.index_copy(1, mi, torch.nn.functional.pad(g_arc, (0, pad)))
        r1s = r1s.index_copy(1, mi, torch.nn.functional.pad(g_r1, (0, 0, 0, pad)))
        r2s = r2s.index_copy(1, mi, torch.nn.functional.pad(g_r2, (0, 0, 0, pad)))
    return WrappedPath(length=length.reshape(*batch, M), wrapped=wrapped.reshape(*batch, M, W),
                       r1=r1s.reshape(*batch, M, W, 3), r2=r2s.reshape(*batch, M, W, 3),
                       arc_length=arc.reshape(*batch, M, W))


def _apply_wraps(pts: Tensor, act: Tensor, wrap_object: Tensor, wrap_range: Tensor,
                 method: Tensor, objects: WrapObjectTable, oR: Tensor, op: Tensor):
    """applyWrapObjects + calcPathLength for flat batch B and muscles M (see wrapped_path).

    Returns (length (B, M), wrapped (B, M, W), arc (B, M, W), r1, r2 (B, M, W, 3)).
    """
    B, M = pts.shape[:2]
    W = wrap_object.shape[-1]
    device, dtype = pts.device, pts.dtype
    n_wraps = (wrap_object >= 0).sum(-1)
    nodes = _nodes_from(pts, act, W)
    cache = _GroundCache(B, M, W, pts)
    wrapped = torch.zeros(B, M, W, dtype=torch.bool, device=device)
    arc = torch.zeros(B, M, W, dtype=dtype, device=device)
    r1s = torch.zeros(B, M, W, 3, dtype=dtype, device=device)
    r2s = torch.zeros(B, M, W, 3, dtype=dtype, device=device)
    frozen = torch.zeros(B, M, dtype=torch.bool, device=device)
    swapped = torch.zeros(B, M, dtype=torch.bool, device=device)
    last_length = torch.full((B, M), math.inf, dtype=dtype, device=device)
    single = (n_wraps == 1).expand(B, M)
    slots = torch.arange(W, device=device)
    n_passes = _PATH_MAX_PASSES if bool((n_wraps >= 2).any()) else 1

    for kk in range(n_passes if W else 0):
        results = []
        for i in range(W):
            has = (n_wraps > i).expand(B, M) & ~frozen
            slot = (torch.where(swapped, 1 - i, i) if (kk > 0 and i < 2)
                    else torch.full((B, M), i, dtype=torch.long, device=device))
            nodes = nodes.remove_slot(slot, has)
            this = has[..., None] & (slots == slot[..., None])
            wrapped = wrapped & ~this
            nodes, result, best, aborted = _wrap_one_slot(
                nodes, cache, act, slot, has, wrap_object, wrap_range, method, objects, oR, op,
                single)
            frozen = frozen | aborted
            results.append(result)
            if best is not None:
                hit, b_r1, b_r2, b_arc = best
                sel = this & hit[..., None]
                wrapped = wrapped | sel
                arc = torch.where(sel, b_arc[..., None], arc)
                r1s = torch.where(sel[..., None], b_r1[:, :, None], r1s)
                r2s = torch.where(sel[..., None], b_r2[:, :, None], r2s)
        length = cache.path_length(nodes)
        done = (length - last_length).abs() < _PATH_LENGTH_TOL
        last_length = torch.where(frozen | done, last_length, length)
        frozen = frozen | done | (n_wraps < 2).expand(B, M)
        if kk == 0 and W >= 2:
            # first object missed and the second had a point inside it: swap them and retry
            swap = ~frozen & (results[0] == NO_WRAP) & (results[1] == INSIDE_RADIUS)
            swapped = swapped | swap
            nodes = nodes.remove_slot(torch.zeros_like(swapped, dtype=torch.long), swap)
            wrapped = wrapped & ~(swap[..., None] & (slots == 0))
        if bool(frozen.all()):
            break

    length = cache.path_length(nodes)
    r1s = torch.where(wrapped[..., None], r1s, torch.zeros_like(r1s))
    r2s = torch.where(wrapped[..., None], r2s, torch.zeros_like(r2s))
    arc = torch.where(wrapped, arc, torch.zeros_like(arc))
    return length, wrapped, arc, r1s, r2s


def _nodes_from(points: Tensor, active: Tensor, W: int) -> _Nodes:
    """The active path points (B, M, P, 3) in order, padded to P + 2 W nodes."""
    B, M, P = points.shape[:3]
    N = P + 2 * W
    idx = torch.sort((~active).to(torch.uint8), dim=-1, stable=True).indices
    pos = torch.gather(points, -2, idx[..., None].expand(*idx.shape, 3))
    valid = torch.gather(active, -1, idx)
    base = torch.where(valid, idx, -1)
    pad = N - P
    pos = torch.cat([pos, torch.zeros(B, M, pad, 3, dtype=points.dtype, device=points.device)], -2)
    valid = torch.cat([valid, torch.zeros(B, M, pad, dtype=torch.bool, device=points.device)], -1)
    base = torch.cat([base, torch.full((B, M, pad), -1, dtype=torch.long,
                                       device=points.device)], -1)
    minus = torch.full_like(base, -1)
    meta = torch.stack([valid.long(), base, minus, minus, torch.zeros_like(base)], -1)
    arc = torch.zeros(B, M, N, dtype=points.dtype, device=points.device)
    return _Nodes(pos, arc, meta)


def _wrap_one_slot(nodes: _Nodes, cache: _GroundCache, act: Tensor, slot: Tensor, has: Tensor,
                   wrap_object: Tensor, wrap_range: Tensor, method: Tensor,
                   objects: WrapObjectTable, oR: Tensor, op: Tensor, single: Tensor):
    """One PathWrap of applyWrapObjects's inner loop, for every muscle at once.

    Returns (nodes, result, best, aborted): the path with the slot's new wrap points, OpenSim's
    ``result[i]`` (status of the last segment tried), ``(hit, r1, r2, arc)`` of the chosen wrap
    (None if no segment was tried) and where the range held no active point.
    """
    B, M, N = nodes.meta.shape[:3]
    P = act.shape[-1]
    device = act.device
    obj = torch.gather(wrap_object.expand(B, M, -1), -1, slot[..., None]).squeeze(-1)
    obj_c = obj.clamp(min=0)
    rng = torch.gather(wrap_range.expand(B, M, -1, 2), 2,
                       slot[..., None, None].expand(B, M, 1, 2)).squeeze(2)
    meth = torch.gather(method.expand(B, M, -1), -1, slot[..., None]).squeeze(-1)
    proc = has & (obj >= 0) & objects.active.to(device)[obj_c]

    # the range's first and last active path points, and their places in the current path
    start_pt = torch.where(rng[..., 0] < 1, 0, rng[..., 0] - 1).clamp(max=P - 1)
    end_pt = torch.where(rng[..., 1] < 1, P - 1, rng[..., 1] - 1).clamp(max=P - 1)
    j = torch.arange(P, device=device)
    in_rng = act & (j >= start_pt[..., None]) & (j <= end_pt[..., None])
    any_active = in_rng.any(-1)
    jfwd = torch.where(in_rng, j, P).amin(-1)
    jrev = torch.where(in_rng, j, -1).amax(-1)
    aborted = proc & ~any_active
    proc = proc & any_active
    base = nodes.field(_Nodes.BASE)
    k = torch.arange(N, device=device)
    start = torch.where(nodes.valid & (base == jfwd[..., None]), k, N).amin(-1)
    end = torch.where(nodes.valid & (base == jrev[..., None]), k, -1).amax(-1)

    seg_valid, same = nodes.segments()
    kseg = k[:-1]
    seg_ok = (proc[..., None] & seg_valid & ~same & (kseg >= start[..., None])
              & (kseg < end[..., None]))
    if not bool(seg_ok.any()):
        return nodes, torch.zeros(B, M, dtype=torch.long, device=device), None, aborted

    # wrap the segments that need it, flattened, in their object's frame
    R = _take(oR, obj_c[..., None, None], 1)  # (B, M, 3, 3)
    o = _take(op, obj_c[..., None], 1)  # (B, M, 3)
    S = N - 1
    status = torch.zeros(B * M * S, dtype=torch.long, device=device)
    w_r1 = torch.zeros(B * M * S, 3, dtype=nodes.pos.dtype, device=device)
    w_r2 = torch.zeros_like(w_r1)
    w_arc = torch.zeros(B * M * S, dtype=nodes.pos.dtype, device=device)
    kind_now = objects.kind.to(device)[obj_c]
    for kind in (CYLINDER, SPHERE, ELLIPSOID):
        need = (seg_ok & (kind_now == kind)[..., None]).reshape(-1)
        if not bool(need.any()):
            continue
        idx = torch.nonzero(need).squeeze(-1)
        bm = idx // S  # flat (b, m)
        k = idx % S
        Rk = R.reshape(-1, 3, 3)[bm]
        ok = o.reshape(-1, 3)[bm]
        pos = nodes.pos.reshape(B * M, N, 3)
        pa = _to_local(Rk, pos[bm, k] - ok)
        pb = _to_local(Rk, pos[bm, k + 1] - ok)
        res = _wrap_segments(kind, pa, pb, obj.reshape(-1)[bm], objects, single.reshape(-1)[bm],
                             meth.reshape(-1)[bm])
        status = status.index_copy(0, idx, res.status)
        w_r1 = w_r1.index_copy(0, idx, _to_ground(Rk, res.r1) + ok)
        w_r2 = w_r2.index_copy(0, idx, _to_ground(Rk, res.r2) + ok)
        w_arc = w_arc.index_copy(0, idx, res.arc_length)
    status = status.reshape(B, M, S)
    g_r1 = w_r1.reshape(B, M, S, 3)
    g_r2 = w_r2.reshape(B, M, S, 3)
    w_arc = w_arc.reshape(B, M, S)

    # choose: the first mandatory wrap, else the wrap that lengthens the path least
    status = torch.where(seg_ok, status, -1)
    mand = status == MANDATORY_WRAP
    any_mand = mand.any(-1)
    first_mand = torch.argmax(mand.to(torch.uint8), -1)
    # wrapped segments OpenSim reaches before breaking at the first mandatory one
    opt = (status == WRAPPED) & (~any_mand[..., None] | (kseg < first_mand[..., None]))
    asked = torch.zeros_like(nodes.valid)
    asked[..., :-1] |= opt
    asked[..., 1:] |= opt
    cache.touch(nodes, asked)
    seen = cache.positions(nodes)
    qa, qb = seen[..., :-1, :], seen[..., 1:, :]
    change = _norm(qa - g_r1) + w_arc + _norm(g_r2 - qb) - _norm(qa - qb)
    best_opt = torch.argmin(torch.where(opt, change, torch.full_like(change, math.inf)), -1)
    best_k = torch.where(any_mand, first_mand, best_opt)
    hit = any_mand | opt.any(-1)
    last_k = torch.where(seg_ok, kseg, -1).amax(-1)
    last_status = torch.gather(status, -1, last_k.clamp(min=0)[..., None]).squeeze(-1)
    result = torch.where(any_mand, MANDATORY_WRAP, torch.where(last_k >= 0, last_status, NO_WRAP))
    result = torch.where(proc, result, NO_WRAP)

    bk = best_k[..., None]
    b_r1 = torch.gather(g_r1, 2, bk[..., None].expand(B, M, 1, 3)).squeeze(2)
    b_r2 = torch.gather(g_r2, 2, bk[..., None].expand(B, M, 1, 3)).squeeze(2)
    b_arc = torch.gather(w_arc, 2, bk).squeeze(2)
    nodes = nodes.insert_pair(best_k + 1, hit, b_r1, b_r2, b_arc, slot, obj)
    return nodes, result, (hit, b_r1, b_r2, b_arc), aborted
