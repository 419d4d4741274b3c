"""Edits of a contact schedule — phases ``(T, K)`` and footprints ``(T, K, 3)`` — for the
conversions after an effect: the timing of the feet changed where an effect calls for it.

:func:`shorten_stance` retimes one foot's stances (a limp: less time on a weak or painful leg —
Perry & Burnfield, *Gait Analysis*, 2010, ch. 10; Jordan et al. 2007, antalgic and weakness gaits
show a shorter single-limb support on the affected side). Schedules are data: an optimisation
holds them fixed, so a conversion can search over a few of them (``optim.effect_contact``).
"""
from __future__ import annotations

import numpy as np
import torch

from ..errors import ConfigError

__all__ = ["shorten_stance"]


def _runs(col: list[bool]) -> list[tuple[int, int]]:
    """Maximal runs ``[start, end)`` of True in a column."""
    runs, start = [], None
    for t, c in enumerate(list(col) + [False]):
        if c and start is None:
            start = t
        elif not c and start is not None:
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
    ``ground_velocity`` (3,); None: at rest), as :func:`~torchmsk.dynamics.contact.extend_stance`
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

    for i, j in _runs(col):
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
