"""``WrapSphere::wrapLine``: one straight path segment over a sphere, in its frame."""
from __future__ import annotations

import math

import torch
from torch import Tensor

from ..kinematics import cross
from .common import (
    INSIDE_RADIUS,
    MANDATORY_WRAP,
    NO_WRAP,
    WRAPPED,
    _angle,
    _broadcast_segment,
    _component,
    _div,
    _dot,
    _dsign,
    _finish,
    _norm,
    _normalize,
    SegmentWrap,
    _sqrt,
    _where3,
)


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
