"""Step 0 of the box least squares: independent sub-problems (rows and columns that share no
non-zero entry, a model's two legs and its trunk), each solved on its own, blocks of one shape as one
batch."""
from __future__ import annotations

import torch
from torch import Tensor

from .solve import _solve_flat


def independent_blocks(pattern: Tensor) -> list[tuple[list[int], list[int]]]:
    """Independent sub-problems of a box least squares with sparsity ``pattern (n_q, n_m)`` bool.

    Rows (coordinates) and columns (muscles) joined by a non-zero entry belong together; each
    connected component ``(rows, columns)`` is a problem of its own (a model's legs and trunk
    share no muscle), so ``min ‖A x − τ‖²`` is the sum of the components' minima. Columns with no
    non-zero entry and rows with none are in no component. Sorted by first column.
    """
    n_q, n_m = pattern.shape
    parent = list(range(n_q + n_m))          # union–find over rows 0..n_q-1, columns n_q..

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in pattern.nonzero().tolist():
        a, b = find(i), find(n_q + j)
        if a != b:
            parent[b] = a
    groups: dict[int, tuple[list[int], list[int]]] = {}
    for j, used in enumerate(pattern.any(0).tolist()):
        if used:
            groups.setdefault(find(n_q + j), ([], []))[1].append(j)
    for i in range(n_q):
        if find(i) in groups:
            groups[find(i)][0].append(i)
    return sorted(groups.values(), key=lambda g: g[1][0])


def _sparsity_pattern(A: Tensor) -> Tensor:
    """``(n_q, n_m)`` bool: the entries of ``A (B, n_q, n_m)`` that are non-zero in some frame; the
    largest ``|A|`` over the frames, reduced in A's memory order (a reduction over the leading
    dim of a transposed view, the loss's moment arms, is several times slower)."""
    if A.shape[0] == 0:
        return torch.zeros(A.shape[1:], dtype=torch.bool, device=A.device)
    if A.mT.is_contiguous():
        return A.mT.abs().amax(0).mT > 0
    return A.contiguous().abs().amax(0) > 0


def _gather_blocks(A: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
    """The blocks ``A[:, rows[c]][:, :, cols[c]]`` of ``A (B, n_q, n_m)`` as ``(B·C, r, k)`` for
    ``rows (C, r)``, ``cols (C, k)``: one gather along each frame's storage, in A's memory order
    (the loss's moment arms are a transposed view; advanced indexing is several times slower)."""
    n_batch, n_q, n_m = A.shape
    if A.mT.is_contiguous():
        flat, offset = A.mT.reshape(n_batch, -1), cols[:, None, :] * n_q + rows[:, :, None]
    else:
        flat, offset = A.reshape(n_batch, -1), rows[:, :, None] * n_m + cols[:, None, :]
    return flat.index_select(1, offset.flatten()).view(n_batch * rows.shape[0], rows.shape[1], cols.shape[1])


def _solve_blocks(A, tau, lower, upper, x0, **options):
    """:func:`_solve_flat` on each independent block of the frames ``(B, n_q, n_m)``
    (:func:`independent_blocks` of their common sparsity pattern); blocks of one shape are solved
    as one batch. The factorisations shrink with n_q² n_m (the elementwise work per muscle does
    not; measured on the gait2392 walk: ~13 % faster eagerly, and the compiled step's gain is
    on these small blocks). Same returns as :func:`_solve_flat`; ``iterations`` is the most any
    block of the frame took."""
    blocks = independent_blocks(_sparsity_pattern(A))
    if len(blocks) <= 1:
        return _solve_flat(A, tau, lower, upper, x0, **options)
    n_batch, n_q, n_m = A.shape
    x = lower.clone()                          # columns in no block cannot move the residual:
    at_lo = torch.ones_like(lower, dtype=torch.bool)       # they sit at f_min, as dead ones do
    at_up = upper <= lower
    iterations = torch.zeros(n_batch, dtype=torch.long, device=A.device)
    converged = torch.ones(n_batch, dtype=torch.bool, device=A.device)
    kkt = torch.zeros(n_batch, dtype=A.dtype, device=A.device)
    shapes: dict[tuple[int, int], list[tuple[list[int], list[int]]]] = {}
    for rows, cols in blocks:
        shapes.setdefault((len(rows), len(cols)), []).append((rows, cols))
    for group in shapes.values():
        rows = torch.tensor([r for r, _ in group], device=A.device)              # (C, r)
        cols = torch.tensor([c for _, c in group], device=A.device)              # (C, k)
        C, k = cols.shape
        sub_A = _gather_blocks(A, rows, cols)                                  # (B·C, r, k)
        sub = [t[:, idx].flatten(0, 1) for t, idx in ((tau, rows), (lower, cols), (upper, cols))]
        sub_x0 = None if x0 is None else x0[:, cols].flatten(0, 1)
        xs, lo, up, it, conv, viol = _solve_flat(sub_A, *sub, sub_x0, **options)
        flat = cols.flatten()
        x[:, flat] = xs.reshape(n_batch, C * k)
        at_lo[:, flat] = lo.reshape(n_batch, C * k)
        at_up[:, flat] = up.reshape(n_batch, C * k)
        iterations = torch.maximum(iterations, it.reshape(n_batch, C).amax(-1))
        converged &= conv.reshape(n_batch, C).all(-1)
        kkt = torch.maximum(kkt, viol.reshape(n_batch, C).amax(-1))
    return x, at_lo, at_up, iterations, converged, kkt
