"""Rigid transforms on batched tensors: rotations as ``(..., 3, 3)`` matrices, origins ``(..., 3)``.

Pure functions, one job each. A transform ``(R, p)`` maps a point expressed in the child frame to
the parent frame: ``x_parent = R @ x_child + p``.
"""
from __future__ import annotations

import torch

__all__ = ["cross", "skew", "matmul", "compose", "apply", "rotate"]


_SMALL_CROSS = 20_000   # elements; measured crossover on a 2-core CPU (float64, with autograd)


def cross(a: torch.Tensor, b: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """``a × b`` of broadcastable vectors with their 3 components on ``dim``.

    Small operands go to ``torch.linalg.cross`` (one kernel: its per-call cost is lower); large
    ones are computed component-wise, which on CPU is faster than ``torch.linalg.cross`` for big
    batches, forwards and backwards. ``dim=-2`` on ``(..., 3, n)`` layouts keeps every component
    contiguous."""
    if max(a.numel(), b.numel()) <= _SMALL_CROSS:
        n = max(a.dim(), b.dim())                  # linalg.cross broadcasts equal ranks only
        return torch.linalg.cross(a.reshape((1,) * (n - a.dim()) + a.shape),
                                  b.reshape((1,) * (n - b.dim()) + b.shape), dim=dim)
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


def matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` of small matrices ``(..., i, j) @ (..., j, k)``. When one operand has fewer
    leading dims (a constant such as a joint's fixed frame against a batch of poses), ``einsum``
    folds the batch into the rows instead of expanding the constant: several times faster on
    CPU for big batches."""
    if a.dim() == b.dim():
        return a @ b
    return torch.einsum("...ij,...jk->...ik", a, b)


def compose(R1: torch.Tensor, p1: torch.Tensor, R2: torch.Tensor, p2: torch.Tensor
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """(R1, p1) ∘ (R2, p2): the transform of frame 2 expressed through frame 1."""
    return matmul(R1, R2), rotate(R1, p2) + p1


def rotate(R: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``R @ v`` for ``(..., 3, 3)`` and ``(..., 3)`` (``einsum`` where ``R`` is a constant with
    fewer leading dims than ``v``, see :func:`matmul`)."""
    if R.dim() - 2 < v.dim() - 1:
        return torch.einsum("...ij,...j->...i", R, v)
    return (R @ v[..., None])[..., 0]


def apply(R: torch.Tensor, p: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``R @ x + p``."""
    return rotate(R, x) + p
