"""Tests of what the feasibility QP (``torchmsk.optim.qp``) reuses to be fast: the face operators
kept across backward passes through one graph (Gauss–Newton: one pass per residual column), the
interior point's Newton direction in its cancellation-free Woodbury form, the sparsity pattern
of a transposed moment-arm view, and the opt-in early exit of feasible frames.

Independent sources: plain autograd through the face normal equations (``_box_lsq_naive``), a
dense ``torch.linalg.solve`` of the n_m × n_m Newton system, ``(A != 0).any(0)``, scipy's BVLS.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.test_qp import assert_values_close, dense, feasible_tau, realistic, scipy_values
from torchmsk.errors import MotionError
from torchmsk.optim.qp import solve_box_lsq
from torchmsk.optim.qp.blocks import _sparsity_pattern
from torchmsk.optim.qp.gradients import _box_lsq_naive
from torchmsk.optim.qp.interior_point import _ipm_step

F64 = torch.float64


def test_one_backward_per_residual_column_matches_naive_twin():
    """Gauss–Newton's Jacobian, one residual column per backward pass through the same graph
    (the face operators are factorised once and reused), against plain autograd through the
    face normal equations, column by column; and the same passes in a fresh graph each."""
    A, tau, lower, upper = dense(6, 9, 30, seed=3)
    tau = 3 * tau                                   # V* > 0 with a unique x*
    inputs = [t.clone().requires_grad_() for t in (A, tau, lower, upper)]
    res = solve_box_lsq(*inputs)
    naive = _box_lsq_naive(*inputs, res.active_lower, res.active_upper)
    for i in range(tau.shape[-1]):
        ours = torch.autograd.grad(res.residual[:, i].sum(), inputs, retain_graph=True)
        theirs = torch.autograd.grad(naive[1][:, i].sum(), inputs, retain_graph=True)
        for a, b in zip(ours, theirs):
            torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9 * float(b.abs().max()))
        fresh = [t.detach().clone().requires_grad_() for t in inputs]
        again = solve_box_lsq(*fresh)
        for a, b in zip(ours, torch.autograd.grad(again.residual[:, i].sum(), fresh)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    # x after the residual (another output of the same node) still uses the right operators
    weight = torch.randn(res.x.shape, generator=torch.Generator().manual_seed(4), dtype=F64)
    ours = torch.autograd.grad((res.x * weight).sum(), inputs, retain_graph=True)
    theirs = torch.autograd.grad((naive[0] * weight).sum(), inputs)
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9 * float(b.abs().max()))


def test_interior_point_step_solves_the_newton_system():
    """One predictor–corrector step against the textbook Mehrotra step with the n_m × n_m Newton
    system ``(AᵀA + D) dξ = rhs`` solved densely: predictor (affine) direction, centring
    parameter σ = (μ_aff/μ)³, corrector with the second-order term, step lengths, new iterate."""
    g = torch.Generator().manual_seed(7)
    b, n_q, n_m = 5, 4, 11
    A = torch.randn(b, n_q, n_m, generator=g, dtype=F64) / 4
    tau = torch.randn(b, n_q, generator=g, dtype=F64) / 2
    xi = 0.05 + 0.9 * torch.rand(b, n_m, generator=g, dtype=F64)
    z = 0.01 + torch.rand(b, n_m, generator=g, dtype=F64)
    w = 0.01 + torch.rand(b, n_m, generator=g, dtype=F64)
    r = (A @ xi[..., None])[..., 0] - tau
    gap = (xi * z + (1 - xi) * w).sum(-1)
    out = _ipm_step(A, tau, xi, z, w, r, gap, torch.eye(n_q, dtype=F64))

    s_lo, s_up, n = xi, 1 - xi, 2 * n_m
    K = A.mT @ A + torch.diag_embed(z / s_lo + w / s_up + 100 * torch.finfo(F64).eps)
    dual_res = (A.mT @ r[..., None])[..., 0] - z + w

    def step_length(dx, dz, dw):
        ratios = torch.cat([torch.where(dx < 0, -s_lo / dx, np.inf), torch.where(dx > 0, s_up / dx, np.inf),
                            torch.where(dz < 0, -z / dz, np.inf), torch.where(dw < 0, -w / dw, np.inf)], -1)
        return ratios.amin(-1, keepdim=True)

    dx = torch.linalg.solve(K, -dual_res - z + w)
    dz, dw = -z - z * dx / s_lo, -w + w * dx / s_up
    a = step_length(dx, dz, dw).clamp_max(1.0)
    mu = gap[:, None] / n
    mu_aff = ((s_lo + a * dx) * (z + a * dz) + (s_up - a * dx) * (w + a * dw)).sum(-1, keepdim=True) / n
    sigma = (mu_aff / mu).clamp(0, 1) ** 3
    r_lo, r_up = sigma * mu - s_lo * z - dx * dz, sigma * mu - s_up * w + dx * dw
    dx = torch.linalg.solve(K, -dual_res + r_lo / s_lo - r_up / s_up)
    dz, dw = (r_lo - z * dx) / s_lo, (r_up + w * dx) / s_up
    a = (0.99 * step_length(dx, dz, dw)).clamp_max(1.0)
    new = xi + a * dx, z + a * dz, w + a * dw
    assert bool(out[4].all())                                     # every frame took its step
    for ours, ref in zip(out[:3], new):
        torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out[3], (A @ new[0][..., None])[..., 0] - tau, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out[5], (new[0] * new[1] + (1 - new[0]) * new[2]).sum(-1), rtol=1e-10, atol=0)


def test_sparsity_pattern_of_a_transposed_view():
    """The loss hands the QP its moment arms as a transposed view: the pattern read in memory
    order equals ``(A != 0).any(0)``, also for an entry set in one frame only (a subnormal one
    too), and for no frames."""
    g = torch.Generator().manual_seed(2)
    stored = torch.randn(50, 12, 7, generator=g, dtype=torch.float32) * (torch.rand(1, 12, 7, generator=g) < 0.3)
    stored[17, 3, 5] = 1e-40                                      # subnormal in float32
    A = stored.transpose(-1, -2)                                  # (50, 7, 12), not contiguous
    assert not A.is_contiguous() and A.mT.is_contiguous()
    for t in (A, A.contiguous(), A[:, :, ::2]):
        assert torch.equal(_sparsity_pattern(t), (t != 0).any(0))
    assert _sparsity_pattern(A)[5, 3]
    assert not _sparsity_pattern(A[:0]).any() and _sparsity_pattern(A[:0]).shape == (7, 12)


def test_transposed_view_block_problems_match_scipy():
    """The loss's layout end to end: block-structured frames (two 'legs' and a 'trunk') passed as
    a transposed view, float64, against scipy's BVLS."""
    legs = [realistic(40, seed=s, n_q=5, n_m=14) for s in (8, 9)]
    trunk = realistic(40, seed=10, n_q=2, n_m=4)
    parts = legs + [trunk]
    A = torch.zeros(40, 12, 32, dtype=F64)
    r = c = 0
    for P in parts:
        A[:, r:r + P[0].shape[1], c:c + P[0].shape[2]] = P[0]
        r, c = r + P[0].shape[1], c + P[0].shape[2]
    tau, lower, upper = (torch.cat([P[i] for P in parts], -1) for i in (1, 2, 3))
    A_view = A.mT.contiguous().mT
    res = solve_box_lsq(A_view, tau, lower, upper)
    assert bool(res.converged.all())
    assert_values_close(res.value, scipy_values(A, tau, lower, upper), tau)


def test_leading_dims_that_do_not_broadcast_are_named():
    """Frames of A and τ that do not broadcast: a MotionError naming every input's leading dims."""
    A, tau, lower, upper = realistic(3, seed=1)
    with pytest.raises(MotionError, match=r"do not broadcast: A \(3,\), tau \(2,\)"):
        solve_box_lsq(A, tau[:2], lower, upper)


def test_certify_feasible_same_values_and_a_feasible_point():
    """``certify_feasible``: frames with V* = 0 leave the interior point at a point of the box
    whose residual is at round-off (an independent check: ``A x − τ`` recomputed here), in fewer
    iterations; every frame's value equals scipy's BVLS and the default solve's; infeasible
    frames' x equals the default solve's (x* unique there)."""
    A, tau, lower, upper = realistic(120, seed=41, n_q=7, n_m=30)
    tau[:70] = feasible_tau(A[:70], lower[:70], upper[:70], seed=42)
    tau[70:] = 3 * tau[70:]
    plain = solve_box_lsq(A, tau, lower, upper)
    fast = solve_box_lsq(A, tau, lower, upper, certify_feasible=True)
    assert bool(fast.converged.all())
    assert_values_close(fast.value, scipy_values(A, tau, lower, upper), tau)
    scale = (tau ** 2).sum(-1)
    assert bool(((fast.value - plain.value).abs() <= 1e-9 * plain.value + 1e-20 * scale).all())
    feasible = plain.value <= 1e-20 * scale
    assert int(feasible.sum()) >= 60
    r = (A @ fast.x[..., None])[..., 0] - tau
    assert bool(((r[feasible] ** 2).sum(-1) <= 1e-24 * scale[feasible]).all())
    assert bool(((fast.x >= lower) & (fast.x <= upper)).all())
    assert float(fast.iterations[feasible].double().mean()) < float(plain.iterations[feasible].double().mean()) - 2
    unique = ~feasible & (plain.value > 1e-6 * scale)
    torch.testing.assert_close(fast.x[unique], plain.x[unique], rtol=1e-7, atol=1e-7 * float(upper.max()))


def test_certify_feasible_gradients():
    """Value and residual gradients with ``certify_feasible`` on feasible interior and
    infeasible frames: central finite differences (gradcheck) and the default solve's."""
    A, tau, lower, upper = dense(4, 3, 8, seed=43)
    tau[:2] = feasible_tau(A[:2], lower[:2], upper[:2], seed=44)

    def outputs(*inputs):
        res = solve_box_lsq(*inputs, certify_feasible=True)
        return res.value, res.residual

    inputs = [t.clone().requires_grad_() for t in (A, tau, lower, upper)]
    assert torch.autograd.gradcheck(outputs, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)
    g_fast = torch.autograd.grad(outputs(*inputs)[0].sum(), inputs)
    g_plain = torch.autograd.grad(solve_box_lsq(*inputs).value.sum(), inputs)
    for a, b in zip(g_fast, g_plain):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9 * float(b.abs().max()))
