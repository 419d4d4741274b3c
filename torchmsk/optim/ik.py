"""Inverse kinematics: model coordinates from captured marker positions, all frames at once.

Per frame ``t`` the objective is OpenSim's (``InverseKinematicsSolver`` on Simbody's
``Assembler``, goals ``Markers`` and ``QValue``):

    f_t(q) = 1/2 sum_m w_m |x_m(q) - y_tm|^2 / sum_m w_m  +  1/2 sum_k W_k (q_k - v_tk)^2

over the markers ``m`` seen in that frame (NaN targets are skipped, so the normalisation changes
with them, as in Simbody's ``Markers::calcGoal``), ``x_m(q)`` the model point, ``w_m`` the
``IKMarkerTask`` weights, and ``W_k``, ``v_tk`` the ``IKCoordinateTask`` weights and values.
Coordinates that OpenSim *clamps* stay in their ranges (``Assembler::restrictQ``), locked ones keep
their value, and coupled (dependent) ones follow their independent coordinate
(``CoordinateCouplerConstraint``, enforced exactly). An optional temporal smoothness term
``1/2 lambda |q_t - q_{t-1}|^2`` ties neighbouring frames.

The solver is a projected Levenberg–Marquardt (Gauss–Newton with Marquardt's diagonal damping) on
the weighted residuals with the analytic point Jacobians of :meth:`Model.point_jacobians`: every
frame's normal equations are a small ``(n_q, n_q)`` block, and the blocks of all frames are solved
in one batched Cholesky factorisation. Bounds are handled by an active set: a coordinate at a
bound whose gradient pushes outward is held there for the step, and every step is projected
(clamped) onto the box. Per frame, a step is accepted only if it lowers ``f_t``; damping adapts per
frame. With smoothness the frames are solved alone first, then together: the block-tridiagonal
normal equations of the whole trial are solved by conjugate gradients preconditioned with the
per-frame blocks (still batched over frames), steps accepted on the total objective.

Warm starts (``warm_start=True``), instead of OpenSim's frame-after-frame sequence: the first frame
is solved from several headings of the root (the model may face any way in the lab) and random
poses; every eighth frame is then solved from that solution (the root's translation by one
Gauss–Newton step, then all coordinates), and all frames from those solutions interpolated in time
(cubic Hermite); finally frames whose error stands out (against the running median, or against both
neighbours) are re-solved from the nearest trusted frame's solution on either side, sweep after
sweep (local minima left by the batched start).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import ConfigError, ModelError, MotionError

__all__ = ["IKResult", "CoordinateTargets", "model_marker_points", "solve_ik", "run_ik",
           "bvh_targets", "bvh_scale_factors", "scale_to_bvh", "bvh_coordinate_targets", "run_bvh_ik",
           "coordinate_targets", "model_to_bvh", "marker_errors"]


@dataclass
class CoordinateTargets:
    """Coordinate tasks: coordinates ``index (K,)`` held near ``value (T, K)`` or ``(K,)`` with
    weights ``weight (K,)`` (OpenSim's ``IKCoordinateTask``)."""
    index: torch.Tensor
    value: torch.Tensor
    weight: torch.Tensor


@dataclass
class IKResult:
    """``q (T, n_q)`` (rad, m, model order; couplers enforced), per-frame marker errors (m) of the
    markers used — ``errors (T, M)`` (NaN where unseen), ``rms (T,)``, ``max (T,)`` — and the
    objective ``cost (T,)``, ``converged (T,)``, the LM ``iterations`` run and ``time (T,)``."""
    q: torch.Tensor
    errors: torch.Tensor
    rms: torch.Tensor
    max: torch.Tensor
    cost: torch.Tensor
    converged: torch.Tensor
    iterations: int
    marker_names: list[str] = field(default_factory=list)
    time: np.ndarray | None = None


# ---- model side ------------------------------------------------------------------------------------
def model_marker_points(model, names) -> tuple[torch.Tensor, torch.Tensor]:
    """Body indices ``(M,)`` and body-frame locations ``(M, 3)`` of the model markers ``names``.

    Raises:
        ModelError naming the markers the model does not have.
    """
    index = {n: i for i, n in enumerate(model.marker_names)}
    missing = [n for n in names if n not in index]
    if missing:
        raise ModelError(f"model {model.spec.name!r} ({model.spec.file}) has no markers {missing}; "
                         f"its markers are {model.marker_names}")
    idx = torch.tensor([index[n] for n in names], dtype=torch.long, device=model.device)
    return model.marker_body[idx], model.marker_local[idx]


def _points(model, q, body, local, jacobians: bool):
    if jacobians:
        return model.point_kinematics(q, body, local)
    kin = model.kinematics(q)
    return kin.q, model.points_in_ground(kin.R, kin.p, body, local), None


def marker_errors(model, q: torch.Tensor, targets: torch.Tensor, body: torch.Tensor,
                  local: torch.Tensor) -> torch.Tensor:
    """Distances ``(..., M)`` between model points at ``q (..., n_q)`` and ``targets (..., M, 3)``
    (NaN where the target is NaN)."""
    _, x, _ = _points(model, q, body, local, False)
    return (x - targets).norm(dim=-1)


# ---- the batched projected Levenberg–Marquardt ---------------------------------------------------------
@dataclass
class _Problem:
    targets: torch.Tensor        # (T, M, 3), NaN = unseen
    body: torch.Tensor           # (M,)
    local: torch.Tensor          # (M, 3)
    sqrt_w: torch.Tensor         # (T, M) sqrt of normalised weights (0 where unseen)
    coords: CoordinateTargets | None
    lo: torch.Tensor             # (n_q,) bounds (+-inf where free)
    hi: torch.Tensor
    smoothness: float


def _normalised_weights(targets: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    seen = torch.isfinite(targets).all(-1)                                  # (T, M)
    w = torch.where(seen, weights.expand_as(seen), torch.zeros((), dtype=weights.dtype,
                                                               device=weights.device))
    total = w.sum(-1, keepdim=True)
    return torch.where(total > 0, w / total.clamp_min(1e-300), w)


def _evaluate(model, q, prob: _Problem, rows: torch.Tensor | None = None):
    """Cost ``(B,)``, gradient ``(B, n_q)`` and Gauss–Newton matrix ``(B, n_q, n_q)`` at ``q``."""
    y = prob.targets if rows is None else prob.targets[rows]
    sw = prob.sqrt_w if rows is None else prob.sqrt_w[rows]

    q, x, J = _points(model, q, prob.body, prob.local, True)
    # rows ordered (component, marker): point_kinematics' Jacobian memory is (B, 3, M, n), so
    # the stacked Jacobian is a view, not a copy
    e = (torch.nan_to_num(x - y) * sw[..., None]).transpose(-1, -2).flatten(-2)   # (B, 3M)
    Jf = (J.transpose(-3, -2) * sw[..., None, :, None]).flatten(-3, -2)          # (B, 3M, n)
    H = Jf.transpose(-1, -2) @ Jf
    g = (Jf.transpose(-1, -2) @ e[..., None])[..., 0]
    cost = 0.5 * (e * e).sum(-1)
    c = prob.coords
    if c is not None and len(c.index):
        v = c.value if c.value.dim() == 1 or rows is None else c.value[rows]
        d = q[..., c.index] - v
        cost = cost + 0.5 * (c.weight * d * d).sum(-1)
        g = g.index_add(-1, c.index, c.weight * d)
        diag = torch.zeros_like(g).index_add(-1, c.index, c.weight.expand_as(d))
        H = H + torch.diag_embed(diag)
    return q, cost, g, H


def _lm(model, q: torch.Tensor, prob: _Problem, free: torch.Tensor, iterations: int,
        tolerance: float, rows: torch.Tensor | None = None):
    """Projected LM from ``q (B, n_q)`` with the coordinates ``free (n_q,)`` optimised; ``rows``
    are the frames of ``prob`` that the ``B`` guesses belong to (default: all frames).

    Frames that have converged drop out of the batch, so late iterations cost little.
    Returns (q, cost, converged, iterations run)."""
    B, n = q.shape
    frames = torch.arange(B, device=q.device) if rows is None else rows
    q, cost, g, H = _evaluate(model, q, prob, frames)
    mu = torch.full((B,), 1e-3, dtype=q.dtype, device=q.device)
    converged = torch.zeros(B, dtype=torch.bool, device=q.device)
    it = 0
    for it in range(1, iterations + 1):
        idx = torch.nonzero(~converged)[:, 0]
        qa, ga, Ha, mua = q[idx], g[idx], H[idx], mu[idx]
        at_lo = (qa <= prob.lo + 1e-12) & (ga > 0)
        at_hi = (qa >= prob.hi - 1e-12) & (ga < 0)
        m = (free & ~at_lo & ~at_hi).to(q.dtype)                           # (b, n) active set
        Hm = Ha * m[:, :, None] * m[:, None, :]
        d = torch.diagonal(Hm, dim1=-2, dim2=-1)
        A = Hm + torch.diag_embed(mua[:, None] * (d + 1e-9) + (1.0 - m) + 1e-12)
        rhs = -(ga * m)
        L, info = torch.linalg.cholesky_ex(A)
        step = torch.cholesky_solve(rhs[..., None], L)[..., 0]
        bad = info != 0
        if bool(bad.any()):
            step = torch.where(bad[:, None], torch.linalg.lstsq(A, rhs[..., None]).solution[..., 0],
                               step)
        step = step * m
        # converged where the (nearly undamped) Gauss–Newton model predicts a negligible
        # decrease: no trial evaluation needed
        predicted = -(ga * step).sum(-1) - 0.5 * (step * (Hm @ step[..., None])[..., 0]).sum(-1)
        settled = (predicted <= tolerance * (cost[idx] + 1e-12)) & (mua <= 1e-2)
        if bool(settled.any()):
            converged = converged.index_copy(0, idx, settled)
            keep = torch.nonzero(~settled)[:, 0]
            if len(keep) == 0:
                break
            idx, qa, ga, Ha, mua, step = idx[keep], qa[keep], ga[keep], Ha[keep], mua[keep], step[keep]
        trial = torch.minimum(torch.maximum(qa + step, prob.lo), prob.hi)
        qt, ct, gt, Ht = _evaluate(model, model.enforce_couplers(trial), prob, frames[idx])
        ca = cost[idx]
        ok = torch.isfinite(ct) & (ct <= ca)
        gain = (ca - ct).clamp_min(0)
        small = (gain <= tolerance * (ca + 1e-12)) | (step.abs().amax(-1) < 1e-9)
        done = (ok & small) | (~ok & (mua > 1e7))
        q = q.index_copy(0, idx, torch.where(ok[:, None], qt, qa))
        cost = cost.index_copy(0, idx, torch.where(ok, ct, ca))
        g = g.index_copy(0, idx, torch.where(ok[:, None], gt, ga))
        H = H.index_copy(0, idx, torch.where(ok[:, None, None], Ht, Ha))
        mu = mu.index_copy(0, idx, torch.where(ok, (mua / 3).clamp_min(1e-9),
                                               (mua * 4).clamp_max(1e8)))
        converged = converged.index_copy(0, idx, converged[idx] | done)
        if bool(converged.all()):
            break
    return q, cost, converged, it


# ---- temporal smoothness: all frames coupled ------------------------------------------------------------
def _second_difference(v: torch.Tensor) -> torch.Tensor:
    """``(L v)_t = sum over neighbours s of (v_t - v_s)`` for ``v (T, n)``: the gradient of
    1/2 sum_t |v_t - v_(t-1)|^2."""
    out = torch.zeros_like(v)
    d = v[1:] - v[:-1]
    out[1:] += d
    out[:-1] -= d
    return out


def _pcg(matvec, rhs: torch.Tensor, precond, iterations: int = 60, tol: float = 1e-12):
    """Preconditioned conjugate gradients on ``(T, n)`` vectors (one global system)."""
    x = torch.zeros_like(rhs)
    r = rhs.clone()
    z = precond(r)
    p = z.clone()
    rz = (r * z).sum()
    base = rz.abs().clamp_min(1e-300)
    for _ in range(iterations):
        Ap = matvec(p)
        alpha = rz / (p * Ap).sum().clamp_min(1e-300)
        x = x + alpha * p
        r = r - alpha * Ap
        z = precond(r)
        rz_new = (r * z).sum()
        if float(rz_new.abs() / base) < tol:
            break
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x


def _lm_smooth(model, q: torch.Tensor, prob: _Problem, free: torch.Tensor, iterations: int,
               tolerance: float):
    """Levenberg–Marquardt on the whole trial with ``1/2 lambda sum |q_t - q_(t-1)|^2``: the
    normal equations are block tridiagonal (per-frame Gauss–Newton blocks plus the smoothness
    coupling); they are solved by conjugate gradients preconditioned with the per-frame blocks'
    Cholesky factors, all frames batched. Steps are accepted on the total objective."""
    lam = prob.smoothness
    frames = torch.arange(q.shape[0], device=q.device)
    alone = _Problem(prob.targets, prob.body, prob.local, prob.sqrt_w, prob.coords, prob.lo,
                     prob.hi, 0.0)

    def total(qq, cost):
        d = qq[1:] - qq[:-1]
        return cost.sum() + 0.5 * lam * (d * d).sum()

    q, cost, g, H = _evaluate(model, q, alone, frames)
    f = total(q, cost)
    mu = 1e-3
    converged = False
    it = 0
    for it in range(1, iterations + 1):
        G = g + lam * _second_difference(q)
        at_lo = (q <= prob.lo + 1e-12) & (G > 0)
        at_hi = (q >= prob.hi - 1e-12) & (G < 0)
        m = (free & ~at_lo & ~at_hi).to(q.dtype)
        Hm = H * m[:, :, None] * m[:, None, :]
        d = torch.diagonal(Hm, dim1=-2, dim2=-1)
        block = Hm + torch.diag_embed(mu * (d + 1e-9) + 2 * lam * m + (1.0 - m) + 1e-12)
        L, _ = torch.linalg.cholesky_ex(block)

        def matvec(v, Hm=Hm, d=d, m=m):
            own = (Hm @ v[..., None])[..., 0] + (mu * (d + 1e-9) + (1.0 - m) + 1e-12) * v
            return own + lam * m * _second_difference(v * m)

        def precond(r, L=L):
            return torch.cholesky_solve(r[..., None], L)[..., 0]

        step = _pcg(matvec, -(G * m), precond) * m
        trial = model.enforce_couplers(torch.minimum(torch.maximum(q + step, prob.lo), prob.hi))
        qt, ct, gt, Ht = _evaluate(model, trial, alone, frames)
        ft = total(qt, ct)
        if bool(torch.isfinite(ft)) and float(ft) <= float(f):
            small = (float(f - ft) <= tolerance * (float(f) + 1e-12)
                     or float(step.abs().max()) < tolerance)
            q, cost, g, H, f = qt, ct, gt, Ht, ft
            mu = max(mu / 3, 1e-9)
            if small:
                converged = True
                break
        else:
            mu = mu * 4
            if mu > 1e7:
                converged = True
                break
    return q, cost, torch.full((q.shape[0],), converged, device=q.device), it


# ---- warm starts --------------------------------------------------------------------------------------
def _root_coordinates(model) -> tuple[list[int], int | None]:
    """The coordinates of the joint(s) between ground and the root body, and among them the
    rotation whose axis (at the default pose) is vertical — the heading."""
    spec = model.spec
    roots = [j for j in spec.joints if j.parent.body == "ground"]
    idx, heading = [], None
    g = np.asarray(spec.gravity, float)
    up = -g / (np.linalg.norm(g) + 1e-300) if np.linalg.norm(g) > 0 else np.array([0, 1.0, 0])
    for j in roots:
        for k, ax in enumerate(j.axes):
            if ax.coordinate is None:
                continue
            i = model.coordinate_index[ax.coordinate]
            if i not in idx:
                idx.append(i)
            if k < 3 and heading is None:
                a = j.parent.R @ np.asarray(ax.axis, float)
                if abs(abs(a @ up) - 1.0) < 1e-6:
                    heading = i
    return idx, heading


def _root_translations(model) -> list[int]:
    """The coordinates that translate the root body (the ground joints' translation axes)."""
    return sorted({model.coordinate_index[ax.coordinate] for j in model.spec.joints
                   if j.parent.body == "ground" for ax in j.axes[3:] if ax.coordinate is not None})


def _angles(model) -> torch.Tensor:
    """``(n_q,)`` True for coordinates that drive a rotation axis of their joint directly."""
    out = torch.zeros(model.n_q, dtype=torch.bool, device=model.device)
    for j in model.spec.joints:
        for ax in j.axes[:3]:
            if ax.coordinate is not None:
                out[model.coordinate_index[ax.coordinate]] = True
    return out & ~model.dependent


def _free_mask(model, fixed: list[int]) -> torch.Tensor:
    free = ~(model.locked | model.dependent)
    if fixed:
        free = free.clone()
        free[fixed] = False
    return free


def _local_outliers(cost: torch.Tensor, factor: float = 2.0) -> torch.Tensor:
    """Frames whose cost exceeds ``factor`` times the smaller of their neighbours'."""
    T = cost.shape[0]
    if T < 3:
        return torch.zeros(T, dtype=torch.bool, device=cost.device)
    prev = torch.cat([cost[1:2], cost[:-1]])
    nxt = torch.cat([cost[1:], cost[-2:-1]])
    ref = torch.minimum(prev, nxt)
    return cost > factor * ref + 1e-10


def solve_ik(model, targets: torch.Tensor, body: torch.Tensor, local: torch.Tensor,
             weights: torch.Tensor | None = None, *, coordinates: CoordinateTargets | None = None,
             q0: torch.Tensor | None = None, fixed: list[str] | tuple[str, ...] = (),
             bounds: str = "clamped", smoothness: float = 0.0, max_iterations: int = 40,
             tolerance: float = 1e-5, warm_start: bool = True, repair_sweeps: int = 6
             ) -> IKResult:
    """Fit model coordinates to point targets in every frame (see the module docstring).

    Args:
        model: a :class:`torchmsk.Model`.
        targets: ``(T, M, 3)`` target positions in ground (m); NaN where a marker is unseen.
        body, local: the model points: body indices ``(M,)`` and body-frame locations ``(M, 3)``
            (:func:`model_marker_points` for the model's markers).
        weights: ``(M,)`` marker weights (OpenSim ``IKMarkerTask`` weights); default all 1.
        coordinates: coordinate tasks (:class:`CoordinateTargets`).
        q0: initial coordinates ``(n_q,)`` or ``(T, n_q)``; default the model's default pose. Locked
            and ``fixed`` coordinates keep these values. With ``warm_start`` the first frame's
            guess seeds every frame; pass ``warm_start=False`` to start each frame from its own
            row of a ``(T, n_q)`` guess (e.g. a previous solution).
        fixed: names of further coordinates to hold at ``q0``.
        bounds: ``"clamped"`` (OpenSim: only coordinates marked clamped keep to their range),
            ``"all"`` (every coordinate's range but the root joint's, unless clamped) or
            ``"none"``.
        smoothness: weight ``lambda`` of ``1/2 lambda |q_t - q_{t-1}|^2`` (objective units per
            rad^2; 0 = independent frames, as OpenSim).
        max_iterations: LM iterations of the main batched solve.
        tolerance: relative decrease of the objective under which a frame has converged (the
            last step's, or the one the Gauss–Newton model predicts for the next; also steps
            below 1e-9 rad or m). The default 1e-5 moves the subject01 walk's coordinates by at
            most 0.06° from a 1e-10 solve and fits its markers at least as well as OpenSim 4.6.
        warm_start: first-frame multi-start and coarse-to-fine start (module docstring); False starts
            every frame from ``q0`` directly.
        repair_sweeps: how many times frames that stand out are re-solved from a neighbour.
    Returns:
        :class:`IKResult`.
    """
    model.check_q(model.default_q, "model.default_q")
    if targets.dim() != 3 or targets.shape[-1] != 3:
        raise MotionError(f"targets must be (T, M, 3), got {tuple(targets.shape)}")
    T, M, _ = targets.shape
    dtype, device = model.dtype, model.device
    targets = targets.to(dtype=dtype, device=device)
    if weights is None:
        weights = torch.ones(M, dtype=dtype, device=device)
    weights = torch.as_tensor(weights, dtype=dtype, device=device)
    if weights.shape != (M,):
        raise MotionError(f"weights must have shape ({M},), got {tuple(weights.shape)}")
    if bool((weights < 0).any()):
        raise ConfigError("marker weights must be >= 0")
    if bounds == "clamped":
        use = model.clamped
    elif bounds == "all":
        # the root's six coordinates place the body in the lab: their "ranges" are no anatomy
        use = torch.ones_like(model.clamped)
        use[_root_coordinates(model)[0]] = False
        use = use | model.clamped
    elif bounds == "none":
        use = torch.zeros_like(model.clamped)
    else:
        raise ConfigError(f"bounds must be 'clamped', 'all' or 'none', got {bounds!r}")
    inf = torch.full_like(model.range_lo, math.inf)
    lo = torch.where(use, model.range_lo, -inf)
    hi = torch.where(use, model.range_hi, inf)
    unknown = [n for n in fixed if n not in model.coordinate_index]
    if unknown:
        raise ModelError(f"fixed coordinates {unknown} are not coordinates of {model.spec.name!r}")
    free = _free_mask(model, [model.coordinate_index[n] for n in fixed])
    if coordinates is not None:
        coordinates = CoordinateTargets(coordinates.index.to(device),
                                        coordinates.value.to(dtype=dtype, device=device),
                                        coordinates.weight.to(dtype=dtype, device=device))
    prob = _Problem(targets, body.to(device), local.to(dtype=dtype, device=device),
                    _normalised_weights(targets, weights).sqrt(), coordinates, lo, hi,
                    float(smoothness))
    if q0 is None:
        q0 = model.default_pose()
    q0 = torch.as_tensor(q0, dtype=dtype, device=device)
    q = model.enforce_couplers(q0.expand(T, model.n_q).clone())
    q = torch.minimum(torch.maximum(q, lo), hi)
    iterations = 0
    # frames alone first (warm start, batched solve, repairs), then the smoothness coupling
    alone = _Problem(prob.targets, prob.body, prob.local, prob.sqrt_w, prob.coords, lo, hi, 0.0)
    if warm_start and T > 0:
        q, iterations = _warm_start(model, q, alone, free, iterations=max_iterations,
                                    tolerance=tolerance)
    q, cost, converged, it = _lm(model, q, alone, free, max_iterations, tolerance)
    iterations += it
    for _ in range(repair_sweeps if warm_start else 0):
        q, cost, converged, changed, it = _repair(model, q, cost, converged, alone, free,
                                                  max_iterations, tolerance)
        iterations += it
        if not changed:
            break
    if prob.smoothness > 0 and T > 1:
        q, cost, converged, it = _lm_smooth(model, q, prob, free, max_iterations, tolerance)
        iterations += it
    with torch.no_grad():
        err = marker_errors(model, q, targets, prob.body, prob.local)
    used = (weights > 0)[None, :] & torch.isfinite(err)
    e2 = torch.where(used, err * err, torch.zeros_like(err))
    n_used = used.sum(-1).clamp_min(1)
    rms = (e2.sum(-1) / n_used).sqrt()
    mx = e2.amax(-1).sqrt()
    err = torch.where(used, err, torch.full_like(err, math.nan))
    return IKResult(q, err, rms, mx, cost, converged, iterations)


def _first_frame(prob: _Problem) -> int:
    seen = (prob.sqrt_w > 0).sum(-1)
    return int(torch.argmax(seen).item()) if int(seen[0]) < int(seen.max()) else 0


def _starts(q: torch.Tensor, prob: _Problem, free: torch.Tensor, heading: int | None,
            n_random: int, root: list[int]) -> torch.Tensor:
    """Initial guesses for the first frame: four headings of the root, then random poses (free
    joint coordinates uniform in their bounds, or +-45 deg around ``q`` where unbounded; the root
    keeps ``q`` but for its heading), seeded so that a run is reproducible."""
    n = q.shape[-1]
    turns = torch.tensor([0.0, 0.5, 1.0, 1.5], dtype=q.dtype, device=q.device) * math.pi
    starts = q.expand(4 + n_random, n).clone()
    gen = torch.Generator().manual_seed(0)
    u = torch.rand(n_random, n, generator=gen, dtype=q.dtype).to(q.device)
    lo = torch.where(torch.isfinite(prob.lo), prob.lo, q - math.pi / 4)
    hi = torch.where(torch.isfinite(prob.hi), prob.hi, q + math.pi / 4)
    rand = lo + u * (hi - lo)
    pick = free.clone()
    pick[root] = False
    starts[4:] = torch.where(pick, rand, starts[4:])
    if heading is not None and bool(free[heading]):
        starts[:4, heading] = starts[:4, heading] + turns
        starts[4:, heading] = q[heading] + turns.repeat(n_random // 4 + 1)[:n_random]
    return torch.minimum(torch.maximum(starts, prob.lo), prob.hi)


def _interpolate_frames(q: torch.Tensor, rows: torch.Tensor, T: int) -> torch.Tensor:
    """Coordinates ``q (R, n)`` known at increasing frame indices ``rows (R,)`` (first 0, last
    ``T - 1``), interpolated to every frame by cubic Hermite segments with finite-difference
    slopes (Catmull–Rom on the non-uniform rows; linear with two rows): ``(T, n)``."""
    t = torch.arange(T, device=q.device).to(q.dtype)
    r = rows.to(q.dtype)
    hi = torch.searchsorted(rows, torch.arange(T, device=q.device)).clamp(1, len(rows) - 1)
    lo = hi - 1
    h = (r[hi] - r[lo])[:, None]
    u = (t[:, None] - r[lo][:, None]) / h
    if len(rows) < 3:
        return q[lo] + u * (q[hi] - q[lo])
    slope = torch.empty_like(q)                                             # dq / d(frame)
    slope[1:-1] = (q[2:] - q[:-2]) / (r[2:] - r[:-2])[:, None]
    slope[0] = (q[1] - q[0]) / (r[1] - r[0])
    slope[-1] = (q[-1] - q[-2]) / (r[-1] - r[-2])
    u2, u3 = u * u, u * u * u
    return ((2 * u3 - 3 * u2 + 1) * q[lo] + (u3 - 2 * u2 + u) * h * slope[lo]
            + (-2 * u3 + 3 * u2) * q[hi] + (u3 - u2) * h * slope[hi])


def _warm_start(model, q: torch.Tensor, prob: _Problem, free: torch.Tensor, n_random: int = 12,
                stride: int = 8, iterations: int = 40, tolerance: float = 1e-8):
    root, heading = _root_coordinates(model)
    # the root's translation: one Gauss–Newton step puts it in place (markers move linearly with it)
    shift = torch.zeros_like(free)
    shift[_root_translations(model)] = True
    shift &= free
    t0 = _first_frame(prob)
    starts = _starts(q[t0], prob, free, heading, n_random, root)
    rows = torch.full((len(starts),), t0, dtype=torch.long, device=q.device)
    starts, _, _, i1 = _lm(model, starts, prob, shift, 1, 1e-6, rows)
    starts, cost, _, i2 = _lm(model, starts, prob, free, 8, 1e-6, rows)
    best = starts[int(torch.argmin(cost))].clone()
    # a start may land whole turns away: take the angle equivalent nearest the initial guess
    turn = _angles(model) & free
    d = best - q[t0]
    wrapped = q[t0] + torch.atan2(torch.sin(d), torch.cos(d))
    inside = (wrapped >= prob.lo) & (wrapped <= prob.hi)
    best = torch.where(turn & inside, wrapped, best)
    # coordinates no marker or task observes keep their initial value (random starts moved them)
    rows1 = torch.tensor([t0], device=q.device)
    _, _, _, H = _evaluate(model, best[None], prob, rows1)
    blind = torch.diagonal(H[0]) <= 1e-14
    best = torch.where(blind, q[t0], best)
    # every stride-th frame (and the last) from that solution: the root's translation first (one
    # Gauss–Newton step: the markers move linearly with it), then all coordinates; the other
    # frames start from these solutions interpolated
    T = q.shape[0]
    rows = torch.unique(torch.cat([torch.arange(0, T, stride, device=q.device),
                                   torch.tensor([T - 1], device=q.device)]))
    qc = best.expand(len(rows), -1).clone()
    qc, _, _, i3 = _lm(model, qc, prob, shift, 1, 1e-6, rows)
    qc, _, _, i4 = _lm(model, qc, prob, free, iterations, max(tolerance, 1e-4), rows)
    q = _interpolate_frames(qc, rows, T) if T > 1 else qc
    q = model.enforce_couplers(torch.minimum(torch.maximum(q, prob.lo), prob.hi))
    return q, i1 + i2 + i3 + i4


def _suspects(cost: torch.Tensor, window: int = 31, factor: float = 4.0) -> torch.Tensor:
    """Frames whose cost stands out: above ``factor`` times the running median of ``window``
    frames, or above twice the smaller of their two neighbours' (a local minimum left behind)."""
    T = cost.shape[0]
    half = min(window // 2, max(T - 1, 0))
    padded = torch.cat([cost[:1].expand(half), cost, cost[-1:].expand(half)])
    med = padded.unfold(0, 2 * half + 1, 1).median(-1).values if half > 0 else cost
    return (cost > factor * med + 1e-10) | _local_outliers(cost)


def _repair(model, q, cost, converged, prob, free, iterations, tolerance):
    """Re-solve the frames that stand out (:func:`_suspects`) from the nearest trusted frame's
    solution, on either side; keep what is better. Each sweep grows the trusted region."""
    bad = _suspects(cost)
    if not bool(bad.any()) or bool(bad.all()):
        return q, cost, converged, False, 0
    rows = torch.nonzero(bad)[:, 0]
    good = torch.nonzero(~bad)[:, 0]
    pos = torch.searchsorted(good, rows).clamp(1, len(good)) - 1
    left = good[pos]
    right = good[(pos + 1).clamp_max(len(good) - 1)]
    changed, its = False, 0
    for src in (left, right):
        qn, cn, conv, it = _lm(model, q[src].clone(), prob, free, iterations, tolerance, rows)
        its += it
        better = cn < cost[rows] * (1 - 1e-9)
        if bool(better.any()):
            changed = True
            r = rows[better]
            q = q.index_copy(0, r, qn[better])
            cost = cost.index_copy(0, r, cn[better])
            converged = converged.index_copy(0, r, conv[better])
    return q, cost, converged, changed, its


# ---- a trial: captured markers + OpenSim tasks ------------------------------------------------------
def run_ik(model, data, marker_weights: dict[str, float] | None = None, coordinate_tasks=(), *,
           coordinate_data=None, time_range: tuple[float, float] | None = None,
           missing_markers: str = "error", **options) -> IKResult:
    """IK of a marker trial with OpenSim's task semantics.

    Args:
        model: a :class:`torchmsk.Model` with the markers the tasks name.
        data: :class:`torchmsk.io.trc.MarkerData` (metres, Y up).
        marker_weights: applied ``IKMarkerTask`` weights by marker name (an
            :class:`~torchmsk.io.ik_setup.IKSetup`'s ``marker_weights``); default: every marker
            the model and the data share, weight 1. Markers with a task but absent from the data
            are skipped (OpenSim does the same).
        coordinate_tasks: :class:`~torchmsk.io.ik_setup.CoordinateTask` list.
        coordinate_data: a :class:`torchmsk.Motion` for ``from_file`` tasks (interpolated to the
            marker times).
        time_range: (start, end) s; frames nearest to them, as OpenSim's tool.
        missing_markers: ``"error"`` when a weighted marker is missing from the model, or
            ``"ignore"``.
        options: passed to :func:`solve_ik`.
    Returns:
        :class:`IKResult` with ``time`` and ``marker_names`` set.
    """
    import warnings
    if time_range is not None:
        lo = max(time_range[0], float(data.time[0]))
        hi = min(time_range[1], float(data.time[-1]))
        data = data.window(lo, hi)
    if marker_weights is None:
        marker_weights = {n: 1.0 for n in data.names if n in model.marker_names}
        if not marker_weights:
            raise ModelError(f"model {model.spec.name!r} and {data.file} share no marker names")
    weighted = {n: w for n, w in marker_weights.items() if w > 0}
    lacking = [n for n in weighted if n not in model.marker_names]
    if lacking:
        if missing_markers == "error":
            raise ModelError(f"IK marker tasks {lacking} name markers that model "
                             f"{model.spec.name!r} ({model.spec.file}) lacks; remove their tasks, "
                             f"set <apply>false</apply>, or pass missing_markers='ignore'")
        warnings.warn(f"ignoring IK tasks for markers the model lacks: {lacking}", stacklevel=2)
    absent = [n for n in weighted if n in model.marker_names and n not in data.names]
    if absent:
        warnings.warn(f"{data.file}: no data for IK markers {absent}; they are skipped, as in "
                      f"OpenSim", stacklevel=2)
    names = [n for n in weighted if n in model.marker_names and n in data.names]
    if not names:
        raise MotionError(f"{data.file}: none of the weighted IK markers is in both the model and "
                          f"the data")
    dtype, device = model.dtype, model.device
    body, local = model_marker_points(model, names)
    targets = torch.as_tensor(data.select(names).xyz, dtype=dtype, device=device)
    weights = torch.tensor([weighted[n] for n in names], dtype=dtype, device=device)
    coords = coordinate_targets(model, coordinate_tasks, data.time, coordinate_data)
    result = solve_ik(model, targets, body, local, weights, coordinates=coords, **options)
    result.time = np.asarray(data.time, float)
    result.marker_names = names
    return result


def coordinate_targets(model, tasks, time: np.ndarray, coordinate_data=None
                       ) -> CoordinateTargets | None:
    """:class:`CoordinateTargets` of OpenSim ``IKCoordinateTask``s at the frame ``time``s.

    Tasks on locked coordinates are dropped (OpenSim locks the coordinate instead). ``from_file``
    values are interpolated linearly in the coordinate motion (OpenSim fits GCV splines)."""
    tasks = [t for t in tasks if t.weight > 0]
    unknown = [t.name for t in tasks if t.name not in model.coordinate_index]
    if unknown:
        raise ModelError(f"IK coordinate tasks {unknown} are not coordinates of model "
                         f"{model.spec.name!r}")
    spec = {c.name: c for c in model.spec.coordinates}
    tasks = [t for t in tasks if not spec[t.name].locked]
    if not tasks:
        return None
    values = np.zeros((len(time), len(tasks)))
    file_q = None
    for k, t in enumerate(tasks):
        if t.value_type == "default_value":
            values[:, k] = spec[t.name].default_value
        elif t.value_type == "manual_value":
            values[:, k] = t.value
        else:
            if coordinate_data is None:
                raise ConfigError(f"IK coordinate task {t.name!r} takes its value from_file but no "
                                  f"coordinate file was given")
            if file_q is None:
                file_q = coordinate_data.to_model(model, missing="default", unknown="ignore")
                file_q = file_q.detach().cpu().numpy()
            values[:, k] = np.interp(time, coordinate_data.time, file_q[:, model.coordinate_index[t.name]])
    dtype, device = model.dtype, model.device
    return CoordinateTargets(
        torch.tensor([model.coordinate_index[t.name] for t in tasks], dtype=torch.long, device=device),
        torch.as_tensor(values, dtype=dtype, device=device),
        torch.tensor([t.weight for t in tasks], dtype=dtype, device=device))


# ---- BVH: virtual markers at joint centres --------------------------------------------------------------
def bvh_targets(model, bvh, bvh_map) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                               torch.Tensor, list[str], float]:
    """Virtual-marker targets of a BVH motion for :func:`solve_ik`.

    The mapped BVH points (:class:`torchmsk.io.bvh.BVHMap`) are computed by BVH forward
    kinematics, converted to metres — ``bvh_map.units`` or, with ``"auto"``, the unit that makes
    the map's ``segments`` closest to the model's lengths between the mapped points at the default
    pose (:func:`torchmsk.io.bvh.bvh_unit_scale`) — and turned Y up.

    Returns:
        targets ``(T, M, 3)``, body ``(M,)``, local ``(M, 3)``, weights ``(M,)``, the point names,
        and the metres per BVH unit used.
    Raises:
        ModelError naming mapped bodies the model lacks; MotionError for joints the BVH lacks or
        units that fit no candidate.
    """
    from ..io.bvh import bvh_global, bvh_points, bvh_unit_scale
    from ..io.trc import to_y_up
    lacking = sorted({e.body for e in bvh_map.entries if e.body not in model.body_index})
    if lacking:
        raise ModelError(f"{bvh_map.file}: bodies {lacking} are not in model {model.spec.name!r} "
                         f"(bodies: {model.body_names}); use the map written for this model")
    dtype, device = model.dtype, model.device
    body = torch.tensor([model.body_index[e.body] for e in bvh_map.entries], dtype=torch.long,
                        device=device)
    local = torch.tensor([e.location for e in bvh_map.entries], dtype=dtype, device=device)
    if bvh_map.units == "auto":
        if not bvh_map.segments:
            raise ConfigError(f"{bvh_map.file}: units: auto needs 'segments' to compare")
        where = {e.joint: k for k, e in enumerate(bvh_map.entries)}
        missing = [j for s in bvh_map.segments for j in s if j not in where]
        if missing:
            raise ConfigError(f"{bvh_map.file}: segments name {missing}, which have no marker entry")
        with torch.no_grad():
            kin = model.kinematics(model.default_pose())
            x = model.points_in_ground(kin.R, kin.p, body, local).cpu().numpy()
        lengths = [float(np.linalg.norm(x[where[a]] - x[where[b]])) for a, b in bvh_map.segments]
        _, scale = bvh_unit_scale(bvh, bvh_map.segments, lengths)
    else:
        scale = float(bvh_map.units)
    R, p = bvh_global(bvh)
    pts = bvh_points(bvh, [(e.joint, e.offset) for e in bvh_map.entries], R, p) * scale
    pts = to_y_up(pts, bvh_map.up)
    weights = torch.tensor([e.weight for e in bvh_map.entries], dtype=dtype, device=device)
    return (torch.as_tensor(pts, dtype=dtype, device=device), body, local, weights,
            [e.joint for e in bvh_map.entries], scale)


def bvh_scale_factors(model, bvh, bvh_map) -> tuple[dict[str, tuple[float, float, float]], float]:
    """Scale factors that give ``model`` the BVH skeleton's segment lengths (the map's ``scale``).

    For each ``body: [joint_a, joint_b]`` of ``bvh_map.scale``: the BVH distance between the two
    joints' mapped points (metres, the median over frames) over the model's distance between
    their model points at the default pose, applied uniformly to the body (x, y, z). The idea
    of OpenSim's ScaleTool measurements, with BVH joint centres for the marker pairs.

    Returns:
        (``{body: (s, s, s)}``, metres per BVH unit).
    Raises:
        ModelError for a body the model lacks; MotionError where a distance is zero or unseen.
    """
    if not bvh_map.scale:
        raise ConfigError(f"{bvh_map.file}: the map has no 'scale:' section (body: [joint, joint])")
    lacking = sorted(b for b in bvh_map.scale if b not in model.body_index)
    if lacking:
        raise ModelError(f"{bvh_map.file}: scale names bodies {lacking} that model "
                         f"{model.spec.name!r} lacks")
    targets, body, local, _, names, unit = bvh_targets(model, bvh, bvh_map)
    first = {}
    for k, (n, e) in enumerate(zip(names, bvh_map.entries)):   # the joint centre itself if mapped
        if n not in first or (e.offset is None and bvh_map.entries[first[n]].offset is not None):
            first[n] = k
    with torch.no_grad():
        kin = model.kinematics(model.default_pose())
        x0 = model.points_in_ground(kin.R, kin.p, body, local)
    factors = {}
    for b, (ja, jb) in bvh_map.scale.items():
        a, c = first[ja], first[jb]
        d_bvh = (targets[:, a] - targets[:, c]).norm(dim=-1)
        d_bvh = float(d_bvh[torch.isfinite(d_bvh)].median()) if bool(torch.isfinite(d_bvh).any()) else math.nan
        d_model = float((x0[a] - x0[c]).norm())
        if not (d_bvh > 0 and d_model > 0):
            raise MotionError(f"{bvh_map.file}: scale.{b}: the distance {ja}-{jb} is {d_bvh:.4g} m in "
                              f"the BVH and {d_model:.4g} m on the model; both must be positive")
        f = d_bvh / d_model
        factors[b] = (f, f, f)
    return factors, unit


def scale_to_bvh(model, bvh, bvh_map):
    """``model`` scaled to the BVH skeleton (:func:`bvh_scale_factors`,
    :func:`torchmsk.optim.scale.scale_model`: muscle fibre and tendon slack lengths follow), and
    the map for it (model points scaled with their bodies, units fixed).

    Returns:
        (scaled model, scaled :class:`~torchmsk.io.bvh.BVHMap`, ``{body: (s, s, s)}``).
    """
    from .scale import scale_model
    factors, unit = bvh_scale_factors(model, bvh, bvh_map)
    return scale_model(model, factors), bvh_map.scaled(factors, unit), factors


def bvh_coordinate_targets(model, bvh_map) -> CoordinateTargets | None:
    """The map's ``coordinates:`` section as IK coordinate tasks (values in degrees for
    rotational coordinates, metres otherwise; weights per rad² or m²), through
    :func:`coordinate_targets` (unknown names are an error, locked coordinates dropped)."""
    from ..io.ik_setup import CoordinateTask
    kinds = {c.name: c.motion_type for c in model.spec.coordinates}
    tasks = [CoordinateTask(n, w, "manual_value", math.radians(v) if kinds.get(n) == "rotational" else v)
             for n, (v, w) in bvh_map.coordinates.items()]
    t = coordinate_targets(model, tasks, np.zeros(1))        # constant values: one row, kept (K,)
    return None if t is None else CoordinateTargets(t.index, t.value[0], t.weight)


def run_bvh_ik(model, bvh, bvh_map, **options) -> IKResult:
    """IK of a BVH motion through a virtual-marker map (:func:`bvh_targets`), with the map's
    coordinate tasks (:func:`bvh_coordinate_targets`) unless ``coordinates`` is given;
    ``options`` go to :func:`solve_ik` (``bounds="all"`` by default: a BVH skeleton has no joint
    limits of its own, so the model's ranges keep the fit anatomical)."""
    targets, body, local, weights, names, _ = bvh_targets(model, bvh, bvh_map)
    options.setdefault("bounds", "all")
    if "coordinates" not in options:
        options["coordinates"] = bvh_coordinate_targets(model, bvh_map)
    result = solve_ik(model, targets, body, local, weights, **options)
    result.time = bvh.time
    result.marker_names = names
    return result


def model_to_bvh(model, q: torch.Tensor, frame_time: float, *, order: str = "ZXY",
                 unit: float = 0.01, axis_points: float = 0.5):
    """A BVH of a model motion ``q (T, n_q)``, and the map that brings it back onto the model.

    Every body is a BVH joint (named as the body) whose frame is the body frame: its offset is the
    body origin in the parent body at the default pose, its channels the Euler angles (``order``)
    of its orientation relative to the parent; the root also carries its position. Lengths are
    written in BVH units of ``unit`` metres (0.01: cm). Joints whose translations move with a
    coordinate (gait2392's knee) are represented at their default-pose offset, as BVH cannot
    do otherwise.

    The returned :class:`torchmsk.io.bvh.BVHMap` ties each BVH joint centre to its body origin
    (weight 0.1: the default-pose offsets are off where joint translations move) and three points
    ``axis_points`` m along the body axes to the same points on the model (weight 1, so that every
    body's orientation is observed); units auto (segments: each body to its parent).

    Returns:
        (BVH, BVHMap)
    """
    from ..io.bvh import BVHMap, BVHMapEntry, bvh_from_global
    names = model.body_names[1:]
    parent_of = {model.spec.joints[j].child.body: model.spec.joints[j].parent.body
                 for j in range(len(model.spec.joints))}
    order_bodies, seen = [], {"ground"}
    while len(order_bodies) < len(names):         # parents before children
        for b in names:
            if b not in seen and parent_of[b] in seen:
                order_bodies.append(b)
                seen.add(b)
    idx = [model.body_index[b] for b in order_bodies]
    parents = [-1 if parent_of[b] == "ground" else order_bodies.index(parent_of[b])
               for b in order_bodies]
    if sum(p < 0 for p in parents) != 1:
        raise ModelError(f"model {model.spec.name!r}: a BVH needs exactly one body on ground")
    with torch.no_grad():
        R0, p0 = model.body_poses(model.default_pose())
        R, p = model.body_poses(q)
    R0, p0 = R0.cpu().numpy(), p0.cpu().numpy()
    R, p = R.cpu().numpy(), p.cpu().numpy()
    offsets = np.zeros((len(idx), 3))
    for k, (b, par) in enumerate(zip(idx, parents)):
        if par >= 0:
            pb = idx[par]
            offsets[k] = R0[pb].T @ (p0[b] - p0[pb]) / unit
    root = parents.index(-1)
    bvh = bvh_from_global(order_bodies, parents, offsets, R[:, idx], p[:, idx[root]] / unit,
                          frame_time, order=order)
    entries = []
    for b in order_bodies:
        entries.append(BVHMapEntry(b, b, (0.0, 0.0, 0.0), 0.1))
        for a in range(3):
            loc = [0.0, 0.0, 0.0]
            loc[a] = axis_points
            entries.append(BVHMapEntry(b, b, tuple(loc), 1.0, tuple(v / unit for v in loc)))
    segments = [(b, order_bodies[par]) for b, par in zip(order_bodies, parents)
                if par >= 0 and np.linalg.norm(offsets[order_bodies.index(b)]) * unit > 0.05]
    return bvh, BVHMap(entries, "auto", "y", segments, skeleton=f"{model.spec.name} bodies",
                       root=order_bodies[root], model=model.spec.name)
