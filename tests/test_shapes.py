"""torchmsk.shapes.broadcast_shapes against torch.broadcast_shapes (the rule it re-implements)."""
from __future__ import annotations

import itertools

import pytest
import torch

from torchmsk.shapes import broadcast_shapes


def test_broadcast_shapes_agrees_with_torch():
    dims = [(), (1,), (3,), (2, 1), (2, 3), (1, 3), (4, 1, 3), (0,), (1, 0)]
    for a, b, c in itertools.product(dims, repeat=3):
        try:
            want = tuple(torch.broadcast_shapes(a, b, c))
        except RuntimeError:
            with pytest.raises(ValueError, match="do not broadcast"):
                broadcast_shapes(a, b, c)
        else:
            assert broadcast_shapes(a, b, c) == want, (a, b, c)
    assert broadcast_shapes() == ()
