"""Rigid transforms on batched tensors: rotations as ``(..., 3, 3)`` matrices, origins ``(..., 3)``.

Pure functions, one job each. A transform ``(R, p)`` maps a point expressed in the child frame to
the parent frame: ``x_parent = R @ x_child + p``.
"""
from __future__ import annotations

import torch

__all__ = ["cross", "skew", "axis_angle_matrix", "compose", "invert", "apply", "rotate"]


def cross(a: torch.Tensor, b: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """``a × b`` of broadcastable vectors with their 3 components on ``dim`` (component-wise: on
    CPU several times faster than ``torch.linalg.cross``, forwards and backwards; ``dim=-2`` on
    ``(..., 3, n)`` layouts keeps every component contiguous)."""
    a0, a1, a2 = a.unbind(dim)
    b0, b1, b2 = b.unbind(dim)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim)


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix ``[v]x`` of ``(..., 3)`` vectors -> ``(..., 3, 3)``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -1),
                        torch.stack([z, o, -x], -1),
                        torch.stack([-y, x, o], -1)], -2)


def axis_angle_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotation by ``angle`` (..., ) about unit ``axis`` (..., 3), Rodrigues' formula -> (..., 3, 3)."""
    K = skew(axis)
    s = torch.sin(angle)[..., None, None]
    c = torch.cos(angle)[..., None, None]
    eye = torch.eye(3, dtype=K.dtype, device=K.device)
    return eye + s * K + (1.0 - c) * (K @ K)


def compose(R1: torch.Tensor, p1: torch.Tensor, R2: torch.Tensor, p2: torch.Tensor
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """(R1, p1) ∘ (R2, p2): the transform of frame 2 expressed through frame 1."""
    return R1 @ R2, (R1 @ p2[..., None])[..., 0] + p1


def invert(R: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    Rt = R.transpose(-1, -2)
    return Rt, -(Rt @ p[..., None])[..., 0]


def rotate(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``R @ v`` for ``(..., 3, 3)`` and ``(..., 3)``."""
    return (R @ v[..., None])[..., 0]


def apply(R: torch.Tensor, p: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``R @ x + p``."""
    return rotate(R, x) + p
