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
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from torchmsk.errors import ConfigError, ModelError, MotionError
from torchmsk.model.wrap.common import _broadcast_shapes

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


def _column_norms(A: Tensor) -> Tensor:
    """``‖a_j‖`` of ``A (..., n_q, n_m)`` as ``(..., n_m)`` (a plain sum of squares: several times
    faster on CPU than ``linalg.vector_norm`` over a non-last dim; entries here are far from
    overflow)."""
    return (A * A).sum(-2).sqrt()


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
        batch = torch.Size(_broadcast_shapes(*leading.values()))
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


# --------------------------------------------------------------------------------------------
# the solver on flattened, detached tensors


def independent_blocks(pattern: Tensor) -> list[tuple[list[int], list[int]]]:
    """Independent sub-problems of a box least squares with sparsity ``pattern (n_q, n_m)`` bool.

    Rows (coordinates) and columns (muscles) joined by a non-zero entry belong together; each
    connected component ``(rows, columns)`` is a problem of its own (a model's legs and trunk
    share no muscle), so ``min ‖A x − τ‖²`` is the sum of the components' minima. Columns with no
    non-zero entry and rows with none are in no component. Sorted by first column.
    """
    n_q, n_m = pattern.shape
    parent = list(range(n_q + n_m))          # union–find over rows 0..n_q-1, columns n_q..

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in pattern.nonzero().tolist():
        a, b = find(i), find(n_q + j)
        if a != b:
            parent[b] = a
    groups: dict[int, tuple[list[int], list[int]]] = {}
    for j, used in enumerate(pattern.any(0).tolist()):
        if used:
            groups.setdefault(find(n_q + j), ([], []))[1].append(j)
    for i in range(n_q):
        if find(i) in groups:
            groups[find(i)][0].append(i)
    return sorted(groups.values(), key=lambda g: g[1][0])


def _sparsity_pattern(A: Tensor) -> Tensor:
    """``(n_q, n_m)`` bool: the entries of ``A (B, n_q, n_m)`` that are non-zero in some frame; the
    largest ``|A|`` over the frames, reduced in A's memory order (a reduction over the leading
    dim of a transposed view, the loss's moment arms, is several times slower)."""
    if A.shape[0] == 0:
        return torch.zeros(A.shape[1:], dtype=torch.bool, device=A.device)
    if A.mT.is_contiguous():
        return A.mT.abs().amax(0).mT > 0
    return A.contiguous().abs().amax(0) > 0


def _gather_blocks(A: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
    """The blocks ``A[:, rows[c]][:, :, cols[c]]`` of ``A (B, n_q, n_m)`` as ``(B·C, r, k)`` for
    ``rows (C, r)``, ``cols (C, k)``: one gather along each frame's storage, in A's memory order
    (the loss's moment arms are a transposed view; advanced indexing is several times slower)."""
    n_batch, n_q, n_m = A.shape
    if A.mT.is_contiguous():
        flat, offset = A.mT.reshape(n_batch, -1), cols[:, None, :] * n_q + rows[:, :, None]
    else:
        flat, offset = A.reshape(n_batch, -1), rows[:, :, None] * n_m + cols[:, None, :]
    return flat.index_select(1, offset.flatten()).view(n_batch * rows.shape[0], rows.shape[1], cols.shape[1])


def _solve_blocks(A, tau, lower, upper, x0, **options):
    """:func:`_solve_flat` on each independent block of the frames ``(B, n_q, n_m)``
    (:func:`independent_blocks` of their common sparsity pattern); blocks of one shape are solved
    as one batch. The factorisations shrink with n_q² n_m (the elementwise work per muscle does
    not; measured on the gait2392 walk: ~13 % faster eagerly, and the compiled step's gain is
    on these small blocks). Same returns as :func:`_solve_flat`; ``iterations`` is the most any
    block of the frame took."""
    blocks = independent_blocks(_sparsity_pattern(A))
    if len(blocks) <= 1:
        return _solve_flat(A, tau, lower, upper, x0, **options)
    n_batch, n_q, n_m = A.shape
    x = lower.clone()                          # columns in no block cannot move the residual:
    at_lo = torch.ones_like(lower, dtype=torch.bool)       # they sit at f_min, as dead ones do
    at_up = upper <= lower
    iterations = torch.zeros(n_batch, dtype=torch.long, device=A.device)
    converged = torch.ones(n_batch, dtype=torch.bool, device=A.device)
    kkt = torch.zeros(n_batch, dtype=A.dtype, device=A.device)
    shapes: dict[tuple[int, int], list[tuple[list[int], list[int]]]] = {}
    for rows, cols in blocks:
        shapes.setdefault((len(rows), len(cols)), []).append((rows, cols))
    for group in shapes.values():
        rows = torch.tensor([r for r, _ in group], device=A.device)              # (C, r)
        cols = torch.tensor([c for _, c in group], device=A.device)              # (C, k)
        C, k = cols.shape
        sub_A = _gather_blocks(A, rows, cols)                                  # (B·C, r, k)
        sub = [t[:, idx].flatten(0, 1) for t, idx in ((tau, rows), (lower, cols), (upper, cols))]
        sub_x0 = None if x0 is None else x0[:, cols].flatten(0, 1)
        xs, lo, up, it, conv, viol = _solve_flat(sub_A, *sub, sub_x0, **options)
        flat = cols.flatten()
        x[:, flat] = xs.reshape(n_batch, C * k)
        at_lo[:, flat] = lo.reshape(n_batch, C * k)
        at_up[:, flat] = up.reshape(n_batch, C * k)
        iterations = torch.maximum(iterations, it.reshape(n_batch, C).amax(-1))
        converged &= conv.reshape(n_batch, C).all(-1)
        kkt = torch.maximum(kkt, viol.reshape(n_batch, C).amax(-1))
    return x, at_lo, at_up, iterations, converged, kkt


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


# Batched matrix–vector products as row vector × matrix: about twice as fast on CPU as the
# column form (A @ v[..., None]) for these small, many matrices.
def _matvec(A: Tensor, v: Tensor) -> Tensor:
    """``A v`` for ``A (..., m, n)``, ``v (..., n)``."""
    return (v.unsqueeze(-2) @ A.mT).squeeze(-2)


def _rmatvec(A: Tensor, v: Tensor) -> Tensor:
    """``Aᵀ v`` for ``A (..., m, n)``, ``v (..., m)``."""
    return (v.unsqueeze(-2) @ A).squeeze(-2)


# --------------------------------------------------------------------------------------------
# cold start: primal-dual interior point on the unit box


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
        from ..compiling import compiled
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


# --------------------------------------------------------------------------------------------
# polish and warm start: primal active set with exact face solves


def _active_set(A, tau, colnorm, dead, xi, at_lo, at_up, *, tol, max_iter):
    """Active-set iterations from a feasible ``ξ`` with bound masks; returns ξ, masks, iters, converged.

    Frames leave the working batch as soon as they satisfy the stopping rule (module docstring).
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


def _svd_wide(B: Tensor):
    """Thin SVD ``B = U diag(S) Vᵀ`` of ``B (..., n_q, n_m)`` via QR of ``Bᵀ`` and an SVD of the small
    factor: as accurate as a direct SVD (no squaring), and batched on every device (direct
    batched SVD of wide matrices falls back to a loop on some GPU back ends)."""
    Q, R = torch.linalg.qr(B.mT)
    U, S, Wh = torch.linalg.svd(R.mT, full_matrices=False)
    return U, S, Q @ Wh.mT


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


# --------------------------------------------------------------------------------------------
# differentiation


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
    envelope theorem for V and implicit differentiation on the active set for x* and r (module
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
