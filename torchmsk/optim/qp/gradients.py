"""Gradients of the box least squares: the envelope theorem for the value and implicit
differentiation on the active set for the minimiser and residual (:class:`_BoxLSQFunction`), with its
plain-autograd twin :func:`_box_lsq_naive`."""
from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from .linalg import _column_norms, _matvec, _rmatvec, _svd_wide


def _attribute_bounds(at_lower: Tensor, at_upper: Tensor, grad_x: Tensor):
    """Disjoint masks saying which bound a bound muscle's force follows.

    A muscle with lower == upper is held by both; it follows the bound whose multiplier is
    non-negative (lower where ``G ≥ 0``), so ``dV/d lower + dV/d upper = G`` there.
    """
    lower_attr = at_lower & ~(at_upper & (grad_x < 0))
    upper_attr = at_upper & ~lower_attr
    return lower_attr, upper_attr


class _BoxLSQFunction(torch.autograd.Function):
    """``(A, τ, lower, upper; x*, r, G, masks) ↦ (x*, r = A x* − τ, V = ‖r‖²)`` with the analytic
    backward.

    ``x*`` and the active masks come from the solver, ``r`` and ``G = 2 Aᵀ r`` with the masks'
    attribution (:func:`_attribute_bounds`) from the caller, who needs them for the multipliers
    too (no gradient through any of them); the backward implements the
    envelope theorem for V and implicit differentiation on the active set for x* and r (package
    docstring). Its plain-autograd twin is :func:`_box_lsq_naive`.
    """

    @staticmethod
    def forward(ctx, A, tau, lower, upper, x_star, residual, grad_x, lower_attr, upper_attr):
        x, residual = x_star.clone(), residual.clone()
        value = (residual * residual).sum(-1)
        ctx.save_for_backward(A, x, residual, grad_x, lower_attr, upper_attr)
        ctx.face = None
        ctx.set_materialize_grads(False)
        return x, residual, value

    @staticmethod
    @once_differentiable
    def backward(ctx, g_x, g_residual, g_value):
        A, x, r, grad_x, lower_attr, upper_attr = ctx.saved_tensors
        bound = lower_attr | upper_attr
        # g_A = u xᵀ − r vᵀ and g_τ = −u, accumulated as vectors: one or two A-sized passes
        u = v = g_bound = None   # g_bound: cotangent of the bound muscles' forces x_B

        if g_value is not None:  # envelope theorem
            c = g_value.unsqueeze(-1)
            u = 2.0 * c * r
            g_bound = c * grad_x

        if g_residual is not None or g_x is not None:  # implicit differentiation on the face
            if ctx.face is None:     # kept for further backward passes through the same graph
                ctx.face = _face_operators(A, ~bound)    # (one per residual column, as in Gauss–Newton)
            proj, pinv_T, pinv = ctx.face
            free = ~bound
            w_r = torch.zeros_like(r) if g_residual is None else g_residual
            v_x = torch.zeros_like(x) if g_x is None else g_x
            v_free = torch.where(free, v_x, 0.0)
            s = w_r - _matvec(proj, w_r)                 # (I − P_F) w
            p = pinv(w_r)                                # A_F⁺ w
            q = pinv_T(v_free)                           # A_F⁺ᵀ v_F
            zz = pinv(q)                                 # (A_FᵀA_F)⁺ v_F = A_F⁺ A_F⁺ᵀ v_F
            sq = s - q
            u = sq if u is None else u + sq
            v = p + zz
            g_face = _rmatvec(A, sq) + v_x
            g_bound = g_face if g_bound is None else g_bound + g_face

        if u is None:
            return (None,) * 9
        g_A = u.unsqueeze(-1) * x.unsqueeze(-2)
        if v is not None:
            g_A = torch.addcmul(g_A, r.unsqueeze(-1), v.unsqueeze(-2), value=-1)
        g_tau = -u
        g_bound = torch.where(bound, g_bound, 0.0)
        g_lower = torch.where(lower_attr, g_bound, 0.0)
        g_upper = torch.where(upper_attr, g_bound, 0.0)
        return g_A, g_tau, g_lower, g_upper, None, None, None, None, None


def _face_operators(A: Tensor, free: Tensor):
    """Projector ``P_F (..., n_q, n_q)`` and maps ``v ↦ A_F⁺ᵀ v``, ``w ↦ A_F⁺ w`` of the free columns.

    The pseudo-inverse is weighted like the solver's tie-break (free columns scaled to unit
    norm, ``A_F⁺ = N⁻¹ B_F⁺``); it equals the plain pseudo-inverse when the free columns are
    independent, the case where x* is differentiable. One SVD of ``B_F`` (not of ``B_F B_Fᵀ``,
    whose squared condition number would lose nearly dependent columns).
    """
    n_m = A.shape[-1]
    norm = _column_norms(A)
    inv_norm = torch.where(free & (norm > 0), 1.0 / norm.clamp_min(torch.finfo(A.dtype).tiny), 0.0)
    B = A * inv_norm.unsqueeze(-2)
    U, S, V = _svd_wide(B)
    rank = S > n_m * torch.finfo(A.dtype).eps * S[..., :1]
    s_inv = torch.where(rank, 1.0 / S, 0.0)
    U_rank = U * rank.to(A.dtype).unsqueeze(-2)
    proj = U_rank @ U_rank.mT

    def pinv_T(v):  # A_F⁺ᵀ v = U S⁺ Vᵀ N⁻¹ v
        return _matvec(U, s_inv * _rmatvec(V, inv_norm * v))

    def pinv(w):  # A_F⁺ w = N⁻¹ V S⁺ Uᵀ w
        return inv_norm * _matvec(V, s_inv * _rmatvec(U, w))

    return proj, pinv_T, pinv


def _box_lsq_naive(A: Tensor, tau: Tensor, lower: Tensor, upper: Tensor,
                   active_lower: Tensor, active_upper: Tensor):
    """Plain-autograd twin of :class:`_BoxLSQFunction` (tests only): ``(x*, r, V)`` re-solved on a face.

    Given the active masks (no gradient), solves the free muscles' normal equations
    ``A_FᵀA_F x_F = A_Fᵀ(τ − A_B x_B)`` with ``torch.linalg.solve`` so autograd differentiates
    through the solve. Requires independent free columns (a unique x*).
    """
    free = ~(active_lower | active_upper)
    x_bound = torch.where(active_lower, lower, torch.where(active_upper, upper, 0.0))
    A_free = A * free.to(A.dtype).unsqueeze(-2)
    rhs = _rmatvec(A_free, tau - _matvec(A, x_bound))
    gram = A_free.mT @ A_free + torch.diag_embed((~free).to(A.dtype))
    x_free = torch.linalg.solve(gram, rhs.unsqueeze(-1)).squeeze(-1)
    x = x_bound + torch.where(free, x_free, 0.0)
    residual = _matvec(A, x) - tau
    return x, residual, (residual * residual).sum(-1)
