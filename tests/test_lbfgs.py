"""The converter's L-BFGS stage (issue #19): its line search against a closed-form 1-D case with a
domain boundary (NaN beyond it), its direction against the explicit BFGS inverse-Hessian update,
and the stage alone on a short window of the subject01 walk."""
from __future__ import annotations

import math
import os

import pytest
import torch

from torchmsk.optim.optimizers import backtracking_line_search, lbfgs_direction


def test_backtracking_backs_off_a_nan_boundary_to_the_closed_form_step():
    """f(x) = (x − 2)² for x < 3, NaN beyond (outside the domain). From x = 0 along d = 1
    (slope f'(0) = −4) with a first step of 8, the trials are t = 8, 4 (NaN: backed off, not
    stopped) and t = 2, the minimiser, where f = 0 ≤ f(0) + c₁·2·(−4) (Armijo)."""
    trials = []

    def phi(t):
        trials.append(t)
        x = 0.0 + t
        return (float("nan") if x >= 3.0 else (x - 2.0) ** 2), {"x": x}
    t, value, payload = backtracking_line_search(phi, 4.0, -4.0, 8.0)
    assert trials == [8.0, 4.0, 2.0]
    assert (t, value, payload["x"]) == (2.0, 0.0, 2.0)


def test_backtracking_enforces_sufficient_decrease_and_refuses_ascent():
    """f(x) = x² from x = 1 along d = −1 (slope −2), first step 2: t = 2 gives f = 1, no decrease
    (rejected: 1 > 1 − c₁·2·2), t = 1 gives f = 0 (accepted). An ascent direction (slope ≥ 0)
    and a domain that is NaN everywhere give None."""
    t, value, _ = backtracking_line_search(lambda t: ((1.0 - t) ** 2, None), 1.0, -2.0, 2.0)
    assert (t, value) == (1.0, 0.0)
    assert backtracking_line_search(lambda t: ((1.0 + t) ** 2, None), 1.0, 2.0, 1.0) is None
    assert backtracking_line_search(lambda t: (math.inf, None), 1.0, -2.0, 1.0, max_trials=5) is None


def test_two_loop_direction_equals_the_explicit_bfgs_inverse_hessian():
    """Nocedal & Wright eq. 6.17 applied pair by pair to H₀ = γI (γ = sᵀy/yᵀy of the newest pair),
    H ← (I − ρ s yᵀ) H (I − ρ y sᵀ) + ρ s sᵀ, gives the matrix whose −H g the two-loop recursion
    returns; and H satisfies the secant condition H y = s of the newest pair."""
    gen = torch.Generator().manual_seed(0)
    n = 5
    M = torch.randn(n, n, generator=gen, dtype=torch.float64)
    A = M @ M.T + n * torch.eye(n, dtype=torch.float64)
    s = [torch.randn(n, generator=gen, dtype=torch.float64) for _ in range(3)]
    y = [A @ si for si in s]
    g = torch.randn(n, generator=gen, dtype=torch.float64)
    eye = torch.eye(n, dtype=torch.float64)
    H = float(s[-1] @ y[-1]) / float(y[-1] @ y[-1]) * eye
    for si, yi in zip(s, y):
        rho = 1.0 / float(yi @ si)
        H = (eye - rho * torch.outer(si, yi)) @ H @ (eye - rho * torch.outer(yi, si)) + rho * torch.outer(si, si)
    assert torch.allclose(lbfgs_direction(g, s, y), -H @ g, rtol=1e-12, atol=1e-12)
    assert torch.equal(lbfgs_direction(g, [], []), -g)
    assert torch.allclose(lbfgs_direction(y[-1], s, y), -s[-1], rtol=1e-12, atol=1e-12)   # secant: H y = s


def test_lbfgs_alone_converts_a_short_walk_window(data_root):
    """optim.lm_steps=0 optim.lbfgs_steps=30 on the subject01 walk, 0.9–1.4 s: the objective and J
    fall by more than 50× (before this stage stopped after its first step, J unchanged), every
    recorded value is finite, and the history holds the accepted points: it never rises, and its
    last entry is the final motion's objective (evaluated afresh)."""
    from torchmsk import pipeline
    from torchmsk.effects import Body, World
    from torchmsk.pipeline.checkpoint import Task
    from torchmsk.pipeline.config import default_settings
    os.environ["TORCHMSK_DATA"] = str(data_root)
    problem = pipeline.load_problem({"motion": {"start": 0.9, "end": 1.4}})
    s = default_settings(lm_steps=0, lbfgs_steps=30, progress=False, target_tau_ext_rms=0.0, target_balance_rms=0.0)
    task = Task(problem, Body(problem.model, problem.muscles), World(problem.model.gravity.clone()), problem.q,
                problem.phases, problem.footprints, 0.05)
    conv = task.converter(s).convert(problem.times, problem.q, problem.q, problem.phases, problem.footprints)
    values = [h["objective"] for h in conv.history]
    assert len(values) == 30 and all(h["stage"] == "lbfgs" for h in conv.history)
    assert all(math.isfinite(h[k]) for h in conv.history for k in ("objective", "J", "tau_ext_rms", "balance_rms"))
    assert all(b <= a for a, b in zip(values, values[1:]))
    assert conv.objective_final < conv.objective_initial / 50 and conv.J_final < conv.J_initial / 50
    assert conv.objective_final == pytest.approx(values[-1], rel=1e-6)
