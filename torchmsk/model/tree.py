"""The model's tree, flattened once: joints by depth below ground, and the order in which
``CoordinateCouplerConstraint``s are applied (a dependent coordinate set before it drives another).
"""
from __future__ import annotations

from ..errors import ModelError
from .spec import ModelSpec


def tree_levels(spec: ModelSpec, body_names: list[str], parent: list[int], child: list[int]) -> list[list[int]]:
    """Joint indices grouped by the depth of their child body below ground (``parent``/``child``:
    each joint's parent and child body index; body 0 is ground)."""
    owner: dict[int, int] = {}
    for j, c in enumerate(child):
        if c in owner:
            raise ModelError(f"{spec.file}: body {body_names[c]!r} is the child of two joints "
                             f"({spec.joints[owner[c]].name!r}, {spec.joints[j].name!r}); closed "
                             f"kinematic loops are not supported")
        owner[c] = j
    missing = [body_names[b] for b in range(1, len(body_names)) if b not in owner]
    if missing:
        raise ModelError(f"{spec.file}: bodies {missing} are not connected by any joint")
    depth = {0: 0}
    levels: list[list[int]] = []
    pending = list(range(len(child)))
    while pending:
        ready = [j for j in pending if parent[j] in depth]
        if not ready:
            names = [spec.joints[j].name for j in pending]
            raise ModelError(f"{spec.file}: joints {names} do not connect to ground (a loop?)")
        for j in ready:
            d = depth[parent[j]] + 1
            depth[child[j]] = d
            while len(levels) < d:
                levels.append([])
            levels[d - 1].append(j)
        pending = [j for j in pending if j not in ready]
    return levels


def coupler_order(spec: ModelSpec) -> list[int]:
    """Couplers ordered so that a dependent coordinate is set before it drives another."""
    order, done = [], set()
    remaining = list(range(len(spec.couplers)))
    dependents = {c.dependent for c in spec.couplers}
    while remaining:
        ready = [i for i in remaining if spec.couplers[i].independent not in dependents - done]
        if not ready:
            raise ModelError(f"{spec.file}: CoordinateCouplerConstraints form a cycle")
        for i in ready:
            order.append(i)
            done.add(spec.couplers[i].dependent)
        remaining = [i for i in remaining if i not in ready]
    return order
