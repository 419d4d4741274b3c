"""The solver :func:`solve_ik`: all frames of a trial at once (see the package docstring)."""
from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from ...errors import ConfigError, ModelError, MotionError
from . import determinacy
from .core import (CoordinateTargets, IKResult, _evaluate, _lm, _lm_smooth, _normalised_weights,
                   _Problem, marker_errors)
from .starts import (_free_mask, _global_restart, _observes, _repair, _root_coordinates, _suspects,
                     _warm_start, interpolate_frames)

UNDETERMINED = ("skip", "interpolate", "error")
# fewer frames than this: no running median to tell a local minimum by
SHORT_TRIAL = 8


def solve_ik(model, targets: torch.Tensor, body: torch.Tensor, local: torch.Tensor,
             weights: torch.Tensor | None = None, *, coordinates: CoordinateTargets | None = None,
             q0: torch.Tensor | None = None, fixed: list[str] | tuple[str, ...] = (),
             bounds: str = "clamped", smoothness: float = 0.0, max_iterations: int = 40,
             tolerance: float = 1e-5, warm_start: bool = True, repair_sweeps: int = 6,
             undetermined: str = "skip", max_gap: int = 10, global_starts: int = 8,
             marker_names: list[str] | None = None, time: np.ndarray | None = None) -> IKResult:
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
            rad^2; 0 = independent frames, as OpenSim). Frames left out as undetermined do not
            take part: the frames on either side of a gap are tied as neighbours.
        max_iterations: LM iterations of the main batched solve.
        tolerance: relative decrease of the objective under which a frame has converged (the
            last step's, or the one the Gauss–Newton model predicts for the next; also steps
            below 1e-9 rad or m). The default 1e-5 moves the subject01 walk's coordinates by at
            most 0.06° from a 1e-10 solve and fits its markers at least as well as OpenSim 4.6.
        warm_start: first-frame multi-start and coarse-to-fine start (module docstring); False starts
            every frame from ``q0`` directly.
        repair_sweeps: how many times frames that stand out are re-solved from a neighbour.
        undetermined: frames whose visible markers do not determine the pose
            (:mod:`~torchmsk.optim.ik.determinacy`): ``"skip"`` (default: ``q`` NaN there, status
            ``undetermined`` — nothing invented, and the rest of the trial still comes back),
            ``"interpolate"`` (gaps of at most ``max_gap`` frames with solved frames on both
            sides filled by cubic Hermite interpolation, status ``interpolated``; longer ones
            skipped) or ``"error"`` (refuse: a :class:`~torchmsk.errors.MotionError` naming them).
        max_gap: the longest gap (frames) ``"interpolate"`` fills.
        global_starts: random starts per body of the coarse global solve that frames standing out
            from the trial (or not converged) get after the neighbour repairs — every frame of a
            trial shorter than 8 frames, which has no typical error to stand out from (0: none).
        marker_names: ``(M,)`` names for the messages (default ``marker <index>``).
        time: ``(T,)`` frame times for the messages, and ``IKResult.time``.
    Returns:
        :class:`IKResult` (``status`` per frame; warnings name weighted markers never seen and
        coordinates nothing observes).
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
    if undetermined not in UNDETERMINED:
        raise ConfigError(f"undetermined must be one of {UNDETERMINED}, got {undetermined!r}")
    if int(max_gap) != max_gap or max_gap < 0 or int(global_starts) != global_starts or global_starts < 0:
        raise ConfigError(f"max_gap and global_starts must be integers >= 0, got {max_gap!r}, "
                          f"{global_starts!r}")
    names = list(marker_names) if marker_names is not None else [f"marker {m}" for m in range(M)]
    if len(names) != M:
        raise MotionError(f"marker_names has {len(names)} names for {M} targets")
    never = ((weights > 0) & ~torch.isfinite(targets).all(-1).any(0)).tolist() if T else []
    if any(never):
        warnings.warn("IK: weighted markers never seen in any frame (all NaN), which constrain "
                      f"nothing: {[n for n, v in zip(names, never) if v]}", stacklevel=2)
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
    # which coordinates each frame's visible markers observe: nothing observes some (held at q0,
    # reported), and frames where a needed one is unobserved are not solved at all
    obs = determinacy.observed(_observes(model, prob.body, prob.local, free), prob.sqrt_w,
                               prob.coords) & free
    unobserved = free & ~obs.any(0) if T else free & False
    if bool(unobserved.any()):
        warnings.warn(f"IK: no marker or coordinate task observes "
                      f"{[model.coordinate_names[i] for i in torch.nonzero(unobserved)[:, 0]]} in "
                      f"any frame; they keep their initial value", stacklevel=2)
    needed = free & ~unobserved
    blind = (needed & ~obs).any(-1)                                          # (T,)
    if bool(blind.any()):
        first = int(torch.nonzero(blind)[0, 0])
        lacking = [model.coordinate_names[i] for i in torch.nonzero(needed & ~obs[first])[:, 0]]
        _refuse(undetermined, blind, time, f"some free coordinate moves none of their visible "
                                           f"markers (frame {first}: {lacking})")
    active = torch.nonzero(~blind)[:, 0]
    cost = torch.full((T,), math.nan, dtype=dtype, device=device)
    converged = torch.zeros(T, dtype=torch.bool, device=device)
    suspect = torch.zeros(T, dtype=torch.bool, device=device)
    singular = torch.zeros(T, dtype=torch.bool, device=device)
    iterations = 0
    if len(active):
        qa, ca, conv, sus, sing, iterations = _solve_frames(
            model, q[active], _rows(prob, active), free, needed, warm_start, max_iterations,
            tolerance, repair_sweeps, global_starts)
        q[active], cost[active], converged[active] = qa, ca, conv
        suspect[active], singular[active] = sus, sing
    _refuse(undetermined, singular, time, "their Gauss–Newton matrix is singular at the solution "
                                          "(too few visible markers for the free coordinates, or "
                                          "a singular pose)")
    undet = (blind | singular).cpu().numpy()
    status = np.where(undet, "undetermined", np.where(
        suspect.cpu().numpy(), "suspect",
        np.where(converged.cpu().numpy(), "solved", "not_converged"))).astype(object)
    if prob.smoothness == 0:   # (the smoothness and coordinate-task costs depend on the values)
        held = torch.zeros_like(free)
        if prob.coords is not None:
            held[prob.coords.index] = True
        q = determinacy.nearest_equivalent(model, q, determinacy.periodic(model) & free & ~held)
    q = torch.where(torch.as_tensor(undet, device=device)[:, None], math.nan, q)
    if undetermined == "interpolate":
        q, status = _fill_gaps(model, q, status, max_gap)
    converged = converged & torch.as_tensor(status == "solved", device=device)
    with torch.no_grad():
        err = marker_errors(model, q, targets, prob.body, prob.local)
    used = (weights > 0)[None, :] & torch.isfinite(err)
    e2 = torch.where(used, err * err, torch.zeros_like(err))
    n_used = used.sum(-1)
    none = n_used == 0
    rms = torch.where(none, math.nan, (e2.sum(-1) / n_used.clamp_min(1)).sqrt())
    mx = torch.where(none, math.nan, e2.amax(-1).sqrt())
    err = torch.where(used, err, torch.full_like(err, math.nan))
    seen = ((weights > 0)[None, :] & torch.isfinite(targets).all(-1)).sum(-1)
    return IKResult(q, err, rms, mx, cost, converged, iterations, time=time, status=status,
                    seen=seen, unobserved=[model.coordinate_names[i]
                                           for i in torch.nonzero(unobserved)[:, 0].tolist()])


def _rows(prob: _Problem, rows: torch.Tensor) -> _Problem:
    """``prob`` restricted to the frames ``rows``."""
    c = prob.coords
    if c is not None and c.value.dim() == 2:
        c = CoordinateTargets(c.index, c.value[rows], c.weight)
    return _Problem(prob.targets[rows], prob.body, prob.local, prob.sqrt_w[rows], c, prob.lo,
                    prob.hi, prob.smoothness)


def _refuse(undetermined: str, frames: torch.Tensor, time, why: str) -> None:
    if undetermined == "error" and bool(frames.any()):
        idx = torch.nonzero(frames)[:, 0].cpu().numpy()
        raise MotionError(f"IK: {len(idx)} frames have too few visible markers to determine the "
                          f"pose — {why}: {determinacy.describe_frames(idx, time)}; pass "
                          f"undetermined='skip' to leave them out or 'interpolate' to fill short gaps")


def _solve_frames(model, q, prob: _Problem, free, needed, warm_start, max_iterations, tolerance,
                  repair_sweeps, global_starts):
    """The frames that can be solved: warm start, batched LM, neighbour repairs, a coarse global
    solve of those that still stand out, smoothness; then which stand out still (``suspect``) and
    which are singular at the solution. Returns (q, cost, converged, suspect, singular, its)."""
    T = q.shape[0]
    iterations = 0
    # frames alone first (warm start, batched solve, repairs), then the smoothness coupling
    alone = _Problem(prob.targets, prob.body, prob.local, prob.sqrt_w, prob.coords, prob.lo,
                     prob.hi, 0.0)
    if warm_start:
        q, iterations = _warm_start(model, q, alone, free, iterations=max_iterations,
                                    tolerance=tolerance)
    q, cost, converged, it, H = _lm(model, q, alone, free, max_iterations, tolerance,
                                    gauss_newton=True)
    q_main = q
    iterations += it
    for _ in range(repair_sweeps if warm_start else 0):
        q, cost, converged, changed, it = _repair(model, q, cost, converged, alone, free,
                                                  max_iterations, tolerance)
        iterations += it
        if not changed:
            break
    # too few frames for a typical error to compare with: every frame gets the global solve
    stands_out = _suspects(cost) if T >= SHORT_TRIAL else torch.ones_like(converged)
    tried = torch.zeros_like(converged)
    while global_starts:      # frames that stand out only once their neighbours are fixed: again
        retry = (stands_out | ~converged) & ~tried
        if not bool(retry.any()):
            break
        q, cost, converged, it = _global_restart(model, q, cost, converged, alone, free,
                                                 torch.nonzero(retry)[:, 0], global_starts,
                                                 max_iterations, min(tolerance, 1e-8))
        iterations += it
        tried |= retry
        stands_out = _suspects(cost) if T >= SHORT_TRIAL else torch.zeros_like(converged)
    if T < SHORT_TRIAL:
        stands_out = torch.zeros_like(converged)
    if prob.smoothness > 0 and T > 1:
        q, cost, converged, it = _lm_smooth(model, q, prob, free, max_iterations, tolerance)
        iterations += it
    moved = torch.nonzero((q != q_main).any(-1))[:, 0] if prob.smoothness == 0 or T == 1 \
        else torch.arange(T, device=q.device)
    if len(moved):                   # the Gauss–Newton matrices of the frames solved again
        with torch.no_grad():
            H = H.index_copy(0, moved, _evaluate(model, q[moved], alone, moved)[3])
    singular = determinacy.rank_deficient(H, needed)
    return q, cost, converged, stands_out & ~singular, singular, iterations


def _fill_gaps(model, q: torch.Tensor, status: np.ndarray, max_gap: int):
    """Undetermined gaps of at most ``max_gap`` frames with solved frames on both sides filled
    by cubic Hermite interpolation of the solved frames (status ``interpolated``)."""
    good = np.nonzero(status == "solved")[0]
    if len(good) < 2:
        return q, status
    span = interpolate_frames(q[good], torch.as_tensor(good - good[0], device=q.device),
                               int(good[-1] - good[0] + 1))
    status = status.copy()
    for a, b in determinacy.runs(status == "undetermined"):
        if b - a <= max_gap and a > good[0] and b <= good[-1]:
            q[a:b] = model.enforce_couplers(span[a - good[0]:b - good[0]])
            status[a:b] = "interpolated"
    return q, status
