"""The solver :func:`solve_ik`: all frames of a trial at once (see the package docstring)."""
from __future__ import annotations

import math

import torch

from ...errors import ConfigError, ModelError, MotionError
from .core import CoordinateTargets, IKResult, _lm, _lm_smooth, _normalised_weights, _Problem, marker_errors
from .starts import _free_mask, _repair, _root_coordinates, _warm_start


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


