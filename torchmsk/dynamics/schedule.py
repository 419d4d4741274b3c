"""Edits of a contact schedule — phases ``(T, K)`` and footprints ``(T, K, 3)`` — for the
conversions after an effect: the timing of the feet changed where an effect calls for it.
:func:`extend_stance` (a longer double support) and :func:`limit_heel_stance` (toe support) for a
steep ascent.

:func:`shorten_stance` retimes one foot's stances (a limp: less time on a weak or painful leg, the
shorter stance on the affected side that clinical gait analysis describes — Perry & Burnfield,
*Gait Analysis: Normal and Pathological Function*). Schedules are data: an optimisation
holds them fixed, so a conversion can search over a few of them (``optim.effect_contact``).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import ConfigError

__all__ = ["extend_stance", "limit_heel_stance", "runs_of", "shorten_stance"]


def runs_of(col: list[bool], value: bool = True) -> list[tuple[int, int]]:
    """Maximal runs ``[start, end)`` of ``value`` in a schedule column (a contact phase)."""
    runs, start = [], None
    for t, c in enumerate(list(col) + [not value]):
        if c == value and start is None:
            start = t
        elif c != value and start is not None:
            runs.append((start, t))
            start = None
    return runs


def shorten_stance(phases: torch.Tensor, footprints: torch.Tensor, times, foot: torch.Tensor, side: int,
                   shortening: float, ground_velocity=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Each stance of foot ``side`` made ``shortening`` seconds shorter, half at each end, with the
    double supports kept as long as they were: the foot lands ``shortening / 2`` later, the other
    foot's lift-off after that landing waits as long; the foot leaves ``shortening / 2`` earlier,
    the other foot's landing before that lift-off comes as much earlier. So the other foot's
    stances grow by ``shortening``, cadence and step count stay, and a stride's stance-time
    asymmetry grows by ``2 · shortening`` over the stride time. Each end moves by
    ``shortening / 2`` rounded to whole frames (of the median frame spacing), the same number of
    frames for every move. Only ends inside the window move (a stance cut by the window's edge
    keeps that end).

    The other foot's added frames hold the points it had down at its (captured) lift-off or
    landing, where they were then, riding with the ground (a treadmill's belt moves them at
    ``ground_velocity`` (3,); None: at rest), as :func:`extend_stance`
    holds them.

    Args:
        phases: ``(T, K)`` bool contact; footprints: ``(T, K, 3)`` where each point must be while in
            contact; times: ``(T,)`` s; foot: ``(K,)`` 0 right / 1 left; side: the foot to shorten
            (0 right, 1 left); shortening: s (>= 0).
    Returns:
        (phases, footprints): copies (unchanged where ``shortening`` is 0).
    Raises:
        ConfigError: a negative shortening, an unknown side, or a stance of the foot not longer than
            the shortening (naming its time).
    """
    if shortening < 0:
        raise ConfigError(f"stance shortening must be >= 0 s, got {shortening}")
    if side not in (0, 1):
        raise ConfigError(f"stance side must be 0 (right) or 1 (left), got {side!r}")
    on, prints = phases.clone().bool(), footprints.clone()
    t = np.asarray(times, float)
    T = len(t)
    n = int(np.floor(0.5 * shortening / float(np.median(np.diff(t))) + 0.5)) if T > 1 else 0
    if n == 0:
        return on, prints
    v = (torch.zeros(3, dtype=footprints.dtype, device=footprints.device) if ground_velocity is None
         else torch.as_tensor(ground_velocity, dtype=footprints.dtype, device=footprints.device))
    mine, other = foot == side, foot != side
    col = phases[:, mine].any(-1).tolist()
    oth = phases[:, other].any(-1).tolist()

    def hold(src: int, frames: range) -> None:
        """The other foot's points down at frame ``src`` also down at ``frames``, riding the ground."""
        held = phases[src] & other
        for k in frames:
            on[k] |= held
            prints[k, held] = footprints[src, held] + float(t[k] - t[src]) * v

    for i, j in runs_of(col):
        if (i > 0 or j < T) and j - i <= 2 * n:
            raise ConfigError(f"the {'right' if side == 0 else 'left'} foot's stance at {t[i]:.3f}–{t[j - 1]:.3f} s "
                              f"is not longer than the stance shortening of {shortening} s")
        if i > 0:                                    # a landing inside the window: n frames later
            on[i:i + n] &= ~mine
            if oth[i]:                               # ... and the other foot's lift-off after it
                lift = next((k for k in range(i + 1, T) if oth[k - 1] and not oth[k]), None)
                if lift is not None and lift < j:
                    hold(lift - 1, range(lift, min(lift + n, T)))
        if j < T:                                    # a lift-off inside the window: n frames earlier
            on[j - n:j] &= ~mine
            if oth[j - 1]:                           # ... and the other foot's landing before it
                land = next((k for k in range(j - 1, 0, -1) if oth[k] and not oth[k - 1]), None)
                if land is not None and land > i:
                    hold(land, range(max(land - n, 0), land))
    return on, prints


def extend_stance(phases: torch.Tensor, footprints: torch.Tensor, times, foot: torch.Tensor,
                  duration: float, ground_velocity=None, points: str = "last") -> tuple[torch.Tensor, torch.Tensor]:
    """A longer double support: at each lift-off of a foot, the contact points that were the
    last on the ground (the trailing toes at push-off) stay on it ``duration`` seconds longer,
    riding with the ground (a treadmill's belt moves them at ``ground_velocity`` (3,); None: at
    rest) from where they last were. With ``points="all"`` every point's own lift-off is delayed
    so (heel and metatarsals too). Phases are data (a schedule held fixed in an optimisation).

    Args:
        phases: ``(T, K)`` bool contact; footprints: ``(T, K, 3)`` where each point must be while
            in contact; times: ``(T,)``; foot: ``(K,)`` 0 right / 1 left; duration: s (>= 0);
            points: ``"last"`` or ``"all"``.
    Returns:
        (phases, footprints) with the extensions (copies; unchanged where ``duration`` is 0).
    """
    if duration < 0:
        raise ConfigError(f"double_support_extension must be >= 0 s, got {duration}")
    if points not in ("last", "all"):
        raise ConfigError(f"extension_points must be 'last' (the foot's last points) or 'all', got {points!r}")
    on, prints = phases.clone().bool(), footprints.clone()
    t = torch.as_tensor(np.asarray(times, float), dtype=footprints.dtype, device=footprints.device)
    v = (torch.zeros(3, dtype=footprints.dtype, device=footprints.device) if ground_velocity is None
         else torch.as_tensor(ground_velocity, dtype=footprints.dtype, device=footprints.device))
    if duration == 0 or len(t) < 2:
        return on, prints
    K = phases.shape[1]
    # a lift-off of each member set (a foot, or with "all" each point alone) holds the points
    # of the set that were down just before it
    members = ([torch.arange(K, device=phases.device) == k for k in range(K)] if points == "all"
               else [foot == f for f in (0, 1)])
    for member in members:
        col = phases[:, member].any(-1).tolist()
        for i in range(1, len(col)):
            if not (col[i - 1] and not col[i]):
                continue
            held = phases[i - 1] & member                                            # (K,)
            j = i
            while j < len(col) and not col[j] and float(t[j] - t[i - 1]) <= duration + 1e-9:
                on[j] |= held
                prints[j, held] = footprints[i - 1, held] + (t[j] - t[i - 1]) * v
                j += 1
    return on, prints


def limit_heel_stance(phases: torch.Tensor, names: list[str], foot: torch.Tensor,
                      fraction: float) -> torch.Tensor:
    """Toe support: the heel points (names starting with ``heel``) leave the ground once
    ``fraction`` of each stance of their foot (a run of frames with any of its points down) has
    passed — 0 walks on the forefoot, 1 keeps the schedule. Returns ``(T, K)`` bool (a copy)."""
    if not 0.0 <= fraction <= 1.0:
        raise ConfigError(f"heel_stance_fraction must be within [0, 1], got {fraction}")
    on = phases.clone().bool()
    heel = torch.tensor([n.startswith("heel") for n in names], device=phases.device)
    for f in (0, 1):
        for i, j in runs_of(phases[:, foot == f].any(-1).tolist(), True):
            cut = i + int(math.floor(fraction * (j - i) + 1e-9))     # first frame without the heel
            on[cut:j] &= ~(heel & (foot == f))
    return on
