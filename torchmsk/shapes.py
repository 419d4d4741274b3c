"""Shape helpers with no torch import cost.

``torch.broadcast_shapes``'s first call in a process imports torch's symbolic-shape machinery
(about 0.4 s), which every tool call would pay on its first QP, inverse-dynamics load merge or
support polygon; :func:`broadcast_shapes` is the same rule on plain tuples.
"""
from __future__ import annotations

__all__ = ["broadcast_shapes"]


def broadcast_shapes(*shapes) -> tuple[int, ...]:
    """The broadcast of ``shapes`` (sequences of ints), as ``torch.broadcast_shapes``; raises
    ValueError when they do not broadcast."""
    ndim = max((len(sh) for sh in shapes), default=0)
    out = [1] * ndim
    for sh in shapes:
        for i, n in enumerate(sh, start=ndim - len(sh)):
            if n != 1:
                if out[i] not in (1, n):
                    raise ValueError(f"shapes {shapes} do not broadcast")
                out[i] = n
    return tuple(out)
