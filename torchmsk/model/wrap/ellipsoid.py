"""``WrapEllipsoid::wrapLine``: one straight path segment over an ellipsoid, in its frame
(OpenSim's c1 estimates, Eberly's closest points, the tangent points and the sampled arc)."""
from __future__ import annotations

import math

import torch
from torch import Tensor

from ..kinematics import cross
from .common import (
    AXIAL,
    _ELL_MAX_SEGMENTS,
    _ELL_MU_BLEND_MAX,
    _ELL_MU_BLEND_MIN,
    _ELL_NUM_FAN_SAMPLES,
    _ELL_SEGMENT,
    _ELL_SV_BOUNDARY_BLEND,
    HYBRID,
    INSIDE_RADIUS,
    MANDATORY_WRAP,
    _NEWTON_STEP_TOL,
    _NEWTON_STEPS,
    NO_WRAP,
    _ROUNDOFF_ERROR,
    _angle,
    _broadcast_shapes,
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
