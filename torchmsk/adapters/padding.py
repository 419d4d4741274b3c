"""Motions of different lengths in one padded batch.

A batch ``(B, T, ...)`` holds sample ``b`` in its first ``lengths[b]`` frames; the frames after
them are padding, whatever they hold. :func:`check_lengths` validates ``lengths``;
:func:`hold_index` maps every frame to the one whose values it takes — itself inside the motion,
the motion's last frame in the padding — so that padded frames become a motionless copy of the
last one (finite values, zero velocity) and carry no gradient of their own.
"""
from __future__ import annotations

import torch

from ..errors import MotionError

__all__ = ["check_lengths", "hold_index", "valid_frames", "hold"]


def check_lengths(lengths, B: int, T: int, device=None, minimum: int = 3) -> torch.Tensor:
    """``lengths`` (B,) as a long tensor on ``device``; each in ``[minimum, T]`` (MotionError
    naming the first sample outside)."""
    L = torch.as_tensor(lengths, device=device)
    if L.dtype.is_floating_point or L.dtype == torch.bool or L.shape != (B,):
        raise MotionError(f"lengths must be {B} integer frame counts (one per sample), got "
                          f"{L.dtype} of shape {tuple(L.shape)}")
    L = L.long()
    bad = ((L < minimum) | (L > T)).nonzero()
    if len(bad):
        b = int(bad[0])
        raise MotionError(f"lengths[{b}] = {int(L[b])} frames; each must lie in [{minimum}, {T}] "
                          f"(at least {minimum} frames, at most the batch's {T})")
    return L


def valid_frames(lengths: torch.Tensor, T: int) -> torch.Tensor:
    """``(B, T)`` bool: frame t of sample b lies inside its motion (t < lengths[b])."""
    return torch.arange(T, device=lengths.device) < lengths[:, None]


def hold_index(lengths: torch.Tensor, T: int) -> torch.Tensor:
    """``(B, T)`` long: min(t, lengths[b] − 1), the frame each frame takes its values from."""
    return torch.minimum(torch.arange(T, device=lengths.device), lengths[:, None] - 1)


def hold(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """``x (B, T, ...)`` with every padded frame replaced by its sample's last frame."""
    B, T = x.shape[:2]
    idx = hold_index(lengths, T).reshape((B, T) + (1,) * (x.dim() - 2)).expand(x.shape)
    return x.gather(1, idx)
