"""The feasibility QP of Komura et al. (2001) §7 as a batched, differentiable box least squares.

Per frame, with joint torques ``τ`` from inverse dynamics (eq. 10), the moment-arm matrix ``A``
(torque per unit muscle force, eq. 14) and the Hill-model force bounds ``f_min ≤ f ≤ f_max``
(eq. 7), the paper solves::

    min_f ‖A f − τ‖²   subject to   f_min ≤ f ≤ f_max,                               (§7)

and ``τ_ext = A f* − τ`` is the torque no muscle can make; its squared norm enters the
feasibility objective ``J`` (eq. 11). :func:`solve_box_lsq` solves thousands of frames at once and
returns the optimal value with its envelope-theorem gradients (and ``τ_ext``, ``f*`` with their
implicit-function gradients on the active set).

Method (all frames in one batch, no Python loop over frames; frames that have converged leave
the working batch):

0. Where the coordinates and muscles split into groups that share no moment arm (a model's two
   legs and its trunk), each group is a problem of its own (:func:`independent_blocks`), and
   groups of one shape are solved as one batch: the factorisations shrink with n_q² n_m.

1. The problem is rewritten on the unit box: ``f = f_min + w ∘ ξ``, ``w = f_max − f_min``,
   ``ξ ∈ [0, 1]``, ``Â = A diag(w) / s``, ``τ̂ = (τ − A f_min) / s`` with one scale ``s`` per frame,
   so tolerances are relative and muscles of any strength are treated alike.
2. Cold start: a primal–dual interior-point method (Mehrotra predictor–corrector) on the unit
   box. Its Newton system ``(ÂᵀÂ + D) dξ = rhs`` (n_m × n_m, D > 0 diagonal) is solved through the
   Woodbury identity with one Cholesky factorisation of ``I + Â D⁻¹ Âᵀ`` (n_q × n_q, eigenvalues
   ≥ 1), so the wide, rank-deficient ``ÂᵀÂ`` needs no regularisation. A frame stops once its
   duality gap is below ``tol`` relative to its objective (about 10–20 iterations); bounds whose
   dual exceeds the slack, or whose slack is below ``√tol / 2``, are then taken as active. A
   frame whose residual falls below ``min(tol, 100 ε)²`` (relative) inside the box is feasible
   (V* = 0): that point is a minimiser, kept as it is, and skips step 3.
3. Polish / warm start: a primal active-set method (BVLS, Stark & Parker 1995). Each iteration
   solves the least squares on the free muscles exactly, in the row space: with the free columns
   scaled to unit norm, ``B_F``, it takes the minimum-norm step ``d = −B_F⁺ r``, from one
   eigen-decomposition of the n_q × n_q matrix ``B_F B_Fᵀ`` (frames whose free columns are so
   nearly dependent that this loses accuracy switch to an SVD of ``B_F``). A step that would leave
   the box is shortened to the first bound it meets, which joins the active set (or, where
   projecting the full step onto the box gives a lower objective, every muscle it pushes out
   joins); after a full step the bound with the most wrongly signed multiplier is released. The
   objective never increases. From the interior-point
   estimate one or two iterations suffice; from a warm start ``x0`` of a neighbouring problem
   usually one to three. Warm-started frames not done within ``max_warm_iter`` iterations (a
   crawl of one bound per iteration, typical when many redundant muscles are free) are restarted
   cold, so ``x0`` can cost a few iterations, never accuracy.

Stopping rule: a frame has converged when its last active-set step was a full step (the free
muscles solve their least squares), the free muscles' gradients ``|a_jᵀ r| / (‖a_j‖ s)`` are
below ``tol`` (or the SVD solve has been used), and every active bound's multiplier has the
right sign up to ``tol`` (``a_jᵀ r / (‖a_j‖ s) ≥ −tol`` at a lower bound, ``≤ tol`` at an upper
one; ``s`` is the frame's scale). Frames not converged within the iteration limits keep their
last feasible iterate, are flagged in ``converged``, counted in a
:class:`BoxLSQConvergenceWarning` (unless ``on_fail="ignore"``), and their ``kkt_violation``
says how far off they are.

Precision: float64 reaches scipy's BVLS optimum to ~1e-14 relative. A float32 solve is good to
about ``1e-5 ‖τ − A f_min‖²`` (round-off in the eigen/SVD solves); ``solve_dtype=torch.float64``
solves float32 inputs in float64 and returns float32.

Non-unique minimisers. ``A`` is wide (n_q < n_m), so ``f*`` is often not unique; the residual
``τ_ext`` and the value are. Cold, the tie is broken by the interior-point limit (a point
strictly inside the optimal face: redundant muscles share the load instead of sitting at a
bound) followed by the minimum-norm correction, in muscle-capacity units ``‖a_j‖ w_j Δξ_j``, that
makes it exact; warm, by the minimum-norm corrections from ``x0``. Muscles whose moment arms are
all zero (or whose bounds coincide) are set to ``f_min``.

Differentiability (:class:`_BoxLSQFunction`). With ``r = A x* − τ``, ``G = 2 Aᵀ r`` (the gradient of
V in f) and the Lagrangian ``‖A f − τ‖² − μ_lᵀ(f − f_min) − μ_uᵀ(f_max − f)``, stationarity gives
``μ_l = G`` on lower-active, ``μ_u = −G`` on upper-active muscles (zero on free ones), and the
envelope theorem::

    dV/dτ = −2 r,   dV/dA = 2 r x*ᵀ,   dV/df_min = μ_l ≥ 0,   dV/df_max = −μ_u ≤ 0

(raising a lower bound can only raise V, raising an upper bound only lower it). ``r`` and ``x*``
are differentiated implicitly on the active set F (free) / B (bound)::

    dx_F = −(A_FᵀA_F)⁺ dA_Fᵀ r + A_F⁺ (dτ − dA x* − A_B dx_B),   dx_B = d(bound),
    dr   = (I − P_F)(dA x* + A_B dx_B − dτ) − A_F⁺ᵀ dA_Fᵀ r,        P_F = A_F A_F⁺,

with ``2 rᵀ dr = dV`` exactly (so ``value`` and ``‖residual‖²`` have consistent gradients).
These are derivatives of V, r, x* wherever those are differentiable: always in τ (V is the
squared distance from τ to a convex set, hence C¹); in (A, f_min, f_max) under strict
complementarity and, for ``A``, a unique ``x*`` (free columns independent) or ``r = 0``. Elsewhere
they are the derivatives along the solution returned (for V an element of its Clarke
gradient). Second derivatives are not provided (``once_differentiable``).

The code follows these steps: the input checks and the entry point here; step 0 in
``blocks.py``; step 1 and the driver of steps 2–3 in ``solve.py``; step 2 in ``interior_point.py``;
step 3 and the stopping rule in ``active_set.py``; the gradients in ``gradients.py``; the batched
products they share in ``linalg.py``.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from torchmsk.errors import ConfigError, ModelError, MotionError
from torchmsk.shapes import broadcast_shapes

from .blocks import _solve_blocks
from .gradients import _attribute_bounds, _BoxLSQFunction
from .linalg import _matvec, _rmatvec

__all__ = ["BoxLSQResult", "BoxLSQConvergenceWarning", "solve_box_lsq"]


class BoxLSQConvergenceWarning(RuntimeWarning):
    """Some frames of :func:`solve_box_lsq` did not reach the KKT tolerance within ``max_iter``."""


@dataclass(frozen=True)
class BoxLSQResult:
    """Solution of ``min ‖A x − τ‖²`` s.t. ``lower ≤ x ≤ upper`` for a batch of frames.

    Attributes:
        x: ``(..., n_m)`` minimiser (muscle forces f*), inside the bounds exactly.
        residual: ``(..., n_q)`` ``A x − τ`` (the paper's τ_ext, §7), differentiable.
        value: ``(...,)`` ``‖residual‖²``, differentiable with envelope-theorem gradients.
        active_lower: ``(..., n_m)`` bool, ``x == lower`` held by the bound.
        active_upper: ``(..., n_m)`` bool, ``x == upper`` held by the bound (both where lower == upper).
        multiplier_lower: ``(..., n_m)`` ``μ_l = dV/d lower`` (≥ 0 up to tol, zero off the bound).
        multiplier_upper: ``(..., n_m)`` ``μ_u = −dV/d upper`` (≥ 0 up to tol, zero off the bound).
        iterations: ``(...,)`` int64, interior-point plus active-set iterations spent on the frame.
        converged: ``(...,)`` bool, the KKT conditions hold to ``tol``.
        kkt_violation: ``(...,)`` largest relative violation of stationarity / multiplier signs,
            ``max_j |a_jᵀ r|_violating / (‖a_j‖ s)`` with ``s`` the frame's scale (≈ ‖τ − A lower‖).
    """

    x: Tensor
    residual: Tensor
    value: Tensor
    active_lower: Tensor
    active_upper: Tensor
    multiplier_lower: Tensor
    multiplier_upper: Tensor
    iterations: Tensor
    converged: Tensor
    kkt_violation: Tensor


# --------------------------------------------------------------------------------------------
# public entry point


def solve_box_lsq(
    A: Tensor,
    tau: Tensor,
    lower: Tensor,
    upper: Tensor,
    *,
    x0: Tensor | None = None,
    max_iter: int | None = None,
    tol: float | None = None,
    max_ipm_iter: int = 60,
    max_warm_iter: int = 10,
    solve_dtype: torch.dtype | None = None,
    on_fail: Literal["warn", "ignore"] = "warn",
    compiled: bool = False,
    certify_feasible: bool = False,
) -> BoxLSQResult:
    """Batched box-constrained least squares, the feasibility QP of Komura et al. (2001) §7.

    Solves ``min_x ‖A x − τ‖²`` subject to ``lower ≤ x ≤ upper`` per frame (module docstring:
    method, stopping rule, tie-break among minimisers, gradients).

    Args:
        A: ``(..., n_q, n_m)`` moment-arm matrix (torque per unit muscle force), n_m ≥ 1.
        tau: ``(..., n_q)`` joint torques from inverse dynamics.
        lower: ``(..., n_m)`` lower force bounds f_min (eq. 7), finite.
        upper: ``(..., n_m)`` upper force bounds f_max (eq. 7), finite, ``≥ lower``.
            Leading dims of all inputs broadcast against each other.
        x0: optional ``(..., n_m)`` warm start (e.g. the previous solution); clamped into the box.
        max_iter: active-set iterations allowed after the interior point (default ``n_m + 20``).
        tol: relative KKT tolerance (default ``ε^0.7`` of the solve dtype: 1e-11 in float64,
            1.4e-5 in float32).
        max_ipm_iter: interior-point iterations allowed (cold start).
        max_warm_iter: active-set iterations allowed from ``x0`` before a frame restarts cold.
        solve_dtype: dtype of the (detached) solve; default the inputs' (at least float32).
            ``torch.float64`` solves float32 problems to float64 accuracy (outputs stay float32):
            in float32 the value is only good to about ``1e-5 ‖τ − A lower‖²``.
        on_fail: ``"warn"`` emits a :class:`BoxLSQConvergenceWarning` naming how many frames did
            not converge; ``"ignore"`` leaves it to ``result.converged``.
        compiled: run the interior-point step through ``torch.compile`` (inductor fuses its ~45
            elementwise passes: the whole solve about 1.6× faster on the gait2392 loss's 3 840
            frames on one CPU thread, after a one-off compile of seconds to a minute per process;
            needs inductor's C++ compiler on CPU or Triton on GPU). Same method, same tolerances;
            results agree with the eager solve to round-off.
        certify_feasible: before each interior-point step, test whether the iterate's
            minimum-norm correction ``ξ − Â⁺ r`` (in the unit box, one Cholesky factor of
            ``Â Âᵀ`` per solve) is a feasible point (V* = 0), and if so return it: feasible
            frames leave after ~2 steps instead of ~6 (float32) / ~10 (float64); where few
            frames are feasible the tests cost ~15 % (measured on 2 % feasible frames). The value,
            residual and gradients are the same to round-off; ``x`` of those frames is another
            point of the same feasible set (the minimum-norm correction of an early iterate, not
            the later iterate the interior point reaches), so the default is off.

    Returns:
        :class:`BoxLSQResult`; ``x``, ``residual`` and ``value`` carry autograd gradients with
        respect to ``A``, ``tau``, ``lower`` and ``upper`` (not ``x0``).
    """
    if on_fail not in ("warn", "ignore"):
        raise ConfigError(f"solve_box_lsq: on_fail={on_fail!r}; expected 'warn' or 'ignore'")
    A, tau, lower, upper, x0, batch = _broadcast_inputs(A, tau, lower, upper, x0)
    n_q, n_m = A.shape[-2:]
    work_dtype = torch.promote_types(A.dtype, torch.float32) if solve_dtype is None else solve_dtype
    if not work_dtype.is_floating_point or torch.finfo(work_dtype).bits < 32:
        raise ConfigError(f"solve_box_lsq: solve_dtype={solve_dtype}; expected torch.float32 or "
                          "torch.float64")
    eps = torch.finfo(work_dtype).eps
    tol = eps**0.7 if tol is None else float(tol)
    max_iter = n_m + 20 if max_iter is None else int(max_iter)
    if not (tol > 0 and max_iter >= 1 and max_ipm_iter >= 0 and max_warm_iter >= 1):
        raise ConfigError(
            f"solve_box_lsq: tol={tol}, max_iter={max_iter}, max_ipm_iter={max_ipm_iter}, "
            f"max_warm_iter={max_warm_iter}; expected tol > 0, max_iter ≥ 1, max_ipm_iter ≥ 0, "
            "max_warm_iter ≥ 1"
        )

    if n_q == 0:    # no torque to make (a model whose coordinates are all the ground's): V = 0 anywhere
        return _no_rows(A, tau, lower, batch)

    with torch.no_grad():
        flat = [t.detach().reshape(-1, *t.shape[len(batch):]).to(work_dtype)
                for t in (A, tau, lower, upper)]
        x0_flat = None if x0 is None else x0.detach().reshape(-1, n_m).to(work_dtype)
        sol = _solve_blocks(*flat, x0_flat, max_iter=max_iter, tol=tol, max_ipm_iter=max_ipm_iter,
                            max_warm_iter=max_warm_iter, compiled=compiled, certify=certify_feasible)
        x_flat, at_lower, at_upper, iterations, converged, kkt = sol

    unconverged = int((~converged).sum())
    if unconverged and on_fail == "warn":
        warnings.warn(
            f"solve_box_lsq: {unconverged} of {converged.numel()} frames did not reach the KKT "
            f"tolerance {tol:g} within max_iter={max_iter} active-set iterations "
            f"(worst relative violation {float(kkt.max()):.3g}); raise max_iter or check the "
            "inputs (result.converged marks them)",
            BoxLSQConvergenceWarning,
            stacklevel=2,
        )

    def unflat(t: Tensor) -> Tensor:
        return t.reshape(tuple(batch) + tuple(t.shape[1:]))

    x_star = unflat(x_flat).to(A.dtype)
    at_lower, at_upper = unflat(at_lower), unflat(at_upper)
    with torch.no_grad():
        residual = _matvec(A, x_star) - tau
        grad_x = 2.0 * _rmatvec(A, residual)
        lower_attr, upper_attr = _attribute_bounds(at_lower, at_upper, grad_x)
    x, residual, value = _BoxLSQFunction.apply(A, tau, lower, upper, x_star, residual, grad_x,
                                               lower_attr, upper_attr)
    with torch.no_grad():
        mult_lower = torch.where(lower_attr, grad_x, 0.0)
        mult_upper = torch.where(upper_attr, -grad_x, 0.0)
    return BoxLSQResult(
        x=x,
        residual=residual,
        value=value,
        active_lower=at_lower,
        active_upper=at_upper,
        multiplier_lower=mult_lower,
        multiplier_upper=mult_upper,
        iterations=unflat(iterations),
        converged=unflat(converged),
        kkt_violation=unflat(kkt).to(A.dtype),
    )


def _no_rows(A: Tensor, tau: Tensor, lower: Tensor, batch) -> BoxLSQResult:
    """The problem with no rows (n_q = 0): every x in the box is a minimiser with V = 0; x = lower,
    the tie-break a cold solve makes for muscles whose moment arms are all zero."""
    x = lower.expand(tuple(batch) + lower.shape[-1:])
    residual = _matvec(A, x) - tau
    value = (residual ** 2).sum(-1)
    true = torch.ones(x.shape, dtype=torch.bool, device=x.device)
    zero = torch.zeros_like(x)
    return BoxLSQResult(x=x, residual=residual, value=value, active_lower=true, active_upper=~true,
                        multiplier_lower=zero, multiplier_upper=zero,
                        iterations=torch.zeros(tuple(batch), dtype=torch.long, device=x.device),
                        converged=torch.ones(tuple(batch), dtype=torch.bool, device=x.device),
                        kkt_violation=torch.zeros(tuple(batch), dtype=A.dtype, device=x.device))


def _all_finite(t: Tensor) -> bool:
    """No NaN/inf in ``t``: one reduction (a sum is finite when every entry is, unless it
    overflows, which the full test then rules out)."""
    return bool(torch.isfinite(t.sum())) or bool(torch.isfinite(t).all())


def _broadcast_inputs(A, tau, lower, upper, x0):
    """Checks shapes and values, broadcasts the leading dims; returns the tensors and batch shape."""
    for name, t, nd in (("A", A, 2), ("tau", tau, 1), ("lower", lower, 1), ("upper", upper, 1)):
        if not isinstance(t, Tensor) or t.ndim < nd or not t.is_floating_point():
            raise ModelError(
                f"solve_box_lsq: {name} must be a floating tensor with at least {nd} dim(s), got "
                f"{type(t).__name__} {getattr(t, 'shape', '')}"
            )
    dtype = torch.promote_types(torch.promote_types(A.dtype, tau.dtype),
                                torch.promote_types(lower.dtype, upper.dtype))
    A, tau, lower, upper = (t.to(dtype) for t in (A, tau, lower, upper))
    n_q, n_m = A.shape[-2:]
    if n_m < 1:
        raise ModelError("solve_box_lsq: A has no columns (no muscles); expected n_m ≥ 1")
    if tau.shape[-1] != n_q:
        raise MotionError(
            f"solve_box_lsq: tau has {tau.shape[-1]} joint torques but A has n_q={n_q} rows; "
            "pass the torques of the coordinates A was built for"
        )
    for name, t in (("lower", lower), ("upper", upper)) + ((("x0", x0),) if x0 is not None else ()):
        if t.shape[-1] != n_m:
            raise ModelError(
                f"solve_box_lsq: {name} has {t.shape[-1]} entries but A has n_m={n_m} columns "
                "(muscles); pass one bound per muscle in A's column order"
            )
    leading = {"A": A.shape[:-2], "tau": tau.shape[:-1], "lower": lower.shape[:-1],
               "upper": upper.shape[:-1], **({} if x0 is None else {"x0": x0.shape[:-1]})}
    try:     # not torch.broadcast_shapes: its first call imports torch's symbolic shapes (~0.4 s)
        batch = torch.Size(broadcast_shapes(*leading.values()))
    except ValueError:
        raise MotionError("solve_box_lsq: the leading (frame) dims do not broadcast: "
                          + ", ".join(f"{k} {tuple(v)}" for k, v in leading.items())) from None
    A = A.expand(*batch, n_q, n_m)
    tau = tau.expand(*batch, n_q)
    lower = lower.expand(*batch, n_m)
    upper = upper.expand(*batch, n_m)
    x0 = None if x0 is None else x0.expand(*batch, n_m)
    with torch.no_grad():
        if not _all_finite(tau):
            raise MotionError("solve_box_lsq: tau has NaN/inf entries; check the motion and its "
                              "inverse dynamics")
        if not (_all_finite(A) and _all_finite(lower) and _all_finite(upper)):
            raise ModelError("solve_box_lsq: A, lower or upper has NaN/inf entries; muscle "
                             "moment arms and force bounds must be finite")
        bad = lower > upper
        if bool(bad.any()):
            idx = bad.nonzero()[0].tolist()
            raise ModelError(
                f"solve_box_lsq: lower > upper at index {tuple(idx)} "
                f"({float(lower[tuple(idx)]):g} > {float(upper[tuple(idx)]):g}); the Hill model's "
                "f_min must not exceed f_max (check the muscle's parameters)"
            )
    return A, tau, lower, upper, x0, batch

