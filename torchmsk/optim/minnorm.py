"""Weighted minimum-norm problems with bounds, solved on their duals, batched over frames.

:func:`solve_min_norm` solves ``min ½ Σ w x²  s.t.  B x = τ, l <= x <= u`` — static
optimisation's problem. For multipliers λ the minimiser over the box is x(λ) = clip(W⁻¹Bᵀλ, l, u),
and Newton's method on B x(λ) = τ, with the free variables' Jacobian B_F W_F⁻¹ B_Fᵀ (n_q × n_q),
converges in a handful of steps; a backtracking line search on the concave dual keeps it monotone.
Where no free variable reaches a row (every muscle crossing it at a bound — at the start, λ = 0,
all muscles sit below their minimum activation, so with only residual actuators the muscle rows
have no free variable) that Jacobian is singular and its step useless; the step is then damped
Levenberg–Marquardt style, ``(B_F W_F⁻¹ B_Fᵀ + μ D) d = r`` with D the diagonal of B W⁻¹ Bᵀ,
μ raised per frame while the line search only accepts short steps and lowered after full ones
(μ = 1 is a scaled-gradient step; μ → 1e-12 is Newton's).

:func:`regularized_feasibility` is the feasibility QP of §7 with a tiny Tikhonov term,
``V = min_{l<=f<=u} ½‖A f − τ‖² + ½ ε Σ (f/s)²`` — a box least squares with the augmented matrix
``[A; √ε diag(1/s)]``, solved by :func:`~torchmsk.optim.qp.solve_box_lsq` with its envelope
gradients. The term makes the minimiser unique even where muscles with identical moment arms share
a load, so V is continuously differentiable (the pure QP has kinks there).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..shapes import broadcast_shapes
from ..errors import ConfigError
from .qp import solve_box_lsq

__all__ = ["MinNormResult", "solve_min_norm", "regularized_feasibility"]


@dataclass
class MinNormResult:
    x: torch.Tensor            # (..., n)
    multipliers: torch.Tensor  # (..., n_q)
    residual: torch.Tensor     # (..., n_q)  τ − B x
    converged: torch.Tensor    # (...,) bool
    iterations: int


def _dual_from_z(z, B, tau, lam, w, lo, hi):
    """D(λ) = min_x ½xᵀWx − λᵀ(Bx − τ), attained at x = clip(z / w) with z = Bᵀλ; for a stack of
    trial multipliers along dim -2 (z (..., S, n), lam (..., S, n_q))."""
    x = torch.maximum(torch.minimum(z / w, hi), lo)
    Bx = (B @ x.transpose(-1, -2)).transpose(-1, -2)                  # (..., S, n_q)
    return 0.5 * (w * x * x).sum(-1) - (lam * (Bx - tau)).sum(-1), x, Bx


@torch.no_grad()
def solve_min_norm(B: torch.Tensor, tau: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor,
                   weights: torch.Tensor | None = None, *, max_iter: int = 400, tol: float = 1e-9,
                   ridge: float = 1e-12) -> MinNormResult:
    """Solve ``min ½ Σ w x²  s.t.  B x = τ, lower <= x <= upper`` for every frame.

    Args:
        B: ``(F, n_q, n)``; tau: ``(F, n_q)``; lower, upper: ``(F, n)``; weights ``(F, n)``
            (positive; default 1). F frames (flatten any batch dims first).
        tol: stop when ``|τ − B x|∞ <= tol · (1 + |τ|∞)``.
    Returns:
        :class:`MinNormResult`; ``converged`` False marks frames whose equality cannot be met in
        the bounds (or that did not converge) — their residual says by how much.
    """
    w = torch.ones_like(lower) if weights is None else weights.expand_as(lower)
    if bool((w <= 0).any()):
        raise ConfigError("static optimisation weights must be positive")
    F, n_q = tau.shape
    lam = tau.new_zeros(tau.shape)
    steps = tau.new_tensor([2.0 ** -k for k in range(24)])
    scale = 1.0 + tau.abs().amax(-1)
    eye = torch.eye(n_q, dtype=tau.dtype, device=tau.device)
    damping = ((B * B) / w[:, None, :]).sum(-1)                               # diag(B W⁻¹ Bᵀ) (F, n_q)
    mu = tau.new_full((F,), ridge)
    active = torch.arange(F, device=tau.device)
    it = 0
    for it in range(1, max_iter + 1):
        Ba, ta, la, wa, lo, hi = B[active], tau[active], lam[active], w[active], lower[active], upper[active]
        z = (Ba.transpose(-1, -2) @ la[..., None])[..., 0]
        value, x, Bx = _dual_from_z(z[:, None], Ba, ta[:, None], la[:, None], wa[:, None], lo[:, None], hi[:, None])
        r = ta - Bx[:, 0]
        done = r.abs().amax(-1) <= tol * scale[active]
        if bool(done.all()):
            active = active[:0]
            break
        free = ((z > lo * wa) & (z < hi * wa)).to(B.dtype) / wa
        H = (Ba * free[:, None, :]) @ Ba.transpose(-1, -2)
        H = H + (ridge * (1.0 + H.diagonal(dim1=-2, dim2=-1).amax(-1)))[:, None, None] * eye
        d = torch.linalg.solve(H + torch.diag_embed(mu[active, None] * damping[active]), r[..., None])[..., 0]
        zd = (Ba.transpose(-1, -2) @ d[..., None])[..., 0]
        trial_lam = la[:, None] + steps[:, None] * d[:, None]                  # (F, S, n_q)
        trial_z = z[:, None] + steps[:, None] * zd[:, None]
        vals = _dual_from_z(trial_z, Ba, ta[:, None], trial_lam, wa[:, None], lo[:, None], hi[:, None])[0]
        ok = vals >= value - 1e-12 * value.abs()
        # no trial step keeps the dual from falling (d far too long where the Newton matrix is
        # singular): keep λ and raise μ
        step = torch.where(ok.any(-1), steps[ok.float().argmax(-1)], 0.0)
        grow = torch.where(step < 2.0 ** -6, 100.0, torch.where(step == 1.0, 0.1, 1.0))
        mu = mu.index_copy(0, active, (mu[active] * grow).clamp(ridge, 1.0))
        new = la + step[:, None] * d
        lam = lam.index_copy(0, active, torch.where(done[:, None], la, new))
        active = active[~done]
    z = (B.transpose(-1, -2) @ lam[..., None])[..., 0]
    _, x, Bx = _dual_from_z(z[:, None], B, tau[:, None], lam[:, None], w[:, None], lower[:, None], upper[:, None])
    x, r = x[:, 0], tau - Bx[:, 0]
    return MinNormResult(x, lam, r, r.abs().amax(-1) <= tol * scale, it)



@dataclass
class RegularizedFeasibility:
    value: torch.Tensor      # (...,) V, differentiable
    residual: torch.Tensor   # (..., n_q) τ_ext = A f* − τ, differentiable
    x: torch.Tensor          # (..., n_m) f*, differentiable
    converged: torch.Tensor  # (...,) bool


def regularized_feasibility(A: torch.Tensor, tau: torch.Tensor, lower: torch.Tensor,
                            upper: torch.Tensor, scale: torch.Tensor, epsilon: float = 1e-4
                            ) -> RegularizedFeasibility:
    """``V = min_{l<=f<=u} ½‖A f − τ‖² + ½ ε Σ (f_i / scale_i)²`` for every frame.

    Args:
        A: ``(..., n_q, n_m)``; tau ``(..., n_q)``; lower, upper ``(..., n_m)``; scale ``(n_m,)``
            (e.g. each muscle's peak force, so that ε weighs normalised forces); ε in (N·m)².
    Returns:
        :class:`RegularizedFeasibility` in the inputs' dtype (solved in float64); ``value`` has
        gradients with respect to A, τ, the bounds.
    """
    if epsilon <= 0:
        raise ConfigError(f"epsilon must be positive, got {epsilon}")
    lead = torch.Size(broadcast_shapes(A.shape[:-2], tau.shape[:-1], lower.shape[:-1], upper.shape[:-1]))
    n_q, n_m = A.shape[-2:]
    rows = torch.diag_embed(epsilon ** 0.5 / scale.to(A)).expand(lead + (n_m, n_m))
    aug = torch.cat([A.expand(lead + (n_q, n_m)), rows], -2)
    rhs = torch.cat([tau.expand(lead + (n_q,)), tau.new_zeros(lead + (n_m,))], -1)
    # float64 solve: the stacked system's Gram matrix spans ~1/ε in scale, beyond float32's eigh
    sol = solve_box_lsq(aug, rhs, lower, upper, on_fail="ignore", solve_dtype=torch.float64)
    return RegularizedFeasibility(0.5 * sol.value, sol.residual[..., :n_q], sol.x, sol.converged)
