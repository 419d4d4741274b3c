"""Step 3 of the box least squares, the polish and warm start: a primal active-set method (BVLS,
Stark & Parker 1995) with exact face solves; its stopping rule and the KKT violation."""
from __future__ import annotations

import torch
from torch import Tensor

from .linalg import _matvec, _rmatvec, _svd_wide


def _active_set(A, tau, colnorm, dead, xi, at_lo, at_up, *, tol, max_iter):
    """Active-set iterations from a feasible ``ξ`` with bound masks; returns ξ, masks, iters, converged.

    Frames leave the working batch as soon as they satisfy the stopping rule (package docstring).
    """
    n_batch, n_q, n_m = A.shape
    xi, at_lo, at_up = xi.clone(), at_lo.clone(), at_up.clone()
    iterations = torch.zeros(n_batch, dtype=torch.long, device=A.device)
    converged = torch.zeros(n_batch, dtype=torch.bool, device=A.device)
    inv_norm = torch.where(dead, 0.0, 1.0 / colnorm.clamp_min(torch.finfo(A.dtype).tiny))

    work = torch.arange(n_batch, device=A.device)
    A_w, inv_w, dead_w, tau_w = A, inv_norm, dead, tau
    x, lo, up = xi[work], at_lo[work], at_up[work]
    precise = torch.zeros_like(work, dtype=torch.bool)
    for _ in range(max_iter):
        if work.numel() == 0:
            break
        x, lo, up, done, precise = _active_set_step(A_w, tau_w, inv_w, dead_w, x, lo, up, precise, tol)
        xi[work], at_lo[work], at_up[work] = x, lo, up
        iterations[work] += 1
        converged[work] = done
        if bool(done.any()):
            keep = (~done).nonzero().squeeze(-1)
            work, x, lo, up, precise, A_w, tau_w, inv_w, dead_w = (
                t.index_select(0, keep) for t in (work, x, lo, up, precise, A_w, tau_w, inv_w, dead_w))
    return xi, at_lo, at_up, iterations, converged


def _active_set_step(A, tau, inv_norm, dead, xi, at_lo, at_up, precise, tol):
    """One iteration for a working batch; returns ξ, the masks, which frames converged, ``precise``.

    ``precise`` marks frames whose face solve goes through an SVD of ``B_F`` instead of the
    eigen-decomposition of ``B_F B_Fᵀ``: the latter squares the condition number, so nearly
    dependent free columns (σ below ~√ε σ_max) are lost, which a free gradient above ``tol``
    after a full step reveals; such a frame switches to the SVD for its remaining iterations.
    """
    free = ~(at_lo | at_up | dead)
    scale_free = torch.where(free, inv_norm, 0.0)
    B_free = A * scale_free.unsqueeze(-2)
    residual = _matvec(A, xi) - tau
    step = -scale_free * _min_norm_solve(B_free, residual, precise)

    # ratio test: shorten the step at the first bound it meets, which joins the active set ...
    inf = torch.tensor(torch.inf, dtype=xi.dtype, device=xi.device)
    to_bound = torch.where(step < 0, -xi / step, torch.where(step > 0, (1 - xi) / step, inf))
    to_bound = torch.where(free, to_bound, inf)
    alpha, blocking = to_bound.min(dim=-1)
    blocked = alpha < 1
    xi_ratio = (xi + alpha.clamp_max(1.0).unsqueeze(-1) * step).clamp(0.0, 1.0)
    hit = torch.zeros_like(free).scatter_(-1, blocking.unsqueeze(-1), blocked.unsqueeze(-1))
    hit_lo, hit_up = hit & (step < 0), hit & (step > 0)
    xi_ratio = torch.where(hit_lo, 0.0, torch.where(hit_up, 1.0, xi_ratio))
    # ... unless the full step projected onto the box does better: then every muscle it pushed
    # out joins at once (projected Newton); either way the objective decreases monotonically
    xi_proj = (xi + step).clamp(0.0, 1.0)
    use_proj = blocked & (_objective(A, tau, xi_proj) < _objective(A, tau, xi_ratio))
    proj = use_proj.unsqueeze(-1)
    xi = torch.where(proj, xi_proj, xi_ratio)
    at_lo = at_lo | torch.where(proj, free & (xi_proj <= 0), hit_lo)
    at_up = at_up | torch.where(proj, free & (xi_proj >= 1), hit_up)

    # after a full step: stationarity of the free muscles (a failure reveals a lossy eigen
    # solve), then the multipliers' signs
    solved = ~blocked
    grad = _rmatvec(A, _matvec(A, xi) - tau) * inv_norm
    free_ok = torch.where(free, grad.abs(), 0.0).amax(dim=-1) <= tol
    go_precise = solved & ~free_ok & ~precise
    wrong = torch.where(at_lo, -grad, 0.0) + torch.where(at_up, grad, 0.0)
    worst, release = wrong.max(dim=-1)
    do_release = solved & ~go_precise & (worst > tol)
    rel = torch.zeros_like(free).scatter_(-1, release.unsqueeze(-1), do_release.unsqueeze(-1))
    at_lo, at_up = at_lo & ~rel, at_up & ~rel
    done = solved & ~go_precise & ~do_release
    return xi, at_lo, at_up, done, precise | go_precise


def _min_norm_solve(B: Tensor, r: Tensor, precise: Tensor) -> Tensor:
    """``B⁺ r`` for ``B (b, n_q, n_m)``, ``r (b, n_q)``: eigen-decomposition of the smaller Gram
    matrix (``B Bᵀ`` when wide, ``Bᵀ B`` when tall, e.g. a regularised problem's stacked rows), or
    SVD where ``precise``.

    Singular values below ``10 n ε`` (eigen, n the Gram's size) / ``max(n_q, n_m) ε`` (SVD) times
    the largest count as zero, so exactly dependent muscles (e.g. two crossing only the same joint)
    share the step.
    """
    n_q, n_m = B.shape[-2:]
    tall = n_q > n_m
    eps = torch.finfo(B.dtype).eps
    if tall:
        lam, V = torch.linalg.eigh(B.mT @ B)
        lam_inv = torch.where(lam > 10 * n_m * eps * lam[..., -1:].clamp_min(0.0), 1.0 / lam, 0.0)
        out = _matvec(V, lam_inv * _rmatvec(V, _rmatvec(B, r)))
    else:
        lam, U = torch.linalg.eigh(B @ B.mT)
        lam_inv = torch.where(lam > 10 * n_q * eps * lam[..., -1:].clamp_min(0.0), 1.0 / lam, 0.0)
        out = _rmatvec(B, _matvec(U, lam_inv * _rmatvec(U, r)))
    idx = precise.nonzero().squeeze(-1)
    if idx.numel():
        if tall:      # Bᵀ = U S Vᵀ (wide)  ⇒  B⁺ r = U S⁻¹ Vᵀ r
            U, S, V = _svd_wide(B[idx].mT)
            s_inv = torch.where(S > n_q * eps * S[..., :1], 1.0 / S, 0.0)
            out[idx] = _matvec(U, s_inv * _rmatvec(V, r[idx]))
        else:
            U, S, V = _svd_wide(B[idx])
            s_inv = torch.where(S > n_m * eps * S[..., :1], 1.0 / S, 0.0)
            out[idx] = _matvec(V, s_inv * _rmatvec(U, r[idx]))
    return out


def _objective(A: Tensor, tau: Tensor, xi: Tensor) -> Tensor:
    r = _matvec(A, xi) - tau
    return (r * r).sum(-1)


def _kkt_violation(A, tau, colnorm, dead, xi, at_lo, at_up):
    """``(B,)`` largest relative KKT violation: free gradients and wrongly signed multipliers."""
    grad = _rmatvec(A, _matvec(A, xi) - tau) / colnorm.clamp_min(torch.finfo(A.dtype).tiny)
    free = ~(at_lo | at_up | dead)
    viol = torch.where(free, grad.abs(), 0.0)
    viol = viol + torch.where(at_lo & ~dead, (-grad).clamp_min(0.0), 0.0)
    viol = viol + torch.where(at_up & ~dead, grad.clamp_min(0.0), 0.0)
    return viol.amax(dim=-1)
