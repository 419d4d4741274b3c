"""Gravity effects (§8.2): walking up a slope (gravity turned against the walking direction on the
unchanged ground) and any gravity vector."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..errors import ConfigError
from .base import Body, Effect, Outcome, World, coordinate_ranges, register_effect

__all__ = ["Slope", "Gravity", "slope_gravity"]

_LEG = ("hip_flexion_r", "ankle_angle_r", "hip_flexion_l", "ankle_angle_l")


def slope_gravity(gravity: torch.Tensor, angle_deg: float, direction) -> torch.Tensor:
    """Gravity ``(3,)`` for walking up a slope of ``angle_deg`` along ``direction`` on the
    unchanged ground: g' = |g| (−sin θ d − cos θ u), u the up direction (−g/|g|), d the walking
    direction made horizontal."""
    g = gravity
    up = -g / g.norm()
    d = torch.as_tensor(direction, dtype=g.dtype, device=g.device)
    d = d - (d @ up) * up
    if d.norm() < 1e-9:
        raise ConfigError("slope direction is vertical; give a horizontal walking direction")
    d = d / d.norm()
    th = math.radians(angle_deg)
    return g.norm() * (-math.sin(th) * d - math.cos(th) * up)


@register_effect
@dataclass(frozen=True)
class Slope(Effect):
    name = "slope"
    angle_deg: float = field(metadata={"gt": -89.0, "lt": 89.0})
    direction: tuple[float, float, float]          # walking direction in ground (uphill that way)

    def check(self, model, key: str) -> None:
        g = model.gravity
        d = torch.as_tensor(self.direction, dtype=g.dtype, device=g.device)
        up = -g / g.norm()
        if (d - (d @ up) * up).norm() < 1e-9 * max(float(d.norm()), 1e-300):
            raise ConfigError(f"{key}.direction={list(self.direction)}: vertical (or zero); give a "
                              f"horizontal walking direction")

    def apply(self, body: Body, world: World) -> str:
        world.gravity = slope_gravity(world.gravity, self.angle_deg, self.direction)
        return f"slope: {self.angle_deg:g} degrees (gravity {world.gravity.tolist()})"

    def metrics(self, base: Outcome, result: Outcome) -> dict:
        return coordinate_ranges(base, result, _LEG)


@register_effect
@dataclass(frozen=True)
class Gravity(Effect):
    name = "gravity"
    vector: tuple[float, float, float]             # m/s^2 in ground

    def apply(self, body: Body, world: World) -> str:
        world.gravity = torch.tensor(self.vector, dtype=world.gravity.dtype, device=world.gravity.device)
        return f"gravity: {world.gravity.tolist()}"

    def metrics(self, base: Outcome, result: Outcome) -> dict:
        return coordinate_ranges(base, result, _LEG)
