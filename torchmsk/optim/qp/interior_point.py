"""Step 2 of the box least squares, the cold start: a primal–dual interior-point method (Mehrotra
predictor–corrector) on the unit box, its Newton systems solved through the Woodbury identity."""
from __future__ import annotations

import math

import torch

from .linalg import _matvec, _rmatvec


def _interior_point(A, tau, dead, *, tol, max_iter, compiled=False, certify=False):
    """Mehrotra predictor–corrector for ``min ½‖A ξ − τ‖²``, ``0 ≤ ξ ≤ 1`` (batch ``(B, ...)``).

    Duals ``z`` (for ξ ≥ 0) and ``w`` (for ξ ≤ 1). Stops a frame once its duality gap
    ``ξᵀz + (1−ξ)ᵀw`` is below ``tol · max(objective, tol)``: relative to the objective, because
    nearly feasible frames (small V*, the common case late in a spacetime optimisation) need
    the gap well below V* before the bounds can be read off. Returns ξ with the bounds taken as
    active (dual above slack, or slack below ``√tol / 2``) snapped onto them, those masks, and
    the iterations per frame, and which frames it solved outright: feasible ones (V* = 0), whose
    residual it brought below ``min(tol, 100 ε)²`` (relative) inside the box — any such point is
    a minimiser, returned as it is with no bound active, and needs no polish. With ``certify``,
    before each step a frame whose minimum-norm correction ``ξ − A⁺ r`` (one Cholesky factor of
    ``A Aᵀ`` per call) lies in the box with that residual is solved outright at that point.
    """
    n_batch, n_q, n_m = A.shape
    xi = torch.full((n_batch, n_m), 0.5, dtype=A.dtype, device=A.device)
    r = _matvec(A, xi) - tau
    grad = _rmatvec(A, r)
    zeta = grad.abs().mean(-1, keepdim=True).clamp_min(1e-2)
    z = grad.clamp_min(0.0) + zeta
    w = (-grad).clamp_min(0.0) + zeta
    gap = (xi * z + (1 - xi) * w).sum(-1)
    out_xi, out_z, out_w = xi.clone(), z.clone(), w.clone()
    iterations = torch.zeros(n_batch, dtype=torch.long, device=A.device)
    exact = torch.zeros(n_batch, dtype=torch.bool, device=A.device)
    exact_tol = min(tol, 100 * torch.finfo(A.dtype).eps) ** 2

    work = torch.arange(n_batch, device=A.device)
    A_w, tau_w = A, tau
    gram = torch.linalg.cholesky_ex(A @ A.mT) if certify else None     # (factor, info)
    eye = torch.eye(n_q, dtype=A.dtype, device=A.device)
    # eagerly, Â of every step is written into one buffer (its rows 0..b): a fresh A-sized
    # tensor per step costs as much again in page faults once A is large
    step, scratch = (_compiled_ipm_step(), None) if compiled else (_ipm_step, torch.empty_like(A))

    def leave(done, solved, it, new, old=None, moved=None):
        """Records the frames ``done`` of the working batch: their iterate ``new`` (ξ, z, w; the
        ``old`` one where not ``moved``), whether solved outright, ``it`` iterations. Returns the
        indices of the frames that stay."""
        left = done.nonzero().squeeze(-1)
        out = work[left]
        picked = [a[left] for a in new]
        if old is not None:
            keep_old = ~moved[left].unsqueeze(-1)
            picked = [torch.where(keep_old, b[left], a) for a, b in zip(picked, old)]
        out_xi[out], out_z[out], out_w[out] = picked
        exact[out], iterations[out] = solved[left], it
        return (~done).nonzero().squeeze(-1)

    for it in range(max_iter):
        if work.numel() == 0:
            break
        if gram is not None:
            point, feasible = _feasible_point(A_w, tau_w, xi, r, *gram, exact_tol)
            if bool(feasible.any()):
                keep = leave(feasible, feasible, it, (point, z, w))
                work, xi, z, w, r, gap, A_w, tau_w = (
                    t.index_select(0, keep) for t in (work, xi, z, w, r, gap, A_w, tau_w))
                gram = tuple(t.index_select(0, keep) for t in gram)
                if work.numel() == 0:
                    break
        new_xi, new_z, new_w, r, ok, gap = step(A_w, tau_w, xi, z, w, r, gap, eye,
                                                None if scratch is None else scratch[:work.numel()])
        objective = (r * r).sum(-1)
        zero = objective <= exact_tol
        done = (gap <= tol * objective.clamp_min(tol)) | ~ok | zero
        if it == max_iter - 1:
            done = torch.ones_like(done)
        if bool(done.any()):     # frames leaving the working batch keep their last iterate
            # a stalled frame keeps the iterate it had
            keep = leave(done, zero, it + 1, (new_xi, new_z, new_w), (xi, z, w), ok)
            work, new_xi, new_z, new_w, r, gap, A_w, tau_w = (
                t.index_select(0, keep) for t in (work, new_xi, new_z, new_w, r, gap, A_w, tau_w))
            if gram is not None:
                gram = tuple(t.index_select(0, keep) for t in gram)
        xi, z, w = new_xi, new_z, new_w

    near = math.sqrt(tol) / 2
    at_lo = ((out_z > out_xi) | (out_xi <= near)) & (out_xi < 0.5) & ~dead & ~exact[:, None]
    at_up = ((out_w > 1 - out_xi) | (1 - out_xi <= near)) & (out_xi >= 0.5) & ~dead & ~exact[:, None]
    out_xi = torch.where(at_lo, 0.0, torch.where(at_up, 1.0, out_xi))
    return out_xi, at_lo, at_up, iterations, exact


def _feasible_point(A, tau, xi, r, factor, info, exact_tol):
    """``ξ − Aᵀ(AAᵀ)⁻¹ r`` (``r = A ξ − τ``; ``factor``, ``info``: ``cholesky_ex(A Aᵀ)``) and
    ``(b,)`` whether it lies in ``[0, 1]`` with ``‖A ξ' − τ‖² ≤ exact_tol``: a feasible point,
    hence a minimiser with V = 0."""
    point = xi - _rmatvec(A, torch.cholesky_solve(r.unsqueeze(-1), factor).squeeze(-1))
    rest = _matvec(A, point) - tau
    inside = (point.amin(-1) >= 0) & (point.amax(-1) <= 1)     # NaN fails
    return point, inside & (info == 0) & ((rest * rest).sum(-1) <= exact_tol)


_COMPILED_STEP = []


def _compiled_ipm_step():
    """:func:`_ipm_step` through ``torch.compile`` (built once per process, dynamic in the batch
    size so a shrinking working batch does not recompile)."""
    if not _COMPILED_STEP:
        from ...compiling import compiled
        _COMPILED_STEP.append(compiled(_ipm_step, dynamic=True))
    return _COMPILED_STEP[0]


def _ipm_step(A, tau, xi, z, w, r, gap, eye, scratch=None):
    """One predictor–corrector step from ``ξ, z, w`` with ``r = A ξ − τ`` and the duality gap
    ``ξᵀz + (1−ξ)ᵀw`` (shape ``(b,)``); returns the new ξ, z, w, and ``r``, the gap there, and
    ``ok`` ``(b,)``: False where the step failed (failed factorisation, tiny step, non-finite
    values), whose ξ, z, w the caller must not take (their ``r`` and gap stay the old ones).
    ``scratch``: optional ``(b, n_q, n_m)`` buffer for ``Â`` (None: a new tensor).

    Newton system: ``(AᵀA + D) dξ = −Aᵀr + t`` with ``D = diag(z/ξ + w/(1−ξ))`` and ``t = 0``
    for the affine predictor ``(dξ_a, dz_a, dw_a)``, then ``t = c_l/ξ − c_u/(1−ξ)`` for the
    corrector, with Mehrotra's centred, second-order targets ``c_l = σμ − dξ_a dz_a``,
    ``c_u = σμ + dξ_a dw_a`` (σ = (μ_aff/μ)³); the duals follow as ``dz = c_l/ξ − z − (z/ξ) dξ``,
    ``dw = c_u/(1−ξ) − w + (w/(1−ξ)) dξ`` (``c = 0`` for the predictor). Through Woodbury, with ``Â = A D⁻¹`` and the n_q × n_q
    Cholesky factor of ``M = I + Â Aᵀ``: ``dξ = D⁻¹ (t − Aᵀ M⁻¹ (r + Â t))`` — one factorisation
    per step, ``Aᵀr`` is never formed, and no large terms cancel (the textbook
    ``D⁻¹ rhs − D⁻¹Aᵀ M⁻¹ A D⁻¹ rhs`` subtracts two of size ``‖D⁻¹‖`` on the free muscles).
    ``D`` is floored at ``100 ε`` (a proximal term on the free muscles, whose ``D → 0``): it
    keeps ``M`` numerically positive definite in float32 and costs only accuracy that the
    active-set polish restores.
    """
    n = 2 * xi.shape[-1]
    inv_lo, inv_up = xi.reciprocal(), (1 - xi).reciprocal()
    z_lo, w_up = z * inv_lo, w * inv_up
    d_inv = (z_lo + w_up + 100 * torch.finfo(xi.dtype).eps).reciprocal()
    A_d = (A * d_inv.unsqueeze(-2) if scratch is None
           else torch.mul(A, d_inv.unsqueeze(-2), out=scratch))
    chol, info = torch.linalg.cholesky_ex(torch.baddbmm(eye, A_d, A.mT))

    def newton(u):             # Aᵀ M⁻¹ u
        return _rmatvec(A, torch.cholesky_solve(u.unsqueeze(-1), chol).squeeze(-1))

    mu = (gap / n).unsqueeze(-1)
    neg_z, neg_w = -z, -w
    # predictor (affine scaling); its dual ratios dz/z = −1 − dξ/ξ, dw/w = −1 + dξ/(1−ξ)
    dx = -d_inv * newton(r)
    p, q = dx * inv_lo, dx * inv_up
    dz = torch.addcmul(neg_z, z, p, value=-1)
    dw = torch.addcmul(neg_w, w, q)
    alpha = _step_to_boundary(p, q).clamp_max(1.0)
    # μ after the affine step: (1 − α) gap + α² Σ dξ (dz − dw), from the linearised complementarity
    mu_aff = ((1 - alpha) * gap.unsqueeze(-1) + alpha * alpha * (dx * (dz - dw)).sum(-1, keepdim=True)) / n
    sigma_mu = (mu_aff / mu).clamp(0.0, 1.0) ** 3 * mu
    # corrector with Mehrotra's second-order term
    t_lo = torch.addcmul(sigma_mu * inv_lo, p, dz, value=-1)     # (σμ − dξ dz) / ξ
    t_up = torch.addcmul(sigma_mu * inv_up, q, dw)               # (σμ + dξ dw) / (1 − ξ)
    t = t_lo - t_up
    dx = d_inv * (t - newton(r + _matvec(A, d_inv * t)))
    dz = torch.addcmul(t_lo + neg_z, z_lo, dx, value=-1)
    dw = torch.addcmul(t_up + neg_w, w_up, dx)
    alpha = (0.99 * _step_to_boundary(dx * inv_lo, dx * inv_up, dz / z, dw / w)).clamp_max(1.0)
    xi, z, w = torch.addcmul(xi, alpha, dx), torch.addcmul(z, alpha, dz), torch.addcmul(w, alpha, dw)
    # NaN fails both bounds' tests
    ok = (info == 0) & (alpha.squeeze(-1) > 1e-8) & (xi.amin(-1) > 0) & (xi.amax(-1) < 1)
    ok = ok & torch.isfinite(z.sum(-1) + w.sum(-1))
    r = torch.where(ok.unsqueeze(-1), _matvec(A, xi) - tau, r)
    gap = torch.where(ok, torch.addcmul(w, xi, z - w).sum(-1), gap)
    return xi, z, w, r, ok, gap


def _step_to_boundary(p, q, dz_z=None, dw_w=None):
    """Largest α (per frame, shape ``(b, 1)``) keeping ξ+αdξ ∈ [0,1] and z+αdz, w+αdw ≥ 0, from
    ``p = dξ/ξ``, ``q = dξ/(1−ξ)`` and the duals' ``dz/z``, ``dw/w`` (default the affine step's,
    ``−1 − p`` and ``−1 + q``): ``1 / max(0, max q, −min p, −min dz/z, −min dw/w)`` (``inf``
    where nothing blocks)."""
    p_min, p_max, q_min, q_max = p.amin(-1), p.amax(-1), q.amin(-1), q.amax(-1)
    if dz_z is None:
        dual = torch.maximum(1 + p_max, 1 - q_min)
    else:
        dual = torch.maximum(-dz_z.amin(-1), -dw_w.amin(-1))
    rate = torch.maximum(torch.maximum(q_max, -p_min), dual)
    return rate.clamp_min(0.0).reciprocal().unsqueeze(-1)
