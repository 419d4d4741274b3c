"""``WrapCylinder::wrapLine``: one straight path segment over a cylinder, in its frame."""
from __future__ import annotations

import contextlib
import contextvars
import math

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from ..kinematics import cross
from .common import (
    _CYL_MAX_ITERATIONS,
    _CYL_SEGMENT,
    _CYL_TANGENCY_THRESHOLD,
    INSIDE_RADIUS,
    _LINE_EPSILON,
    MANDATORY_WRAP,
    NO_WRAP,
    _ROUNDOFF_ERROR,
    WRAPPED,
    _angle,
    _broadcast_segment,
    _component,
    _div,
    _dot,
    _dsign,
    _eps2,
    _finish,
    _intersect_lines,
    _norm,
    _normalize,
    SegmentWrap,
    _sqrt,
    _unit,
    _where3,
)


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


_FIRST_ORDER = contextvars.ContextVar("torchmsk_wrap_first_order", default=False)


@contextlib.contextmanager
def first_order_gradients():
    """Within it, gradients through the cylinder tangency loop are first order only: the loop
    runs without a tape and its backward replays all passes at once (see _TangencyLoop). A
    second derivative through it raises; outside it the loop is taped (any order)."""
    token = _FIRST_ORDER.set(True)
    try:
        yield
    finally:
        _FIRST_ORDER.reset(token)


def _cylinder_adjust_tangents(p, s, r1, r2, R, long_wrap):
    """The tangency loop of WrapCylinder::_make_spiral_path (used when singleWrap is false).

    Each pass compares the direction of the straight part p -> r1 with the first spiral chord
    (the spiral sampled every 2 mm); when they differ by more than 0.1 deg r1 is moved along the
    axis, and likewise for r2 (whose chord OpenSim samples from the already moved r1), and the
    spiral is rebuilt. OpenSim stops after 100 passes. (n, 3) elements.

    Only the axial coordinates z1, z2 of the tangent points move, so the loop runs on them alone
    (the swept angle and everything horizontal is fixed before it): the same arithmetic as on
    3-vectors, a third of the operations.
    """
    needs_grad = torch.is_grad_enabled() and any(x.requires_grad for x in (p, s, r1, r2))
    if needs_grad and _FIRST_ORDER.get():
        return _TangencyLoop.apply(p, s, r1, r2, R, long_wrap)
    x1, y1, z1 = r1.unbind(-1)
    x2, y2, z2 = r2.unbind(-1)
    z1, z2 = _tangency_loop(_TangencyData(p, s, r1, r2, R, long_wrap), z1, z2)
    return torch.stack([x1, y1, z1], -1), torch.stack([x2, y2, z2], -1)


class _TangencyData:
    """What the tangency loop keeps fixed: both ends (_AxialEnd), the swept angle and sense."""

    def __init__(self, p, s, r1, r2, R, long_wrap):
        self.sense = torch.where(long_wrap, -1.0, 1.0).to(r1.dtype)
        self.theta = _cylinder_spiral_angle(r1, r2, long_wrap)
        self.R_theta_sq = ((R * self.theta) ** 2).detach()
        x1, y1, _ = r1.unbind(-1)
        x2, y2, _ = r2.unbind(-1)
        self.end1 = _AxialEnd(p, x1, y1)
        self.end2 = _AxialEnd(s, x2, y2)

    def step(self, z1, z2, t, active, adj1=None, adj2=None):
        """One pass from (z1, z2) with chord fraction t and the pass's active elements; the
        adjust decisions are computed, or given (replay). Returns (z1, z2, adj1, adj2)."""
        th, sense, e1 = self.theta, self.sense, self.end1
        axial = z2 - z1
        new1, a1 = e1.adjust(z1, e1.x, e1.y, z1, sense * t * th, t * axial, adj1 is None)
        adj1 = a1 if adj1 is None else adj1
        new1 = torch.where(adj1, new1, z1)
        new2, a2 = self.end2.adjust(z2, e1.x, e1.y, new1, sense * (1.0 - t) * th,
                                    (1.0 - t) * axial, adj2 is None)
        adj2 = a2 if adj2 is None else adj2
        return torch.where(active, new1, z1), torch.where(active & adj2, new2, z2), adj1, adj2


def _tangency_loop(data: _TangencyData, z1: Tensor, z2: Tensor, record: list | None = None):
    """The passes from (z1, z2) (n,); record collects each pass's (z1, z2, t, active, adj1,
    adj2) before it."""
    active = torch.ones_like(data.sense, dtype=torch.bool)
    for _ in range(_CYL_MAX_ITERATIONS):
        with torch.no_grad():
            axial = z2 - z1
            n_seg = torch.clamp(torch.floor(torch.sqrt(data.R_theta_sq + axial ** 2)
                                            / _CYL_SEGMENT), min=1)
            active = active & (n_seg >= 2)
            if not bool(active.any()):
                break
        t = 1.0 / n_seg
        z1_new, z2_new, adj1, adj2 = data.step(z1, z2, t, active)
        if record is not None:
            record.append((z1, z2, t, active, adj1, adj2))
        z1, z2 = z1_new, z2_new
        active = active & (adj1 | adj2)
    return z1, z2


class _TangencyLoop(torch.autograd.Function):
    """The tangency loop with an exact first-order backward and no tape.

    Forward runs the passes without gradients and keeps each pass's state and decisions.
    Backward replays every pass at once, (K, n) elements, on the kept states: the per-pass
    Jacobians of (z1, z2) from two reverse passes through that one replay, the adjoints of the
    K passes by the chain rule (2 x 2 per element, last pass first), and then the inputs'
    gradients from one more reverse pass with each pass weighted by its adjoint. The same
    derivatives as the taped loop, up to round-off.
    """

    @staticmethod
    def forward(ctx, p, s, r1, r2, R, long_wrap):
        data = _TangencyData(p, s, r1, r2, R, long_wrap)
        record: list = []
        z1, z2 = _tangency_loop(data, r1[..., 2], r2[..., 2], record)
        ctx.K = len(record)
        states = ([torch.stack(c) for c in zip(*record)] if record else [])
        ctx.save_for_backward(p, s, r1, r2, R, long_wrap, *states)
        return (torch.stack([r1[..., 0], r1[..., 1], z1], -1),
                torch.stack([r2[..., 0], r2[..., 1], z2], -1))

    @staticmethod
    @once_differentiable
    def backward(ctx, g1, g2):
        p, s, r1, r2, R, long_wrap, *states = ctx.saved_tensors
        l1, l2 = g1[..., 2], g2[..., 2]
        if ctx.K == 0:
            return torch.zeros_like(p), torch.zeros_like(s), g1.clone(), g2.clone(), None, None
        Z1, Z2, T, ACT, ADJ1, ADJ2 = states
        with torch.enable_grad():
            leaves = [x.detach().requires_grad_(True) for x in (p, s, r1, r2)]
            Z1 = Z1.detach().requires_grad_(True)
            Z2 = Z2.detach().requires_grad_(True)
            data = _TangencyData(*leaves, R, long_wrap)
            N1, N2, _, _ = data.step(Z1, Z2, T, ACT, ADJ1, ADJ2)
            one, zero = torch.ones_like(N1), torch.zeros_like(N1)
            j11, j12 = torch.autograd.grad((N1, N2), (Z1, Z2), (one, zero), retain_graph=True)
            j21, j22 = torch.autograd.grad((N1, N2), (Z1, Z2), (zero, one), retain_graph=True)
            lam1, lam2 = [], []
            for k in range(ctx.K - 1, -1, -1):
                lam1.append(l1)
                lam2.append(l2)
                l1, l2 = j11[k] * l1 + j21[k] * l2, j12[k] * l1 + j22[k] * l2
            w1 = torch.stack(lam1[::-1])
            w2 = torch.stack(lam2[::-1])
            gp, gs, gr1, gr2 = torch.autograd.grad((N1, N2), leaves, (w1, w2), allow_unused=True)
        gp, gs, gr1, gr2 = [torch.zeros_like(x) if gx is None else gx
                            for x, gx in zip(leaves, (gp, gs, gr1, gr2))]
        gr1 = gr1 + torch.stack([g1[..., 0], g1[..., 1], l1], -1)
        gr2 = gr2 + torch.stack([g2[..., 0], g2[..., 1], l2], -1)
        return gp, gs, gr1, gr2, None, None


class _AxialEnd:
    """WrapCylinder::_adjust_tangent_point for one end: the fixed point pt (n, 3) and the fixed
    horizontal place (x, y) (n,) of its tangent point r = (x, y, z), on scalars.

    adjust(z, wx0, wy0, wz0, angle, rise): the chord's far end w is (wx0, wy0, wz0) rotated by
    angle about the axis and raised by rise (_spiral_point); OpenSim intersects the line pt -> w
    with the axial line through r (WrapMath::IntersectLines) and moves r 1.5 times the way to
    that point. The axial line is parallel to z, so the closest approach is where the line
    pt -> w is horizontally nearest to r. Returns (moved z, whether OpenSim adjusts).
    """

    def __init__(self, pt: Tensor, x: Tensor, y: Tensor):
        self.px, self.py, self.pz = pt.unbind(-1)
        self.x, self.y = x, y
        self.ex, self.ey = x - self.px, y - self.py  # r - pt, horizontally
        self.qx, self.qy = self.px - x, self.py - y
        self.e2 = (self.ex * self.ex + self.ey * self.ey).detach()
        self.eps2 = _eps2(x)

    def _unit_z(self, vxy2: Tensor, vz: Tensor) -> Tensor:
        """_normalize(v)[..., 2] from vz and vx² + vy²."""
        n2 = vxy2 + vz * vz
        ok = n2 > self.eps2
        return torch.where(ok, vz / torch.sqrt(torch.where(ok, n2, 1.0)), 0.0)

    def adjust(self, z: Tensor, wx0: Tensor, wy0: Tensor, wz0: Tensor, angle: Tensor,
               rise: Tensor, decide: bool = True):
        c, sn = torch.cos(angle), torch.sin(angle)
        wx = wx0 * c - wy0 * sn
        wy = wx0 * sn + wy0 * c
        wz = wz0 + rise
        dx, dy, dz = wx - self.px, wy - self.py, wz - self.pz
        dh2 = dx * dx + dy * dy
        s = _div(-(self.qx * dx + self.qy * dy), dh2)
        moved = z + 1.5 * (self.pz + s * dz - z)
        if not decide:
            return moved, None
        with torch.no_grad():
            pr_z = self._unit_z(self.e2, z - self.pz)
            vx, vy = wx - self.x, wy - self.y
            rw_z = self._unit_z(vx * vx + vy * vy, wz - z)
            alpha = torch.acos(torch.clamp(pr_z, -1.0, 1.0))
            omega = torch.acos(torch.clamp(rw_z, -1.0, 1.0))
            adjust = (alpha - omega).abs() > _CYL_TANGENCY_THRESHOLD
            ok = dh2 > _ROUNDOFF_ERROR * (dh2 + dz * dz)
        return moved, adjust & ok
