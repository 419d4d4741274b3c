"""Plausibility guards on model coordinates: nothing implausible flows into the dynamics unseen.

A motion file in degrees whose header says ``inDegrees=no`` puts the knee at −70 rad; inverse
dynamics then returns 10⁴–10⁵ N·m and the loss 10²⁴⁰, with no sign of what went wrong.
:func:`check_coordinates` stops such input with a :class:`~torchmsk.errors.MotionError` naming
the coordinates, the first frame and — when reading the values as degrees explains them — the
``inDegrees`` header flag; coordinates merely outside the model's ranges (OpenSim's own IK leaves
unclamped coordinates a little outside) draw one warning with counts per coordinate.
"""
from __future__ import annotations

import math
import warnings

import torch

from ..errors import MotionError

__all__ = ["check_coordinates", "ENVELOPE_RANGES", "ANGLE_TOLERANCE", "LENGTH_TOLERANCE"]

# A rotational coordinate is implausible when it lies outside the model's range by more than
# ENVELOPE_RANGES range widths, or outside the range (or where the model gives none) beyond a
# full turn (|q| > 2π): no joint turns that far, and degrees read as radians land there (a 40°
# knee reads 40 rad).
ENVELOPE_RANGES = 3.0
# Outside the range by more than this is worth a warning (OpenSim's IK of unclamped coordinates
# strays a few degrees).
ANGLE_TOLERANCE = math.radians(5.0)    # rad
LENGTH_TOLERANCE = 0.05                 # m


def _frame_text(index: int, lead: tuple[int, ...], time) -> str:
    """Where the flat frame ``index`` of leading dims ``lead`` is, for a message."""
    if time is not None and len(lead) == 1:
        return f"t={float(time[index]):g} s (row {index + 1})"
    at = []
    for size in reversed(lead):
        at.append(index % size)
        index //= size
    return "frame " + ", ".join(map(str, reversed(at))) if len(at) > 1 else f"frame {at[0] if at else 0}"


def check_coordinates(model, q: torch.Tensor, *, where: str, time=None, in_degrees: bool | None = None,
                      warn: bool = True, angle_tolerance: float = ANGLE_TOLERANCE,
                      length_tolerance: float = LENGTH_TOLERANCE) -> None:
    """Refuse implausible coordinates, warn about ones outside the model's ranges.

    Args:
        model: a :class:`torchmsk.Model` (its ``range_lo``/``range_hi`` and coordinate types).
        q: ``(..., n_q)`` coordinates in the model's order, radians and metres.
        where: what ``q`` is, for the messages (a file name, ``"PhysiologicalLoss q"``).
        time: ``(T,)`` times of the frames when ``q`` is ``(T, n_q)`` (messages give times).
        in_degrees: what the source file's header said (``None``: not from a file); chooses the
            hint when degrees explain the values.
        warn: warn (one ``warnings.warn``, counts per coordinate) about coordinates outside their
            range by more than ``angle_tolerance`` (rad) / ``length_tolerance`` (m).

    Raises:
        MotionError: a rotational coordinate outside its range by more than
            :data:`ENVELOPE_RANGES` range widths, or outside it (or without a range) with
            ``|q| > 2π``; the message
            names the coordinates, the first such frame and, where ``q`` read as degrees fits the
            model, the ``inDegrees`` flag.

    Costs one small device-to-host copy (three numbers per coordinate); under ``torch.compile``
    it does nothing (no host sync inside a graph) — check the inputs before compiled code runs.
    """
    if torch.compiler.is_compiling() or q.numel() == 0:
        return
    n, lead = q.shape[-1], tuple(q.shape[:-1])
    q = q.detach().reshape(-1, n)
    if not q.is_floating_point():
        q = q.to(model.dtype)
    lo, hi = model.range_lo.to(q), model.range_hi.to(q)
    rotational = torch.tensor([c.motion_type == "rotational" for c in model.spec.coordinates],
                              device=q.device)
    outside = torch.relu(q - hi) + torch.relu(lo - q)                       # (F, n)
    width = (hi - lo).clamp(min=angle_tolerance)
    turn = q.abs() > 2 * math.pi
    # beyond a full turn is implausible outside the range, and anywhere when the model gives none
    far = rotational & (((outside > 0) & ((outside > ENVELOPE_RANGES * width) | turn))
                        | (torch.isinf(width) & turn))
    tolerance = torch.where(rotational, q.new_tensor(angle_tolerance), q.new_tensor(length_tolerance))
    beyond = outside > tolerance
    far_n, beyond_n, worst = torch.stack([far.sum(0).to(q), beyond.sum(0).to(q), outside.amax(0)]).tolist()
    names = model.coordinate_names
    if any(far_n):
        _refuse(model, q, lead, far, far_n, where, time, in_degrees, angle_tolerance)
    if warn and any(beyond_n):
        parts = [f"{names[i]} {int(beyond_n[i])} frames (up to {worst[i]:.3g} "
                 f"{'rad' if model.spec.coordinates[i].motion_type == 'rotational' else 'm'})"
                 for i in range(n) if beyond_n[i]]
        warnings.warn(f"{where}: coordinates outside the ranges of model {model.spec.name!r} by more than "
                      f"{math.degrees(angle_tolerance):g}°/{length_tolerance:g} m in "
                      f"{len(q)} frames: {'; '.join(parts)}", stacklevel=3)


def _refuse(model, q, lead, far, far_n, where, time, in_degrees, angle_tolerance) -> None:
    names = model.coordinate_names
    bad = [i for i, k in enumerate(far_n) if k]
    first_frame = int(far.any(-1).nonzero()[0, 0])
    i = int(far[first_frame].nonzero()[0, 0])
    lo, hi = float(model.range_lo[i]), float(model.range_hi[i])
    lead = lead if time is None else (len(time),)
    listed = (", ".join(f"{names[j]} ({int(far_n[j])} frames)" for j in bad[:8])
              + (f" and {len(bad) - 8} more" if len(bad) > 8 else ""))
    limits = (f"far outside its range [{lo:.4g}, {hi:.4g}] rad" if math.isfinite(hi - lo) else
              "beyond a full turn (the model gives it no range)")
    msg = (f"{where}: coordinate {names[i]!r} is {float(q[first_frame, i]):.4g} rad at "
           f"{_frame_text(first_frame, lead, time)}, {limits} in model {model.spec.name!r}; "
           f"implausible rotational coordinates: {listed}.")
    cols = q[:, bad] * (math.pi / 180)
    fits = bool(((cols >= model.range_lo[bad].to(q) - angle_tolerance)
                 & (cols <= model.range_hi[bad].to(q) + angle_tolerance)).all())
    if fits and in_degrees is False:
        msg += (" Read as degrees they fit the model's ranges: the file's header says "
                "inDegrees=no — set inDegrees=yes if its angles are in degrees.")
    elif fits and in_degrees is None:
        msg += " Read as degrees they fit the model's ranges: convert degrees to radians."
    elif in_degrees is True:
        msg += " (The file's header says inDegrees=yes, so these are its degrees converted.)"
    raise MotionError(msg)
