"""Initial guesses and restarts for :func:`~torchmsk.optim.ik.solve_ik` (see the package docstring)."""
from __future__ import annotations

import math

import numpy as np
import torch
from .core import _Problem, _evaluate, _lm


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


