"""Batched small linear algebra shared by the parts of the box least squares (frames as the
leading dim): matrix–vector products, column norms, a thin SVD of wide matrices."""
from __future__ import annotations

import torch
from torch import Tensor


def _column_norms(A: Tensor) -> Tensor:
    """``‖a_j‖`` of ``A (..., n_q, n_m)`` as ``(..., n_m)`` (a plain sum of squares: several times
    faster on CPU than ``linalg.vector_norm`` over a non-last dim; entries here are far from
    overflow)."""
    return (A * A).sum(-2).sqrt()


# Batched matrix–vector products as row vector × matrix: about twice as fast on CPU as the
# column form (A @ v[..., None]) for these small, many matrices.
def _matvec(A: Tensor, v: Tensor) -> Tensor:
    """``A v`` for ``A (..., m, n)``, ``v (..., n)``."""
    return (v.unsqueeze(-2) @ A.mT).squeeze(-2)


def _rmatvec(A: Tensor, v: Tensor) -> Tensor:
    """``Aᵀ v`` for ``A (..., m, n)``, ``v (..., m)``."""
    return (v.unsqueeze(-2) @ A).squeeze(-2)


def _svd_wide(B: Tensor):
    """Thin SVD ``B = U diag(S) Vᵀ`` of ``B (..., n_q, n_m)`` via QR of ``Bᵀ`` and an SVD of the small
    factor: as accurate as a direct SVD (no squaring), and batched on every device (direct
    batched SVD of wide matrices falls back to a loop on some GPU back ends)."""
    Q, R = torch.linalg.qr(B.mT)
    U, S, Wh = torch.linalg.svd(R.mT, full_matrices=False)
    return U, S, Q @ Wh.mT
