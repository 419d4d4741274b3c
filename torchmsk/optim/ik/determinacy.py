"""Which frames the visible markers determine, and what becomes of the others.

A frame is *undetermined* when its visible weighted markers and coordinate tasks cannot fix every
free coordinate: before solving, when some free coordinate moves none of the frame's visible
markers (an all-NaN frame, a foot whose markers are all missing); after solving, when the
Gauss–Newton matrix ``JᵀWJ`` (plus the task weights) over the free coordinates is singular at
the solution — its smallest eigenvalue after Jacobi scaling (unit diagonal, so radians and
metres compare) below :data:`RANK_TOLERANCE` (two markers on a six-degree-of-freedom pelvis, a
single marker below a ball joint, a gimbal-locked pose). Such a minimiser is not unique: any
pose along the null space fits equally well, so the solver's answer there is an invention.
Coordinates that no marker or task observes in *any* frame (subject01's toes) are not counted:
they keep their initial value and are reported once, as OpenSim holds them.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ...model.spec import Linear

# smallest eigenvalue of the Jacobi-scaled Gauss–Newton matrix of a determined frame: round-off in
# an exactly singular one is ~1e-16; 1e-10 (a singular value 1e-5 of the largest) flags only
# poses within ~1e-5 rad of a singularity
RANK_TOLERANCE = 1e-10


def observed(moves: torch.Tensor, sqrt_w: torch.Tensor, coords) -> torch.Tensor:
    """``(T, n_q)`` True where a marker seen (weighted) in frame ``t`` moves coordinate ``k``
    (``moves (M, n_q)``, ``sqrt_w (T, M)``) or a coordinate task holds ``k``."""
    obs = ((sqrt_w > 0).to(sqrt_w.dtype) @ moves.to(sqrt_w.dtype)) > 0
    if coords is not None and len(coords.index):
        held = torch.zeros_like(obs[0])
        held[coords.index[coords.weight > 0]] = True
        obs = obs | held
    return obs


def rank_deficient(H: torch.Tensor, needed: torch.Tensor, tolerance: float = RANK_TOLERANCE
                   ) -> torch.Tensor:
    """``(T,)`` True where the Gauss–Newton matrices ``H (T, n, n)`` restricted to the ``needed
    (n,)`` coordinates are singular (:data:`RANK_TOLERANCE` after Jacobi scaling)."""
    idx = torch.nonzero(needed)[:, 0]
    if len(idx) == 0:
        return torch.zeros(H.shape[0], dtype=torch.bool, device=H.device)
    Hn = H[:, idx][:, :, idx]
    d = torch.diagonal(Hn, dim1=-2, dim2=-1)
    # a column of round-off only (a marker on the axis): Jacobi scaling would blow it up to look
    # like information; real columns (lever arms of millimetres) stand ~1e-6 of the largest
    zero = d <= 1e-20 * d.amax(-1, keepdim=True)
    s = d.clamp_min(1e-300).rsqrt()
    S = Hn * s[:, :, None] * s[:, None, :]
    # smallest eigenvalue <= tolerance exactly when S - tolerance I is not positive definite
    eye = torch.eye(len(idx), dtype=H.dtype, device=H.device)
    return zero.any(-1) | (torch.linalg.cholesky_ex(S - tolerance * eye)[1] != 0)


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The runs ``[start, end)`` of True in a ``(T,)`` bool array."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.nonzero(edges == 1)[0].tolist(), np.nonzero(edges == -1)[0].tolist()))


def describe_frames(frames: np.ndarray, time=None, limit: int = 6) -> str:
    """``"frames 40-49, 60 (t=0.667-0.817, 1 s)"``-style text for frame indices (0-based)."""
    mask = np.zeros(int(frames.max()) + 1 if len(frames) else 0, bool)
    mask[frames] = True
    parts = []
    for a, b in runs(mask)[:limit]:
        span = f"{a}" if b - a == 1 else f"{a}-{b - 1}"
        if time is not None:
            span += f" (t={time[a]:g} s)" if b - a == 1 else f" (t={time[a]:g}-{time[b - 1]:g} s)"
        parts.append(span)
    more = len(runs(mask)) - limit
    return "frames " + ", ".join(parts) + (f" and {more} more runs" if more > 0 else "")


def _slope(f) -> int:
    """The integer slope of a ``LinearFunction`` (0 for anything else)."""
    s = f.slope if isinstance(f, Linear) else 0.0
    return int(round(s)) if abs(s - round(s)) < 1e-12 else 0


def periodic(model) -> torch.Tensor:
    """``(n_q,)`` True for coordinates that enter the kinematics only as rotation angles with an
    integer slope (``LinearFunction``), in no translation and no coupler: a whole turn added to
    them is the same pose."""
    ok = {c.name: True for c in model.spec.coordinates}
    seen = set()
    for j in model.spec.joints:
        for k, ax in enumerate(j.axes):
            if ax.coordinate is not None:
                seen.add(ax.coordinate)
                ok[ax.coordinate] &= k < 3 and _slope(ax.function) != 0
    for c in model.spec.couplers:
        ok[c.dependent] = ok[c.independent] = False
    return torch.tensor([ok[n] and n in seen for n in model.coordinate_names], device=model.device)


def euler_duals(model, which: torch.Tensor) -> list[tuple[int, int, int]]:
    """Joints whose three rotations are about mutually orthogonal axes by the ``which``
    (:func:`periodic`) coordinates ``(a, b, c)`` with slope ±1: there ``R_a(α) R_b(β) R_c(γ) =
    R_a(α + π) R_b(π − β) R_c(γ + π)`` (a half turn about ``a`` then about ``c`` is one about
    ``b``), a second set of coordinates for the same pose."""
    out = []
    for j in model.spec.joints:
        rot = j.axes[:3]
        if any(ax.coordinate is None or abs(_slope(ax.function)) != 1 for ax in rot):
            continue
        idx = [model.coordinate_index[ax.coordinate] for ax in rot]
        A = np.array([np.asarray(ax.axis, float) / np.linalg.norm(ax.axis) for ax in rot])
        if len(set(idx)) == 3 and all(bool(which[i]) for i in idx) and np.allclose(A @ A.T, np.eye(3), atol=1e-9):
            out.append(tuple(idx))
    return out


def _distance(model, q: torch.Tensor) -> torch.Tensor:
    """How far ``q (..., n_q)`` lies outside the model's ranges, per coordinate."""
    lo, hi = model.range_lo.to(q), model.range_hi.to(q)
    return torch.relu(lo - q) + torch.relu(q - hi)


def _turned(model, q: torch.Tensor, which: torch.Tensor) -> torch.Tensor:
    """The ``which`` coordinates of ``q`` moved by the whole turns that bring them nearest their
    range (kept where that is no nearer)."""
    lo, hi = model.range_lo.to(q), model.range_hi.to(q)
    centre = torch.where(torch.isfinite(lo + hi), (lo + hi) / 2, model.default_q.to(q))
    turned = q + 2 * math.pi * torch.round((centre - q) / (2 * math.pi))
    better = which & (_distance(model, turned) < _distance(model, q) - 1e-12)
    return torch.where(better, turned, q)


def nearest_equivalent(model, q: torch.Tensor, which: torch.Tensor) -> torch.Tensor:
    """``q (..., n_q)`` with the ``which`` (:func:`periodic`) coordinates moved to the
    equivalent coordinates nearest the model's ranges — the same pose: whole turns, and for the
    joints of :func:`euler_duals` the dual angles where they lie nearer (in the sum over the
    three). A value in its range, or no nearer than its equivalents, is kept."""
    q = _turned(model, q, which)
    for a, b, c in euler_duals(model, which):
        idx = [a, b, c]
        sign = [_slope_of(model, i) for i in idx]
        dual = q.clone()
        dual[..., a] = q[..., a] + math.pi * sign[0]
        dual[..., b] = math.pi * sign[1] - q[..., b]
        dual[..., c] = q[..., c] + math.pi * sign[2]
        dual = _turned(model, dual, which)
        here = _distance(model, q)[..., idx].sum(-1)
        there = _distance(model, dual)[..., idx].sum(-1)
        q = torch.where((there < here - 1e-12)[..., None], dual, q)
    return q


def _slope_of(model, i: int) -> int:
    name = model.coordinate_names[i]
    return next(_slope(ax.function) for j in model.spec.joints for ax in j.axes[:3]
                if ax.coordinate == name)
