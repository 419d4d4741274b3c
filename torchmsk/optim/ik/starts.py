"""Initial guesses and restarts for :func:`~torchmsk.optim.ik.solve_ik` (see the package docstring)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .core import CoordinateTargets, _Problem, _evaluate, _lm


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
    u = torch.rand(n_random, n, generator=gen, dtype=q.dtype, device="cpu").to(q.device)   # the generator's device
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


def interpolate_frames(q: torch.Tensor, rows: torch.Tensor, T: int) -> torch.Tensor:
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
    q = interpolate_frames(qc, rows, T) if T > 1 else qc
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




# ---- a coarse global solve, body by body -------------------------------------------------------------
def _observes(model, body: torch.Tensor, local: torch.Tensor, free: torch.Tensor) -> torch.Tensor:
    """``(M, n_q)`` True where free coordinate ``k`` moves point ``m`` (a nonzero Jacobian column
    at the default pose or at a pose 0.3 rad / m away from it: a coordinate whose joint function
    is constant moves nothing)."""
    q = model.default_pose()
    out = torch.zeros(len(body), model.n_q, dtype=torch.bool, device=q.device)
    for shift in (0.0, 0.3):
        _, _, J = model.point_kinematics(q + shift, body, local)          # (M, 3, n)
        out |= J.abs().amax(-2) > 1e-12
    return out & free


@dataclass
class _Unit:
    """Bodies solved together in the coarse global solve: their markers ``(k,)`` fix the
    coordinates ``(c,)`` between them and the nearest marker-bearing ancestor (``parent``)."""
    markers: torch.Tensor
    coords: torch.Tensor
    parent: int
    depth: int = 0


def _units(model, prob: _Problem, free: torch.Tensor) -> list[_Unit]:
    """The marker-bearing bodies as a tree of :class:`_Unit` (parents first).

    A body's coordinates are those that move its markers less those that move its nearest
    marker-bearing ancestor's; bodies with the same set are one unit, as are siblings that share
    coordinates (a marker-less body between them). A unit whose markers cannot determine its
    coordinates (the Jacobian at the default pose loses rank: one marker on a ball joint) takes its
    children in."""
    used = torch.nonzero((prob.sqrt_w > 0).any(0))[:, 0]
    moves = _observes(model, prob.body[used], prob.local[used], free)       # (Mu, n)
    bodies = prob.body[used]
    sets: dict[tuple[int, ...], list[int]] = {}
    for b in torch.unique(bodies).tolist():
        rows = torch.nonzero(bodies == b)[:, 0]
        key = tuple(torch.nonzero(moves[rows].any(0))[:, 0].tolist())
        if key:
            sets.setdefault(key, []).extend(used[rows].tolist())
    keys = sorted(sets, key=len)
    parent = {}
    for k in keys:
        below = [a for a in keys if len(a) < len(k) and set(a) < set(k)]
        parent[k] = max(below, key=len) if below else None
    # units: own coordinates; siblings sharing some are merged
    groups: list[dict] = []
    for k in keys:
        own = set(k) - set(parent[k] or ())
        for g in groups:
            if g["parent"] == parent[k] and g["coords"] & own:
                g["coords"] |= own
                g["markers"] += sets[k]
                g["keys"].append(k)
                break
        else:
            groups.append({"parent": parent[k], "coords": own, "markers": list(sets[k]), "keys": [k]})
    owner = {k: i for i, g in enumerate(groups) for k in g["keys"]}
    units = [_Unit(torch.tensor(sorted(g["markers"]), device=free.device),
                   torch.tensor(sorted(g["coords"]), device=free.device),
                   -1 if g["parent"] is None else owner[g["parent"]]) for g in groups]
    for u in reversed(units):        # a body welded to its parent: its markers help the parent's
        if not len(u.coords) and u.parent >= 0:
            p = units[u.parent]
            p.markers, u.markers = torch.cat([p.markers, u.markers]), u.markers[:0]
    _, _, J = model.point_kinematics(model.default_pose(), prob.body, prob.local)
    for i, u in enumerate(units):                    # parents come first (sorted by set size)
        while len(u.coords):
            children = [c for c, v in enumerate(units) if v.parent == i and len(v.coords)]
            Ju = J[u.markers][:, :, u.coords].reshape(-1, len(u.coords))
            s = torch.linalg.svdvals(Ju)
            if len(s) >= len(u.coords) and float(s[-1]) > 1e-6 * float(s[0]) or not children:
                break
            for c in children:                       # too few markers: solve with the children
                v = units[c]
                u.markers = torch.cat([u.markers, v.markers])
                u.coords = torch.unique(torch.cat([u.coords, v.coords]))
                v.markers, v.coords = v.markers[:0], v.coords[:0]
                for w in units:
                    if w.parent == c:
                        w.parent = i
    for u in units:
        u.depth = 0 if u.parent < 0 else units[u.parent].depth + 1
    return [u for u in units if len(u.coords)]


def _sample_box(model, heading: int | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where random starts are drawn, ``lo, hi (n_q,)``: the model's ranges (whatever the IK's
    bounds), a full turn for rotations whose range is wider or missing and for the root's
    heading (a subject may face any way); ``drawn (n_q,)`` is False for other unbounded
    translations, which keep their current value (the root's are placed by a Gauss–Newton step)."""
    lo, hi = model.range_lo.clone(), model.range_hi.clone()
    angle = _angles(model)
    wide = (hi - lo > 2 * math.pi) | ~torch.isfinite(hi - lo)
    q0 = model.default_pose()
    lo = torch.where(wide & angle, q0 - math.pi, lo)
    hi = torch.where(wide & angle, q0 + math.pi, hi)
    if heading is not None:
        lo[heading], hi[heading] = q0[heading] - math.pi, q0[heading] + math.pi
    drawn = angle | ~wide
    return torch.where(drawn, lo, 0.0), torch.where(drawn, hi, 0.0), drawn


def _global_restart(model, q: torch.Tensor, cost: torch.Tensor, converged: torch.Tensor,
                    prob: _Problem, free: torch.Tensor, rows: torch.Tensor, n_starts: int,
                    iterations: int, tolerance: float):
    """A coarse global solve of the frames ``rows``, body by body down the tree of
    :func:`_units`: each unit's coordinates from ``n_starts`` random starts in the model's ranges
    (and the current solution), fitted to the unit's own markers with its ancestors held, the best
    kept per unit and frame; then all coordinates together. Frames keep what is better.

    Returns (q, cost, converged, LM iterations run)."""
    units = _units(model, prob, free)
    if not units or len(rows) == 0:
        return q, cost, converged, 0
    heading = _root_coordinates(model)[1]
    shift = torch.zeros_like(free)
    shift[_root_translations(model)] = True
    lo_s, hi_s, drawn = _sample_box(model, heading)
    gen = torch.Generator().manual_seed(0)
    R, n, K = len(rows), model.n_q, n_starts + 1
    qr = q[rows].clone()
    its = 0
    c = prob.coords
    for depth in sorted({u.depth for u in units}):
        stage = [u for u in units if u.depth == depth]
        U = len(stage)
        markers = torch.unique(torch.cat([u.markers for u in stage]))
        own = torch.stack([torch.isin(markers, u.markers) for u in stage])          # (U, Ms)
        mask = torch.zeros(U, n, dtype=torch.bool, device=q.device)
        for i, u in enumerate(stage):
            mask[i, u.coords] = True
        starts = qr.expand(U, K, R, n).clone()
        u01 = torch.rand(U, K - 1, R, n, generator=gen, dtype=q.dtype, device="cpu").to(q.device)
        draw = (mask & drawn)[:, None, None]
        starts[:, 1:] = torch.where(draw, lo_s + u01 * (hi_s - lo_s), starts[:, 1:])
        starts = torch.minimum(torch.maximum(starts, prob.lo), prob.hi).flatten(0, 2)   # (B, n)
        sw = prob.sqrt_w[rows][:, markers]                                            # (R, Ms)
        sw = (sw[None, None] * own[:, None, None]).expand(U, K, R, -1).flatten(0, 2)
        stage_free = mask[:, None, None].expand(U, K, R, n).flatten(0, 2)
        tasks = None
        if c is not None and len(c.index):
            value = c.value.expand(len(prob.targets), -1) if c.value.dim() == 1 else c.value
            in_unit = mask[:, c.index]                                                # (U, Kc)
            v = torch.where(in_unit[:, None, None], value[rows][None, None],
                            starts.view(U, K, R, n)[..., c.index])
            tasks = CoordinateTargets(c.index, v.flatten(0, 2), c.weight)
        sub = _Problem(prob.targets[rows][:, markers].repeat(U * K, 1, 1), prob.body[markers],
                       prob.local[markers], sw, tasks, prob.lo, prob.hi, 0.0)
        if bool((stage_free & shift).any()):      # the root's translation: one Gauss–Newton step
            starts, _, _, it = _lm(model, starts, sub, stage_free & shift, 1, 1e-6)
            its += it
        qs, cs, _, it = _lm(model, starts, sub, stage_free, iterations, tolerance)
        its += it
        best = cs.view(U, K, R).argmin(1)                                           # (U, R)
        units_r = torch.arange(U, device=q.device)[:, None]
        pick = qs.view(U, K, R, n)[units_r, best, torch.arange(R, device=q.device)]    # (U, R, n)
        for i in range(U):
            qr[:, mask[i]] = pick[i][:, mask[i]]
    qr = model.enforce_couplers(qr)
    qn, cn, conv, it = _lm(model, qr, prob, free, iterations, tolerance, rows)
    its += it
    better = cn < cost[rows] * (1 - 1e-9)
    r = rows[better]
    q = q.index_copy(0, r, qn[better])
    cost = cost.index_copy(0, r, cn[better])
    converged = converged.index_copy(0, r, conv[better])
    return q, cost, converged, its
