"""Tests of the feasibility QP (Komura et al. 2001 §7), ``torchmsk.optim.qp``.

Independent sources: scipy's ``lsq_linear(method='bvls')`` (a second solver), analytic cases
built from the KKT conditions, ``torch.autograd.gradcheck`` / central finite differences, and
plain autograd through the face normal equations (``_box_lsq_naive``).
"""
from __future__ import annotations

import shutil
import warnings

import numpy as np
import pytest
import torch
from scipy.optimize import lsq_linear

from torchmsk.errors import ConfigError, ModelError, MotionError
from torchmsk.optim.qp import BoxLSQConvergenceWarning, solve_box_lsq
from torchmsk.optim.qp.blocks import independent_blocks
from torchmsk.optim.qp.gradients import _box_lsq_naive


F64 = torch.float64


# --------------------------------------------------------------------------------------------
# instances


def realistic(n: int, seed: int, n_q: int = 23, n_m: int = 92, dtype=F64):
    """Moment-arm-like instances: each muscle crosses 1–3 dofs, arms ~N(0, 0.03) m,
    f_max ~ U(100, 3000) N, f_min ~ U(0, 0.1) f_max, τ ~ N(0, 30) N·m."""
    g = torch.Generator().manual_seed(seed)
    crossed = torch.randint(1, 4, (n, 1, n_m), generator=g)
    rank = torch.rand(n, n_q, n_m, generator=g).argsort(dim=1).argsort(dim=1)
    A = torch.randn(n, n_q, n_m, generator=g, dtype=F64) * 0.03 * (rank < crossed)
    upper = 100 + 2900 * torch.rand(n, n_m, generator=g, dtype=F64)
    lower = 0.1 * torch.rand(n, n_m, generator=g, dtype=F64) * upper
    tau = 30 * torch.randn(n, n_q, generator=g, dtype=F64)
    return tuple(t.to(dtype) for t in (A, tau, lower, upper))


def feasible_tau(A, lower, upper, seed: int, push: float = 1.0):
    """τ = A x with x inside the box (V* = 0 for push ≤ 1), or pushed just outside (push > 1)."""
    g = torch.Generator().manual_seed(seed)
    x = lower + torch.rand(lower.shape, generator=g, dtype=lower.dtype) * (upper - lower)
    return push * (A @ x.unsqueeze(-1)).squeeze(-1)


def dense(n: int, n_q: int, n_m: int, seed: int):
    """Dense Gaussian A (free columns in general position, so x* is unique when V* > 0)."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, n_q, n_m, generator=g, dtype=F64)
    lower = torch.randn(n, n_m, generator=g, dtype=F64)
    upper = lower + 0.1 + 2 * torch.rand(n, n_m, generator=g, dtype=F64)
    scale = torch.where(torch.rand(n, 1, generator=g) < 0.3, 0.5, 4.0).to(F64)
    tau = scale * n_m**0.5 * torch.randn(n, n_q, generator=g, dtype=F64)
    return A, tau, lower, upper


def kkt_instance(n_q: int, n_m: int, n_free: int, seed: int, feasible: bool = False):
    """Analytic optimum from the KKT conditions, with strict complementarity and a unique x*.

    The first ``n_free`` muscles are strictly inside (20–80 % of their range); r is orthogonal
    to their (independent) columns; each other muscle sits at the bound its multiplier
    ``a_jᵀ r`` selects (lower where > 0); τ = A x* − r. Then x* is the unique minimiser.
    """
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n_q, n_m, generator=g, dtype=F64)
    lower = torch.rand(n_m, generator=g, dtype=F64)
    upper = lower + 1 + torch.rand(n_m, generator=g, dtype=F64)
    free = torch.arange(n_m) < n_free
    r = torch.zeros(n_q, dtype=F64)
    if not feasible:
        r = torch.randn(n_q, generator=g, dtype=F64)
        if n_free:
            q, _ = torch.linalg.qr(A[:, free])
            r = r - q @ (q.T @ r)
    G = A.T @ r
    x = torch.where(G > 0, lower, upper)
    x[free] = (lower + (0.2 + 0.6 * torch.rand(n_m, generator=g, dtype=F64)) * (upper - lower))[free]
    return A, A @ x - r, lower, upper, x, r


def scipy_values(A, tau, lower, upper) -> np.ndarray:
    """Optimal values by scipy's BVLS, frame by frame; fixed muscles (lower == upper) eliminated."""
    out = []
    for a, t, lo, up in zip(*(x.detach().double().cpu().numpy() for x in (A, tau, lower, upper))):
        fixed = lo >= up
        t = t - a[:, fixed] @ lo[fixed]
        if fixed.all():
            out.append(float(t @ t))
            continue
        sol = lsq_linear(a[:, ~fixed], t, bounds=(lo[~fixed], up[~fixed]), method="bvls",
                         tol=1e-14, lsq_solver="exact")
        out.append(2.0 * sol.cost)
    return np.asarray(out)


def assert_values_close(value, ref, tau, rtol=1e-8, atol_rel=1e-20):
    """|V − V_ref| ≤ rtol V_ref + atol_rel ‖τ‖² (the second term only matters where V_ref ≈ 0)."""
    value = value.detach().double().numpy()
    scale = (tau.double() ** 2).sum(-1).numpy()
    err = np.abs(value - ref)
    bound = rtol * ref + atol_rel * scale
    worst = int(np.argmax(err / bound))
    assert np.all(err <= bound), (
        f"frame {worst}: V={value[worst]!r} vs scipy {ref[worst]!r} (|Δ|={err[worst]:.3g}, "
        f"allowed {bound[worst]:.3g}); {int((err > bound).sum())} frames off")


# --------------------------------------------------------------------------------------------
# accuracy against scipy


def test_value_matches_scipy_bvls_on_1000_instances():
    """1000 instances (300 at 23×92: generic, feasible, just infeasible; 700 small, incl. tall)
    vs scipy.optimize.lsq_linear(method='bvls', tol=1e-14): |ΔV| ≤ 1e-8 V_ref (+1e-20 ‖τ‖²)."""
    A, tau, lower, upper = realistic(300, seed=1)
    tau[150:225] = feasible_tau(A[150:225], lower[150:225], upper[150:225], seed=2)
    tau[225:] = feasible_tau(A[225:], lower[225:], upper[225:], seed=3, push=1.3)
    res = solve_box_lsq(A, tau, lower, upper)
    ref = scipy_values(A, tau, lower, upper)
    assert bool(res.converged.all())
    assert_values_close(res.value, ref, tau)
    assert np.all(ref[150:225] < 1e-16 * (tau[150:225] ** 2).sum(-1).numpy())  # feasible: V* = 0
    assert int(res.iterations.max()) <= 40

    n_small = 0
    for k, (n_q, n_m) in enumerate([(1, 1), (1, 4), (2, 5), (3, 3), (4, 2), (5, 8), (6, 12), (3, 10)]):
        A, tau, lower, upper = dense(88 if k else 84, n_q, n_m, seed=10 + k)
        res = solve_box_lsq(A, tau, lower, upper)
        assert bool(res.converged.all()), (n_q, n_m)
        assert_values_close(res.value, scipy_values(A, tau, lower, upper), tau)
        n_small += len(tau)
    assert n_small == 700


def test_independent_blocks_of_a_pattern():
    """Analytic: rows and columns joined through non-zeros; empty rows / columns in no block."""
    P = torch.zeros(5, 7, dtype=torch.bool)
    P[0, [0, 3]] = P[2, [3]] = True          # rows 0, 2 with columns 0, 3
    P[1, [1, 4]] = P[3, [4, 6]] = True       # rows 1, 3 with columns 1, 4, 6 (row 4, column 2, 5 empty)
    assert independent_blocks(P) == [([0, 2], [0, 3]), ([1, 3], [1, 4, 6])]
    assert independent_blocks(torch.ones(2, 3, dtype=torch.bool)) == [([0, 1], [0, 1, 2])]


def test_block_structured_problems_match_scipy():
    """Two legs and a trunk apart (block-diagonal A, one muscle with no moment arm, one coordinate
    with no muscle), solved block by block, vs scipy's BVLS on the whole problem; the forces stay
    in their bounds and the muscle with no moment arm sits at f_min."""
    A, tau, lower, upper = realistic(120, seed=21, n_q=17, n_m=92)
    rows = [range(0, 7), range(7, 14), range(14, 16)]
    cols = [range(0, 43), range(43, 86), range(86, 91)]
    mask = torch.zeros(17, 92, dtype=torch.bool)
    for r, c in zip(rows, cols):
        mask[torch.tensor(list(r))[:, None], torch.tensor(list(c))] = True
    A = torch.where(mask, A + 0.01 * torch.randn(A.shape, dtype=F64, generator=torch.Generator().manual_seed(3)), 0.0)
    tau[40:80] = feasible_tau(A[40:80], lower[40:80], upper[40:80], seed=4)
    assert len(independent_blocks((A != 0).any(0))) == 3
    res = solve_box_lsq(A, tau, lower, upper)
    assert bool(res.converged.all())
    assert_values_close(res.value, scipy_values(A, tau, lower, upper), tau)
    assert bool(((res.x >= lower) & (res.x <= upper)).all())
    assert torch.equal(res.x[:, 91], lower[:, 91]) and bool(res.active_lower[:, 91].all())


def test_solution_satisfies_kkt_and_bounds():
    """Analytic optimality conditions (independent of any solver): lower ≤ x ≤ upper, r = A x − τ,
    multipliers of the right sign on active bounds, zero gradient on free muscles."""
    A, tau, lower, upper = realistic(200, seed=4)
    res = solve_box_lsq(A, tau, lower, upper)
    assert bool(((res.x >= lower) & (res.x <= upper)).all())
    assert torch.allclose(res.residual, (A @ res.x.unsqueeze(-1)).squeeze(-1) - tau, atol=1e-10)
    G = 2 * (A.mT @ res.residual.unsqueeze(-1)).squeeze(-1)
    scale = 2 * A.norm(dim=-2) * (tau - (A @ lower.unsqueeze(-1)).squeeze(-1)).norm(dim=-1, keepdim=True)
    free = ~(res.active_lower | res.active_upper)
    assert bool((G.abs() <= 1e-9 * scale)[free].all())
    assert bool((G >= -1e-9 * scale)[res.active_lower].all())
    assert bool((G <= 1e-9 * scale)[res.active_upper].all())
    assert torch.equal(res.x[res.active_lower], lower[res.active_lower])
    assert torch.equal(res.x[res.active_upper], upper[res.active_upper])
    assert float(res.kkt_violation.max()) <= 1e-9


def test_degenerate_fixed_muscles_match_scipy_on_reduced_problem():
    """lower == upper for ~20 % of the muscles: scipy on the problem with those eliminated."""
    A, tau, lower, upper = realistic(100, seed=5)
    g = torch.Generator().manual_seed(6)
    fixed = torch.rand(lower.shape, generator=g) < 0.2
    upper = torch.where(fixed, lower, upper)
    res = solve_box_lsq(A, tau, lower, upper)
    assert bool(res.converged.all())
    assert_values_close(res.value, scipy_values(A, tau, lower, upper), tau)
    assert torch.equal(res.x[fixed], lower[fixed])
    assert bool((res.active_lower & res.active_upper)[fixed].all())


def test_degenerate_all_fixed_and_zero_moment_arms():
    """All lower == upper: V = ‖A lower − τ‖² (analytic). Muscles with no moment arm: x = lower,
    value as scipy's."""
    A, tau, lower, upper = realistic(20, seed=7)
    res = solve_box_lsq(A, tau, lower, lower)
    expect = ((A @ lower.unsqueeze(-1)).squeeze(-1) - tau).pow(2).sum(-1)
    torch.testing.assert_close(res.value, expect, rtol=1e-13, atol=0)
    assert torch.equal(res.x, lower) and bool(res.converged.all())

    A[..., :30] = 0.0
    res = solve_box_lsq(A, tau, lower, upper)
    assert torch.equal(res.x[..., :30], lower[..., :30])
    assert_values_close(res.value, scipy_values(A, tau, lower, upper), tau)


def test_degenerate_all_bounds_active_analytic_corner():
    """Every muscle at a bound (KKT-built corner, no free muscle): x = corner, V = ‖r‖² exactly."""
    for seed, (n_q, n_m) in enumerate([(23, 92), (6, 4), (3, 12)]):
        A, tau, lower, upper, x, r = kkt_instance(n_q, n_m, 0, seed=20 + seed)
        res = solve_box_lsq(A, tau, lower, upper)
        assert torch.equal(res.x, x), (n_q, n_m)
        assert bool((res.active_lower | res.active_upper).all())
        torch.testing.assert_close(res.value, r.pow(2).sum(), rtol=1e-12, atol=0)


def test_analytic_kkt_instances_recover_x():
    """KKT-built instances with free muscles (unique x*): the solver returns x* and r."""
    for seed, (n_q, n_m, n_free) in enumerate([(23, 92, 12), (5, 9, 3), (4, 4, 2), (8, 3, 1)]):
        A, tau, lower, upper, x, r = kkt_instance(n_q, n_m, n_free, seed=30 + seed)
        res = solve_box_lsq(A, tau, lower, upper)
        torch.testing.assert_close(res.x, x, rtol=0, atol=1e-10)
        torch.testing.assert_close(res.residual, r, rtol=0, atol=1e-10)


# --------------------------------------------------------------------------------------------
# gradients


def _outputs(A, tau, lower, upper):
    res = solve_box_lsq(A, tau, lower, upper)
    return res.value, res.residual, res.x


@pytest.mark.parametrize("n_q,n_m,n_free,seed,fast", [
    (4, 3, 2, 3, False), (3, 5, 0, 1, False), (4, 7, 2, 0, True), (5, 9, 3, 2, True)])
def test_gradcheck_value_residual_x(n_q, n_m, n_free, seed, fast):
    """torch.autograd.gradcheck (finite differences, float64) of V, r and x* with respect to
    τ, A, f_min, f_max, on KKT-built instances with strict complementarity and unique x*
    (full Jacobians on the small ones, random projections — fast_mode — on the larger)."""
    A, tau, lower, upper, _, _ = kkt_instance(n_q, n_m, n_free, seed=seed)
    inputs = tuple(t.clone().requires_grad_() for t in (A, tau, lower, upper))
    assert torch.autograd.gradcheck(_outputs, inputs, eps=1e-6, atol=1e-7, rtol=1e-6, fast_mode=fast)


def test_gradcheck_batched_frames():
    """gradcheck (fast_mode) through a batch of three differently structured frames."""
    frames = [kkt_instance(4, 6, k, seed=40 + k)[:4] for k in range(3)]
    inputs = tuple(torch.stack(t).requires_grad_() for t in zip(*frames))
    assert torch.autograd.gradcheck(_outputs, inputs, eps=1e-6, atol=1e-7, rtol=1e-6, fast_mode=True)


def test_gradcheck_feasible_interior_value_and_residual():
    """Feasible frame with all muscles free (V = 0, r ≡ 0 nearby): gradcheck of V and r."""
    A, tau, lower, upper, _, _ = kkt_instance(3, 6, 6, seed=50, feasible=True)
    inputs = tuple(t.clone().requires_grad_() for t in (A, tau, lower, upper))
    assert torch.autograd.gradcheck(lambda *a: _outputs(*a)[:2], inputs, eps=1e-6, atol=1e-7)


def test_envelope_gradients_match_central_differences_realistic():
    """23×92 moment-arm instances: analytic dV/dτ, dV/dA (bound columns), dV/df_min, dV/df_max
    against central finite differences of the re-solved optimal value (h = 1e-5 relative)."""
    A, tau, lower, upper = realistic(6, seed=8)
    inputs = [t.clone().requires_grad_() for t in (A, tau, lower, upper)]
    res = solve_box_lsq(*inputs)
    grads = torch.autograd.grad(res.value.sum(), inputs)
    bound = (res.active_lower | res.active_upper).detach()
    g = torch.Generator().manual_seed(9)
    for k, base in enumerate((A, tau, lower, upper)):
        direction = torch.randn(base.shape, generator=g, dtype=F64) * base.abs().mean()
        if k == 0:  # V is differentiable in the columns of muscles held at a bound
            direction = direction * bound.unsqueeze(-2)
        if k >= 2:  # keep f_min < f_max
            direction = direction * 0.01
        h = 1e-5
        plus, minus = [list((A, tau, lower, upper)) for _ in range(2)]
        plus[k], minus[k] = base + h * direction, base - h * direction
        fd = (solve_box_lsq(*plus).value - solve_box_lsq(*minus).value) / (2 * h)
        analytic = (grads[k] * direction).flatten(1).sum(-1)
        torch.testing.assert_close(analytic, fd, rtol=1e-6, atol=1e-8 * float(res.value.detach().max()))


def test_envelope_multipliers_signs():
    """dV/df_min = μ_lower ≥ 0 and dV/df_max = −μ_upper ≤ 0 (raising a lower bound cannot lower
    V); checked against the reported multipliers and the KKT sign conditions."""
    A, tau, lower, upper = realistic(50, seed=10)
    lo, up = lower.clone().requires_grad_(), upper.clone().requires_grad_()
    res = solve_box_lsq(A, tau, lo, up)
    g_lo, g_up = torch.autograd.grad(res.value.sum(), (lo, up))
    torch.testing.assert_close(g_lo, res.multiplier_lower, rtol=1e-12, atol=0)
    torch.testing.assert_close(g_up, -res.multiplier_upper, rtol=1e-12, atol=0)
    tol = 1e-9 * float(res.multiplier_lower.abs().max())
    assert bool((g_lo >= -tol).all()) and bool((g_up <= tol).all())
    assert bool((g_lo[~res.active_lower] == 0).all()) and bool((g_up[~res.active_upper] == 0).all())


def test_custom_backward_matches_naive_autograd_twin():
    """The analytic backward (envelope + implicit differentiation) against plain autograd
    through the face normal equations (_box_lsq_naive), on dense 23×92 infeasible frames."""
    A, tau, lower, upper = dense(8, 23, 92, seed=11)
    tau = tau * 3  # well outside: V* > 0, unique x*
    inputs = [t.clone().requires_grad_() for t in (A, tau, lower, upper)]
    res = solve_box_lsq(*inputs)
    naive = _box_lsq_naive(*inputs, res.active_lower, res.active_upper)
    assert bool((res.value > 0).all())
    g = torch.Generator().manual_seed(12)
    for ours, theirs in zip((res.x, res.residual, res.value), naive):
        torch.testing.assert_close(ours, theirs, rtol=1e-9, atol=1e-9)
        weight = torch.randn(ours.shape, generator=g, dtype=F64)
        g1 = torch.autograd.grad((ours * weight).sum(), inputs, retain_graph=True)
        g2 = torch.autograd.grad((theirs * weight).sum(), inputs, retain_graph=True)
        for a, b in zip(g1, g2):
            torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9 * float(b.abs().max()))


def test_value_and_residual_gradients_are_consistent():
    """d‖r‖² computed through the residual's backward equals the envelope gradient of V."""
    A, tau, lower, upper = realistic(20, seed=13)
    inputs = [t.clone().requires_grad_() for t in (A, tau, lower, upper)]
    res = solve_box_lsq(*inputs)
    g_value = torch.autograd.grad(res.value.sum(), inputs, retain_graph=True)
    g_resid = torch.autograd.grad(res.residual.pow(2).sum(), inputs)
    for a, b in zip(g_value, g_resid):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9 * float(a.abs().max()))


# --------------------------------------------------------------------------------------------
# warm start, precision, devices, shapes, errors


def test_warm_start_same_solution_fewer_iterations():
    """Warm start from the previous solution of a perturbed problem: same value/residual as a
    cold solve (and same x* where unique: dense infeasible frames), fewer iterations; from the
    exact solution, one iteration and the identical x."""
    A, tau, lower, upper = dense(200, 23, 92, seed=14)
    first = solve_box_lsq(A, tau, lower, upper)
    again = solve_box_lsq(A, tau, lower, upper, x0=first.x)
    assert bool((again.iterations == 1).all())
    torch.testing.assert_close(again.x, first.x, rtol=0, atol=1e-12)

    g = torch.Generator().manual_seed(15)
    tau2 = tau + 0.01 * tau.std() * torch.randn(tau.shape, generator=g, dtype=F64)
    A2 = A * (1 + 1e-3 * torch.randn(A.shape, generator=g, dtype=F64))
    cold = solve_box_lsq(A2, tau2, lower, upper)
    warm = solve_box_lsq(A2, tau2, lower, upper, x0=first.x)
    assert bool(warm.converged.all())
    torch.testing.assert_close(warm.value, cold.value, rtol=1e-10, atol=1e-20)
    torch.testing.assert_close(warm.residual, cold.residual, rtol=0, atol=1e-9)
    unique = cold.value > 1e-6 * (tau2 ** 2).sum(-1)
    assert int(unique.sum()) > 50
    torch.testing.assert_close(warm.x[unique], cold.x[unique], rtol=0, atol=1e-8)
    assert float(warm.iterations.double().mean()) < 0.5 * float(cold.iterations.double().mean())

    A, tau, lower, upper = realistic(200, seed=16)
    first = solve_box_lsq(A, tau, lower, upper)
    tau2 = tau + 0.3 * torch.randn(tau.shape, generator=g, dtype=F64)
    cold = solve_box_lsq(A, tau2, lower, upper)
    warm = solve_box_lsq(A, tau2, lower, upper, x0=first.x)
    torch.testing.assert_close(warm.value, cold.value, rtol=1e-10, atol=1e-18)
    assert float(warm.iterations.double().mean()) < 0.5 * float(cold.iterations.double().mean())


def test_warm_start_from_bad_guess_still_exact():
    """A poor x0 (all at the upper bounds) costs iterations, not accuracy (scipy reference)."""
    A, tau, lower, upper = realistic(50, seed=17)
    res = solve_box_lsq(A, tau, lower, upper, x0=upper)
    assert bool(res.converged.all())
    assert_values_close(res.value, scipy_values(A, tau, lower, upper), tau)


def test_float32_close_to_scipy():
    """float32 inputs: outputs are float32, converged, and the value is within
    1e-3 V_ref + 3e-5 ‖τ‖² of scipy's float64 BVLS (float32 precision, default tol 1.4e-5)."""
    A, tau, lower, upper = realistic(200, seed=18, dtype=torch.float32)
    inputs = [t.clone().requires_grad_() for t in (A, tau, lower, upper)]
    res = solve_box_lsq(*inputs)
    assert res.value.dtype == torch.float32 and res.x.dtype == torch.float32
    assert bool(res.converged.all())
    assert_values_close(res.value, scipy_values(A, tau, lower, upper), tau, rtol=1e-3, atol_rel=3e-5)
    grads = torch.autograd.grad(res.value.sum() + res.residual.sum(), inputs)
    assert all(g.dtype == torch.float32 and bool(torch.isfinite(g).all()) for g in grads)


def test_float32_inputs_solved_in_float64():
    """solve_dtype=float64 on float32 inputs: float32 outputs, value within float32 round-off
    (1e-5 V_ref + 1e-9 ‖τ‖²) of scipy's float64 BVLS."""
    A, tau, lower, upper = realistic(100, seed=24, dtype=torch.float32)
    res = solve_box_lsq(A, tau, lower, upper, solve_dtype=torch.float64)
    assert res.value.dtype == torch.float32 and bool(res.converged.all())
    assert_values_close(res.value, scipy_values(A, tau, lower, upper), tau, rtol=1e-5, atol_rel=1e-9)


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_device_agnostic(device):
    """Runs on every available device; matches the CPU solution (cross-device consistency) and
    scipy; outputs and gradients live on the input's device."""
    A, tau, lower, upper = realistic(64, seed=19)
    inputs = [t.to(device).clone().requires_grad_() for t in (A, tau, lower, upper)]
    res = solve_box_lsq(*inputs)
    assert res.x.device.type == device and res.iterations.device.type == device
    assert_values_close(res.value.cpu(), scipy_values(A, tau, lower, upper), tau)
    grads = torch.autograd.grad(res.value.sum(), inputs)
    assert all(g.device.type == device for g in grads)


def test_broadcasting_and_unbatched():
    """A shared across frames broadcasts against batched τ; unbatched inputs give scalars.
    Reference: the same frames solved one by one with scipy."""
    A, tau, lower, upper = realistic(1, seed=20)
    taus = 30 * torch.randn(5, 23, generator=torch.Generator().manual_seed(21), dtype=F64)
    res = solve_box_lsq(A[0], taus, lower[0], upper[0])
    assert res.x.shape == (5, 92) and res.value.shape == (5,) and res.residual.shape == (5, 23)
    ref = scipy_values(A.expand(5, -1, -1), taus, lower.expand(5, -1), upper.expand(5, -1))
    assert_values_close(res.value, ref, taus)
    one = solve_box_lsq(A[0], taus[0], lower[0], upper[0])
    assert one.value.shape == () and one.x.shape == (92,) and one.converged.shape == ()
    assert_values_close(one.value.reshape(1), ref[:1], taus[:1])
    empty = solve_box_lsq(A[0], taus[:0], lower[0], upper[0])
    assert empty.x.shape == (0, 92)


def test_errors_name_the_problem():
    """Invalid inputs raise torchmsk's error classes with a message naming the culprit."""
    A, tau, lower, upper = realistic(2, seed=22)
    bad = upper.clone()
    bad[1, 7] = lower[1, 7] - 1
    with pytest.raises(ModelError, match=r"lower > upper at index \(1, 7\)"):
        solve_box_lsq(A, tau, lower, bad)
    with pytest.raises(MotionError, match="tau has 22 joint torques"):
        solve_box_lsq(A, tau[..., :22], lower, upper)
    with pytest.raises(ModelError, match="lower has 91 entries"):
        solve_box_lsq(A, tau, lower[..., :91], upper)
    nan_tau = tau.clone()
    nan_tau[0, 0] = float("nan")
    with pytest.raises(MotionError, match="NaN"):
        solve_box_lsq(A, nan_tau, lower, upper)
    with pytest.raises(ConfigError, match="on_fail"):
        solve_box_lsq(A, tau, lower, upper, on_fail="raise")
    with pytest.raises(ConfigError, match="max_iter"):
        solve_box_lsq(A, tau, lower, upper, max_iter=0)


def test_not_converged_is_reported_not_silent():
    """With the iteration budget cut (no interior point, one active-set step) unconverged frames
    are flagged, their KKT violation exceeds tol, and a BoxLSQConvergenceWarning is emitted."""
    A, tau, lower, upper = realistic(50, seed=23)
    with pytest.warns(BoxLSQConvergenceWarning, match="frames did not reach"):
        res = solve_box_lsq(A, tau, lower, upper, max_ipm_iter=0, max_iter=1)
    assert not bool(res.converged.all())
    assert bool((res.kkt_violation[~res.converged] > 1e-11).all())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        solve_box_lsq(A, tau, lower, upper, max_ipm_iter=0, max_iter=1, on_fail="ignore")


# --------------------------------------------------------------------------------------------
# real instances (hook)


def test_gait2392_walk_instances_match_scipy(data_root):
    """The 121 real frames of the subject01 walk (0.5–2.5 s): torchmsk's moment arms about the
    17 muscle-actuated coordinates, the Hill model's f_min/f_max (eq. 7) and the inverse-dynamics
    torques with the measured GRFs — vs scipy BVLS; the torques scaled by 1.5 as well, so that
    many frames are infeasible and bounds are active."""
    import torchmsk
    from torchmsk.dynamics.tool import prepare_motion, run_inverse_dynamics
    from torchmsk.io.external_loads import read_external_loads
    from torchmsk.muscle.hill import HillMuscles
    from torchmsk.optim.feasibility import actuated_coordinates
    pipe = data_root / "opensim-models/Pipelines/Gait2392_Simbody"
    model = torchmsk.load_model(pipe / "OutputReference/subject01_simbody.osim")
    p = prepare_motion(model, torchmsk.read_motion(pipe / "subject01_walk1_ik.mot"), lowpass_hz=6.0,
                       time_range=(0.5, 2.5))
    tau = run_inverse_dynamics(model, p, external_loads=read_external_loads(pipe / "subject01_walk1_grf.xml")).tau
    l, r = model.moment_arms(p.q)
    lower, upper = HillMuscles(model.spec.muscles).bounds(l, -(r @ p.qd[..., None])[..., 0])
    act = actuated_coordinates(model)
    A = r[..., act].transpose(-1, -2)
    assert A.shape == (121, 17, 92)
    for scale in (1.0, 1.5):
        t = scale * tau[:, act]
        res = solve_box_lsq(A, t, lower, upper)
        assert bool(res.converged.all())
        assert_values_close(res.value, scipy_values(A, t, lower, upper), t)


@pytest.mark.skipif(not any(shutil.which(c) for c in ("g++", "c++", "clang++")),
                    reason="torch.compile's inductor needs a C++ compiler on CPU")
def test_compiled_interior_point_matches_eager():
    """The interior-point step through torch.compile: the same values as the eager solve (and
    scipy's BVLS), float32 and float64, including the shrinking working batch."""
    A, tau, lower, upper = realistic(200, seed=31, n_q=7, n_m=30)
    tau[:60] = feasible_tau(A[:60], lower[:60], upper[:60], seed=5)
    eager = solve_box_lsq(A, tau, lower, upper)
    fast = solve_box_lsq(A, tau, lower, upper, compiled=True)
    assert bool(fast.converged.all())
    assert_values_close(fast.value, scipy_values(A, tau, lower, upper), tau)
    assert torch.allclose(fast.value, eager.value, rtol=1e-9, atol=1e-18 * float((tau ** 2).sum(-1).max()))
    f32 = solve_box_lsq(*(t.float() for t in (A, tau, lower, upper)), compiled=True)
    assert torch.allclose(f32.value.double(), eager.value, rtol=1e-3, atol=1e-5 * float((tau ** 2).sum(-1).max()))


def test_problem_without_rows_has_value_zero_at_the_lower_bounds():
    """n_q = 0 (a model whose coordinates are all the ground's): every x in the box minimises
    ‖A x − τ‖² = 0; the solve returns x = lower (it crashed on the empty reshape)."""
    A = torch.zeros(3, 0, 4, dtype=torch.float64)
    lower = torch.rand(3, 4, dtype=torch.float64, requires_grad=True)
    res = solve_box_lsq(A, torch.zeros(3, 0, dtype=torch.float64), lower, lower.detach() + 1.0)
    assert res.value.shape == (3,) and (res.value == 0).all() and res.residual.shape == (3, 0)
    assert torch.equal(res.x, lower) and res.converged.all()
    res.x.sum().backward()
    assert torch.equal(lower.grad, torch.ones_like(lower))
