"""The solver on flattened, detached frames ``(B, n_q, n_m)``: the unit-box rewrite (step 1), the
warm start, the interior-point cold start (step 2) and the active-set polish (step 3)."""
from __future__ import annotations

import torch
from torch import Tensor

from .active_set import _active_set, _kkt_violation
from .interior_point import _interior_point
from .linalg import _column_norms, _matvec


def _solve_flat(A, tau, lower, upper, x0, *, max_iter, tol, max_ipm_iter, max_warm_iter, compiled=False,
                certify=False):
    """Solves frames ``(B, n_q, n_m)``; returns x, at_lower, at_upper, iterations, converged, kkt."""
    n_batch, n_q, n_m = A.shape
    width = upper - lower
    A_hat, tau_hat, colnorm = _unit_box_problem(A, tau, lower, width)
    eps = torch.finfo(A.dtype).eps
    # Columns that cannot move the residual (no moment arm, or lower == upper) sit at f_min.
    dead = colnorm <= 8 * n_q * eps
    iterations = torch.zeros(n_batch, dtype=torch.long, device=A.device)
    converged = torch.zeros(n_batch, dtype=torch.bool, device=A.device)
    xi = torch.zeros_like(lower)
    at_lo = torch.zeros_like(dead)
    at_up = torch.zeros_like(dead)

    if x0 is not None:
        xi0 = torch.where(width > 0, (x0 - lower) / width.clamp_min(torch.finfo(A.dtype).tiny), 0.0)
        xi0 = xi0.clamp(0.0, 1.0)
        xi, at_lo, at_up, it, converged = _active_set(
            A_hat, tau_hat, colnorm, dead, xi0, (xi0 <= 0) & ~dead, (xi0 >= 1) & ~dead,
            tol=tol, max_iter=max_warm_iter)
        iterations += it

    cold = (~converged).nonzero().squeeze(-1)
    if cold.numel():
        xi_c, lo_c, up_c, it_ipm, exact = _interior_point(
            *(_rows(t, cold) for t in (A_hat, tau_hat, dead)), tol=tol, max_iter=max_ipm_iter,
            compiled=compiled, certify=certify)
        xi[cold], at_lo[cold], at_up[cold] = xi_c, lo_c, up_c
        iterations[cold] += it_ipm
        converged[cold[exact]] = True
        polish = cold[~exact]
        if polish.numel():
            xi_p, lo_p, up_p, it_as, conv_p = _active_set(
                *(_rows(t, polish) for t in (A_hat, tau_hat, colnorm, dead, xi, at_lo, at_up)),
                tol=tol, max_iter=max_iter)
            xi[polish], at_lo[polish], at_up[polish] = xi_p, lo_p, up_p
            iterations[polish] += it_as
            converged[polish] = conv_p

    kkt = _kkt_violation(A_hat, tau_hat, colnorm, dead, xi, at_lo, at_up)
    x = (lower + width * xi).clamp(lower, upper)
    active_lower = at_lo | dead
    active_upper = at_up | (width <= 0)
    x = torch.where(active_lower & ~at_up, lower, torch.where(at_up, upper, x))
    return x, active_lower, active_upper, iterations, converged, kkt


def _rows(t: Tensor, index: Tensor) -> Tensor:
    """``t[index]`` for sorted, distinct frame indices (from ``nonzero``): ``t`` itself, not a copy,
    when they are all of its frames (a copy of a 10 000-frame A is 170 MB in float64)."""
    return t if index.numel() == t.shape[0] else t.index_select(0, index)


def _unit_box_problem(A, tau, lower, width):
    """Maps the problem onto ``ξ ∈ [0, 1]^n_m``: returns ``Â (B, n_q, n_m)``, ``τ̂ (B, n_q)``, ``‖â_j‖``.

    ``A f − τ = s (Â ξ − τ̂)`` with ``f = lower + width ∘ ξ``; the scale ``s`` (per frame) makes
    ``‖τ̂‖ ≤ 1`` and every column norm ``≤ 1``, so all tolerances are relative.
    """
    tau_hat = tau - _matvec(A, lower)
    colnorm = _column_norms(A) * width            # ‖a_j‖ w_j, without an A-sized temporary
    scale = torch.maximum(torch.linalg.vector_norm(tau_hat, dim=-1), colnorm.amax(dim=-1))
    scale = scale.clamp_min(torch.finfo(A.dtype).tiny).unsqueeze(-1)
    return A * (width / scale).unsqueeze(-2), tau_hat / scale, colnorm / scale
