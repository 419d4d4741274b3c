"""The fast cylinder tangency loop against its naive twin (issue #19).

``torchmsk.model.wrap.cylinder._cylinder_adjust_tangents`` runs WrapCylinder's adjustment loop
on the tangent points' axial coordinates alone. Independent source: the straightforward loop on
3-vectors, written here as OpenSim's ``_make_spiral_path`` / ``_adjust_tangent_point`` read
(the library's loop before the change), on random segments and on Rajagopal2016's muscles at
random poses: values and autograd gradients within round-off (1e-12 in float64).
"""
from __future__ import annotations

import contextlib
import math

import pytest
import torch

from torchmsk.model.wrap import cylinder as C
from torchmsk.model.wrap.common import (
    _CYL_MAX_ITERATIONS,
    _CYL_SEGMENT,
    _CYL_TANGENCY_THRESHOLD,
    _ROUNDOFF_ERROR,
    _div,
    _dot,
    _normalize,
    _where3,
)

DT = torch.float64


def _spiral_point_naive(start, angle, rise):
    c, sn = torch.cos(angle), torch.sin(angle)
    x, y = start[..., 0], start[..., 1]
    return torch.stack([x * c - y * sn, x * sn + y * c, start[..., 2] + rise], -1)


def _adjust_point_naive(pt, r, w):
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


def adjust_tangents_naive(p, s, r1, r2, R, long_wrap):
    """The loop on 3-vectors, every pass rebuilding the spiral from r1, r2."""
    sense = torch.where(long_wrap, -1.0, 1.0).to(r1.dtype)
    active = torch.ones_like(long_wrap)
    for _ in range(_CYL_MAX_ITERATIONS):
        theta = C._cylinder_spiral_angle(r1, r2, long_wrap)
        axial = r2[..., 2] - r1[..., 2]
        with torch.no_grad():
            n_seg = torch.clamp(torch.floor(torch.sqrt((R * theta) ** 2 + axial ** 2)
                                            / _CYL_SEGMENT), min=1)
            active = active & (n_seg >= 2)
            if not bool(active.any()):
                break
        t = 1.0 / n_seg
        new1, adj1 = _adjust_point_naive(p, r1, _spiral_point_naive(r1, sense * t * theta,
                                                                    t * axial))
        new1 = _where3(adj1, new1, r1)
        new2, adj2 = _adjust_point_naive(
            s, r2, _spiral_point_naive(new1, sense * (1.0 - t) * theta, (1.0 - t) * axial))
        r1 = _where3(active, new1, r1)
        r2 = _where3(active & adj2, new2, r2)
        active = active & (adj1 | adj2)
    return r1, r2


def random_wraps(n: int, seed: int):
    """Segments p -> s over a unit-ish cylinder about z with first tangent estimates r1, r2 on it
    (the loop's inputs as wrap_cylinder builds them), and long/short wraps."""
    g = torch.Generator().manual_seed(seed)
    R = 0.02 + 0.05 * torch.rand(n, generator=g, dtype=DT)
    ang_p = 2 * torch.pi * torch.rand(n, generator=g, dtype=DT)
    ang_s = ang_p + 0.5 + 2.0 * torch.rand(n, generator=g, dtype=DT)
    far_p = R * (1.5 + 4 * torch.rand(n, generator=g, dtype=DT))
    far_s = R * (1.5 + 4 * torch.rand(n, generator=g, dtype=DT))
    z = 0.2 * (torch.rand(n, 4, generator=g, dtype=DT) - 0.5)
    p = torch.stack([far_p * torch.cos(ang_p), far_p * torch.sin(ang_p), z[:, 0]], -1)
    s = torch.stack([far_s * torch.cos(ang_s), far_s * torch.sin(ang_s), z[:, 1]], -1)
    a1 = ang_p + 0.3 * torch.rand(n, generator=g, dtype=DT)
    a2 = ang_s - 0.3 * torch.rand(n, generator=g, dtype=DT)
    r1 = torch.stack([R * torch.cos(a1), R * torch.sin(a1), z[:, 2]], -1)
    r2 = torch.stack([R * torch.cos(a2), R * torch.sin(a2), z[:, 3]], -1)
    long_wrap = torch.rand(n, generator=g) < 0.3
    return p, s, r1, r2, R, long_wrap


@pytest.mark.parametrize("first_order", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_adjust_tangents_match_naive_values_and_gradients(seed, first_order):
    """Source: the naive 3-vector loop; tangent points and the gradient of a random functional
    of them with respect to every input, taped and with the replayed first-order backward."""
    p, s, r1, r2, R, long_wrap = random_wraps(400, seed)
    inputs = [x.clone().requires_grad_(True) for x in (p, s, r1, r2)]
    twins = [x.clone().requires_grad_(True) for x in (p, s, r1, r2)]
    with C.first_order_gradients() if first_order else contextlib.nullcontext():
        fast = C._cylinder_adjust_tangents(*inputs, R, long_wrap)
    assert (fast[0].grad_fn.__class__.__name__ == "_TangencyLoopBackward") == first_order
    slow = adjust_tangents_naive(*twins, R, long_wrap)
    moved = (slow[0] - r1).abs().amax(-1) > 1e-6
    assert moved.float().mean() > 0.5, "the loop must move most tangent points for the test to bite"
    for a, b in zip(fast, slow):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    w = torch.randn(2, 400, 3, generator=torch.Generator().manual_seed(seed + 10), dtype=DT)
    g_fast = torch.autograd.grad((w[0] * fast[0] + w[1] * fast[1]).sum(), inputs)
    g_slow = torch.autograd.grad((w[0] * slow[0] + w[1] * slow[1]).sum(), twins)
    for a, b in zip(g_fast, g_slow):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_adjust_tangents_double_backward_matches_naive():
    """Source: the naive loop; second derivatives (create_graph, as the loss uses them)."""
    p, s, r1, r2, R, long_wrap = random_wraps(50, 3)
    outs = []
    for fn in (C._cylinder_adjust_tangents, adjust_tangents_naive):
        xs = [x.clone().requires_grad_(True) for x in (p, s, r1, r2)]
        a, b = fn(*xs, R, long_wrap)
        gp = torch.autograd.grad((a * b).sum(), xs[0], create_graph=True)[0]
        outs.append(torch.autograd.grad((gp ** 2).sum(), xs)[1:])
    for a, b in zip(*outs):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_first_order_loop_refuses_second_derivatives():
    """A second derivative through the replayed backward is an error, not a wrong number."""
    p, s, r1, r2, R, long_wrap = random_wraps(20, 4)
    xs = [x.clone().requires_grad_(True) for x in (p, s, r1, r2)]
    with C.first_order_gradients():
        a, b = C._cylinder_adjust_tangents(*xs, R, long_wrap)
    gp = torch.autograd.grad((a * b).sum(), xs[0], create_graph=True)[0]
    with pytest.raises(RuntimeError):
        torch.autograd.grad(gp.sum(), xs)


def test_no_pass_needed_passes_gradients_through():
    """Tangent points closer than two 2 mm chords take no pass: outputs are the inputs, and so
    are their gradients (source: identity)."""
    R = torch.full((3,), 0.05, dtype=DT)
    r1 = torch.tensor([[0.05, 0.0, 0.0]] * 3, dtype=DT, requires_grad=True)
    r2 = torch.tensor([[0.05 * math.cos(0.01), 0.05 * math.sin(0.01), 0.001]] * 3, dtype=DT,
                      requires_grad=True)
    p = torch.tensor([[0.1, -0.1, 0.0]] * 3, dtype=DT, requires_grad=True)
    with C.first_order_gradients():
        a, b = C._cylinder_adjust_tangents(p, p + 0.1, r1, r2, R, torch.zeros(3, dtype=torch.bool))
    ga, gb, gp = torch.autograd.grad((2 * a + 3 * b).sum(), (r1, r2, p))
    assert torch.equal(a, r1) and torch.equal(b, r2)
    assert torch.equal(ga, torch.full_like(ga, 2.0)) and torch.equal(gb, torch.full_like(gb, 3.0))
    assert torch.equal(gp, torch.zeros_like(gp))


def test_rajagopal_lengths_and_moment_arms_match_naive_loop(monkeypatch):
    """Source: the naive loop inside the whole model; Rajagopal2016 lengths and moment arms at
    random poses within the coordinate ranges, float64."""
    import torchmsk
    try:
        model = torchmsk.load_model("opensim-models/Models/Rajagopal/Rajagopal2016.osim")
    except Exception as e:  # no data folder
        pytest.skip(f"Rajagopal2016 not available: {e}")
    g = torch.Generator().manual_seed(0)
    u = torch.rand(24, model.n_q, generator=g, dtype=DT)
    q = model.enforce_couplers(model.range_lo + (model.range_hi - model.range_lo) * u)
    with torch.no_grad():
        l_fast, a_fast = model.moment_arms(q)
        monkeypatch.setattr(C, "_cylinder_adjust_tangents", adjust_tangents_naive)
        l_slow, a_slow = model.moment_arms(q)
    torch.testing.assert_close(l_fast, l_slow, rtol=0, atol=1e-12)
    torch.testing.assert_close(a_fast, a_slow, rtol=0, atol=1e-12)
