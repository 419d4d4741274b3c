"""Muscle-path wrapping over OpenSim's wrap surfaces, batched and differentiable.

Reproduces OpenSim 4.6's ``WrapCylinder``, ``WrapSphere`` and ``WrapEllipsoid`` (``wrapLine``:
what one wrap object does to one straight path segment, in the object's own frame) and
``GeometryPath::applyWrapObjects`` (which segment of a path wraps over which object, in which
order, with ``PathWrap`` ``range``, quadrants, mandatory vs optional wraps and up to eight
re-ordering passes when a path has several wrap objects). Everything is vectorised over leading
batch dimensions; the only Python loops are over wrap slots, OpenSim's fixed ordering passes and
fixed-count iterative solvers (some of which stop early once every batch element has converged,
which does not change any result).

Conventions follow OpenSim: a cylinder's axis is its frame's z axis and it is centred on z = 0;
quadrants are ``[axis, sign]`` (``axis = -1``: unconstrained, "all"); status codes are
``WrapObject::WrapAction`` (0 noWrap, 1 insideRadius, 2 wrapped, 3 mandatoryWrap).

Deviations from OpenSim (all below 1e-6 m of path length in the reference tests unless stated):

- ``WrapEllipsoid::calcTangentPoint`` solves "r on the ellipsoid, in the wrapping plane, and the
  tangent plane at r contains p" by a damped Gauss-Newton search started at ``c1``. We solve the
  same equations in closed form (the line where the wrapping plane meets the polar plane of p,
  intersected with the ellipsoid) and keep the root on ``c1``'s side of the line p-s, which is
  the root the search converges to. OpenSim stops at a residual of 1e-8 (normalised units), so
  the two differ by ~1e-6 m in the tangent points and much less in length (length is stationary
  in the tangent point).
- Closest points on an ellipsoid (Eberly's Newton iteration, 64 steps, tolerance 1e-9) are found
  without gradient tracking and then refined by one Newton step with gradients on, which gives
  the implicit-function derivative and moves the point by < 1e-9 (normalised).
- Wrapping methods: ``hybrid`` (OpenSim's default, and the only one in arm26 and Rajagopal2016)
  and ``midpoint`` are exact; ``axial`` seeds the tangent points from OpenSim's previous wrap
  when the axial sample lies outside the chord, which is state history we do not keep: we seed
  from ``c1`` as in the other methods.
- A sphere segment passing within 1e-5 (relative) of the centre makes OpenSim reuse the previous
  wrap's tangent points (state history again); we compute them as in the generic case.
- ``applyWrapObjects`` returns early (leaving later wrap objects unevaluated) when a ``range``
  holds no active point; we do the same, per batch element.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from torchmsk.errors import ModelError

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
_NEWTON_TOL = 1e-9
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


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(-1)


def _cross(a: Tensor, b: Tensor) -> Tensor:
    a, b = torch.broadcast_tensors(a, b)
    return torch.linalg.cross(a, b, dim=-1)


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
    return torch.atan2(_norm(_cross(u, v)), _dot(u, v))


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


def _rotate(v: Tensor, axis: Tensor, angle: Tensor) -> Tensor:
    """Rotate v by angle about the unit axis (right-handed, Rodrigues)."""
    c = torch.cos(angle)[..., None]
    s = torch.sin(angle)[..., None]
    return v * c + _cross(axis, v) * s + axis * _dot(axis, v)[..., None] * (1 - c)


def _closest_on_line(point: Tensor, line_point: Tensor, direction: Tensor) -> Tensor:
    """WrapMath::GetClosestPointOnLineToPoint (direction need not be unit)."""
    d = _normalize(direction)
    return line_point + _dot(point - line_point, d)[..., None] * d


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
    cp = _cross(vec1, vec2)
    denom = _dot(cp, cp)
    ok = denom > _ROUNDOFF_ERROR
    safe = torch.where(ok, denom, torch.ones_like(denom))
    d31 = p3 - p1
    t = _dot(d31, _cross(vec1, cp)) / safe
    s = _dot(d31, _cross(vec2, cp)) / safe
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
    batch = torch.broadcast_shapes(p.shape[:-1], s.shape[:-1], quadrant.shape[:-1],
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

    adjust = (code >= WRAPPED) & ~single
    if bool(adjust.any()):
        r1, r2 = _cylinder_adjust_tangents(p, s, r1, r2, R, long_wrap, adjust, ez)
    arc = _cylinder_spiral_length(r1, r2, R, long_wrap, ez)
    return _finish(code.long(), p, s, r1, r2, arc)


def _cylinder_tangent_candidates(pt: Tensor, axis_pt: Tensor, R: Tensor, ez: Tensor):
    """The two tangent points from pt to the circle of radius R in the plane z = pt_z."""
    vv = pt - axis_pt
    dist_axis = _norm(vv)
    vv = _normalize(vv)
    d = R * R / dist_axis
    pp = axis_pt + d[..., None] * vv
    h = _sqrt(R * R - d * d)[..., None]
    uu = _cross(ez, vv)
    return pp + h * uu, pp - h * uu, dist_axis


def _cylinder_slide_tangents(p, s, r1, r2, p11, p22, p11_dist, p22_dist, R, far, ez):
    """Slide r1, r2 along the axis onto the plane through p, s and the wrap's apex line."""
    t = (p11_dist / (p11_dist + p22_dist))[..., None]
    mpt = p + t * (s - p)
    axispt = mpt * ez
    l1 = _normalize(p - axispt)
    l2 = _normalize(s - axispt)
    normal = _normalize(_cross(l1, l2))
    vert1 = _normalize(_cross(ez, normal))
    vert2 = _normalize(_cross(normal, ez))
    apex1 = axispt + R[..., None] * vert1
    apex2 = axispt + R[..., None] * vert2
    dist1 = _dot(mpt - apex1, mpt - apex1)
    dist2 = _dot(mpt - apex2, mpt - apex2)
    first = dist1 < dist2
    apex = _where3(far, _where3(first, apex2, apex1), _where3(first, apex1, apex2))
    uu = _normalize(p - apex)
    vv = _normalize(s - apex)
    normal = _normalize(_cross(uu, vv))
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


def _cylinder_spiral_length(r1: Tensor, r2: Tensor, R: Tensor, long_wrap: Tensor,
                            ez: Tensor) -> Tensor:
    """WrapCylinder::_make_spiral_path length: hypotenuse of arc and axial travel."""
    uu = r1 - r1 * ez
    vv = r2 - r2 * ez
    theta = _angle(uu, vv)
    theta = torch.where(long_wrap, 2 * math.pi - theta, theta)
    axial = r2[..., 2] - r1[..., 2]
    return _sqrt((R * theta) ** 2 + axial ** 2)


def _cylinder_adjust_tangents(p, s, r1, r2, R, long_wrap, active, ez):
    """The tangency loop of WrapCylinder::_make_spiral_path (used when singleWrap is false).

    Each pass compares the direction of the straight part p -> r1 with the first spiral chord
    (the spiral sampled every 2 mm); when they differ by more than 0.1 deg r1 is moved along the
    axis, and likewise for r2, and the spiral is rebuilt. OpenSim stops after 100 passes.
    """
    for _ in range(_CYL_MAX_ITERATIONS):
        uu = (r1 - r1 * ez) / R[..., None]
        vv = (r2 - r2 * ez) / R[..., None]
        theta = _angle(uu, vv)
        theta = torch.where(long_wrap, 2 * math.pi - theta, theta)
        axial = r2[..., 2] - r1[..., 2]
        arc = _sqrt((R * theta) ** 2 + axial ** 2)
        n_seg = torch.clamp(torch.floor(arc.detach() / _CYL_SEGMENT), min=1)
        active = active & (n_seg >= 2)
        if not bool(active.any()):
            break
        t = 1.0 / n_seg
        ax = _normalize(_cross(uu, vv))
        sense = torch.where(long_wrap, -1.0, 1.0).to(r1.dtype)
        base = r1 * ez
        axial_vec = axial[..., None] * ez

        def spiral(tt: Tensor) -> Tensor:
            return (base + R[..., None] * _rotate(uu, ax, sense * tt * theta)
                    + tt[..., None] * axial_vec)

        new1, adj1 = _cylinder_adjust_point(p, r1, spiral(t), ez)
        new2, adj2 = _cylinder_adjust_point(s, r2, spiral(1.0 - t), ez)
        r1 = _where3(active & adj1, new1, r1)
        r2 = _where3(active & adj2, new2, r2)
        active = active & (adj1 | adj2)
    return r1, r2


def _cylinder_adjust_point(pt: Tensor, r: Tensor, w: Tensor, ez: Tensor):
    """WrapCylinder::_adjust_tangent_point: move r along the axis toward tangency."""
    pr = _normalize(r - pt)
    rw = _normalize(w - r)
    alpha = torch.acos(torch.clamp(pr[..., 2].detach(), -1.0, 1.0))
    omega = torch.acos(torch.clamp(rw[..., 2].detach(), -1.0, 1.0))
    adjust = (alpha - omega).abs() > _CYL_TANGENCY_THRESHOLD
    p1a = r + ((pt - r) * ez).sum(-1, keepdim=True) * ez
    w1a = r + ((w - r) * ez).sum(-1, keepdim=True) * ez
    _, _, on_axis, _, ok = _intersect_lines(pt, w, p1a, w1a)
    return r + 1.5 * (on_axis - r), adjust & ok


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
    n = _normalize(_cross(p1p2, _normalize(s)))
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
    z = _cross(n, y)
    a1 = torch.asin(torch.clamp(R / dist, -1.0, 1.0 - 1e-15))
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
    batch = torch.broadcast_shapes(p.shape[:-1], s.shape[:-1], dimensions.shape[:-1],
                                   quadrant.shape[:-1], method.shape)
    p = p.expand(*batch, 3)
    s = s.expand(*batch, 3)
    dims = dimensions.expand(*batch, 3)
    axis = quadrant.expand(*batch, 2)[..., 0].long()
    sign = quadrant.expand(*batch, 2)[..., 1].long()
    method = method.expand(batch).long()
    constrained = axis >= 0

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
    wraps = code == MANDATORY_WRAP

    # chord end points on the surface; sanitise non-wrapping elements for the solvers below
    dummy_p1 = torch.stack([a[..., 0] * 2, torch.zeros_like(factor), torch.zeros_like(factor)], -1)
    p1 = _where3(wraps, p1, dummy_p1)
    p2 = _where3(wraps, p2, -dummy_p1)
    p1p2 = p1 - p2
    l1 = torch.where(wraps, l1, torch.full_like(l1, 0.75))
    l2 = torch.where(wraps, l2, torch.full_like(l2, 0.25))
    c_r1 = p2 + l1[..., None] * p1p2
    c_r2 = p2 + l2[..., None] * p1p2

    c1, mu_best, fan_weight = _ellipsoid_c1(a, c_r1, c_r2, p1p2, method)

    # mirror c1 into the active quadrant
    c1_ax = _component(c1, axis)
    flip = constrained & (_dsign(c1_ax) != sign)
    # OpenSim means to fill an unset fan weight in here, but its EQUAL_WITHIN_ERROR(-inf, -inf)
    # is false (inf - inf is NaN), so an unset weight stays -inf and c1 is only mirrored
    fw = torch.clamp(fan_weight, max=1.0)
    onehot = torch.nn.functional.one_hot(axis.clamp(min=0), 3).to(p.dtype)
    mirrored = c1 - 2.0 * onehot * c1_ax[..., None]
    # bisection of the original and mirrored coordinate is 0: shrink it by the fan weight
    shrunk = mirrored - onehot * (fw * (-c1_ax))[..., None] * (fw > 0)[..., None]
    shrunk_c1 = _closest_point_ellipsoid(a, shrunk)
    c1 = _where3(flip, _where3(fw > 0, shrunk_c1, mirrored), c1)

    # wrapping plane through p1, p2 and c1
    vs = _normalize(_cross(p1p2, p1 - c1))
    vs4 = -_dot(vs, c1)
    r1 = _ellipsoid_tangent_point(p1, p1e, p2, c1, a, vs, vs4)
    r2 = _ellipsoid_tangent_point(p2, p2e, p1, c1, a, vs, vs4)

    far = torch.zeros_like(wraps)
    length, w1, w2, n_seg = _ellipsoid_arc(r1, r2, a, vs, vs4, far, factor, wraps)
    r1p1 = _normalize(p1 - r1)
    r1w1 = _normalize(w1 - r1)
    r2p2 = _normalize(p2 - r2)
    r2w2 = _normalize(w2 - r2)
    wrong_way = (_dot(r1p1, r1w1) > 0) | (_dot(r2p2, r2w2) > 0)
    far = constrained & wraps & (n_seg >= 2) & wrong_way
    if bool(far.any()):
        length_far, _, _, _ = _ellipsoid_arc(r1, r2, a, vs, vs4, far, factor, wraps)
        length = torch.where(far, length_far, length)

    inv = (1.0 / factor)[..., None]
    return _finish(code, p, s, r1 * inv, r2 * inv, length / factor)


def _ellipsoid_c1(a: Tensor, r1: Tensor, r2: Tensor, p1p2: Tensor, method: Tensor):
    """The surface point c1 that fixes the wrapping plane (hybrid / axial / midpoint).

    Returns ``(c1, mu_best, fan_weight)``; fan_weight is -inf where OpenSim leaves it unset.
    """
    r1r2 = r2 - r1
    mu = _normalize(p1p2).abs()
    # Frans: where the chord crosses each coordinate plane, and the 2-d closest point there
    t = -r1 / torch.where(r1r2.abs() > 0, r1r2, torch.full_like(r1r2, 1e-300))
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
    s_fade = torch.where((t_best < 0) | (t_best > 1), 0.0,
                         torch.where(t_best < _ELL_SV_BOUNDARY_BLEND, t_best / _ELL_SV_BOUNDARY_BLEND,
                                     torch.where(t_best > 1 - _ELL_SV_BOUNDARY_BLEND,
                                                 (1 - t_best) / _ELL_SV_BOUNDARY_BLEND, 1.0)))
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
        sums = torch.stack([a[..., 1] + a[..., 2], a[..., 2] + a[..., 0], a[..., 0] + a[..., 1]], -1)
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
            done = done | (f.abs() < _NEWTON_TOL)
            t = torch.where(done, t, t - _div(f, fp))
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
            done = done | (f.abs() < _NEWTON_TOL)
            t = torch.where(done, t, t - _div(f, fp))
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

    x = torch.where(near_x & near_y, both_x, torch.where(near_x, nx_x, torch.where(near_y, ny_x, x)))
    y = torch.where(near_x & near_y, both_y, torch.where(near_x, nx_y, torch.where(near_y, ny_y, y)))
    return x, y


def _ellipsoid_tangent_point(p: Tensor, pe: Tensor, other: Tensor, c1: Tensor, a: Tensor,
                             vs: Tensor, vs4: Tensor) -> Tensor:
    """Tangent point from p to the ellipse cut by the plane (vs, vs4), on c1's side of p-other.

    Replaces WrapEllipsoid::calcTangentPoint's iterative search by its closed-form solution:
    the tangent point lies on the polar plane of p, (p / a^2) . x = 1, and on the wrapping
    plane, so on their common line; intersecting that line with the ellipsoid leaves two
    candidates, one on each side of the chord.
    """
    n_p = p / (a * a)
    k = _dot(vs, n_p)
    nn = _dot(n_p, n_p)
    det = nn - k * k  # vs is unit
    alpha = _div(-vs4 * nn - k, det)
    beta = _div(1.0 + vs4 * k, det)
    q0 = alpha[..., None] * vs + beta[..., None] * n_p
    d = _cross(vs, n_p)
    A = ((d / a) ** 2).sum(-1)
    B = 2.0 * (q0 * d / (a * a)).sum(-1)
    C = ((q0 / a) ** 2).sum(-1) - 1.0
    sq = _sqrt(B * B - 4.0 * A * C)
    ra = q0 + _div(-B + sq, 2.0 * A)[..., None] * d
    rb = q0 + _div(-B - sq, 2.0 * A)[..., None] * d
    chord = p - other
    side_c1 = _dot(_cross(chord, p - c1), vs)
    side_a = _dot(_cross(chord, p - ra), vs) * side_c1
    side_b = _dot(_cross(chord, p - rb), vs) * side_c1
    r = _where3(side_a >= side_b, ra, rb)
    return _where3(pe.abs() < 0.0001, p, r)


def _ellipsoid_arc(r1, r2, a, vs, vs4, far, factor, wraps):
    """WrapEllipsoid::CalcDistanceOnEllipsoid: polyline length from r1 to r2 in the plane.

    The polyline joins the rays from the plane point a0 (on the coordinate axis most normal to
    the plane) through equal angle steps, each cut with the ellipsoid, in N = |r1 - r2| / 1 mm
    pieces (1 <= N <= 499). Returns (length, w1, w2, N) with w1, w2 the second and the
    second-to-last polyline points (normalised units).
    """
    chord_len = _norm(r1 - r2) / factor
    n_seg = torch.clamp(torch.floor(chord_len.detach() / _ELL_SEGMENT), min=1,
                        max=_ELL_MAX_SEGMENTS)
    n_seg = torch.where(wraps, n_seg, torch.ones_like(n_seg))
    k_max = int(n_seg.max().item()) if n_seg.numel() else 1

    imax = torch.argmax(vs.abs(), -1)
    vs_i = torch.gather(vs, -1, imax[..., None]).squeeze(-1)
    mu = _div(-vs4, vs_i)
    a0 = torch.nn.functional.one_hot(imax, 3).to(r1.dtype) * mu[..., None]
    ar1 = _normalize(r1 - a0)
    ar2 = _normalize(r2 - a0)
    phi0 = _angle(ar1, ar2)
    dphi = torch.where(far, -(2 * math.pi - phi0), phi0) / n_seg
    vsz = _normalize(_cross(ar1, ar2))
    vsy = _cross(vsz, ar1)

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
