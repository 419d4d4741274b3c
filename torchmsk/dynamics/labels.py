"""Column labels OpenSim's tools give generalized forces."""
from __future__ import annotations

__all__ = ["coordinate_force_labels"]


def coordinate_force_labels(model) -> list[str]:
    """OpenSim Inverse Dynamics' column names: ``<coordinate>_moment`` for rotational coordinates,
    ``<coordinate>_force`` for translational ones."""
    return [c.name + ("_moment" if c.motion_type == "rotational" else "_force")
            for c in model.spec.coordinates]
