"""An elastic spring between a body point and a ground anchor (§8.1: the kicking ankle pulled down)."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..dynamics.loads import Spring as SpringLoad
from ..errors import ConfigError
from .base import Body, Effect, Outcome, World, register_effect


def _anchor(value, key):
    if value == "below_start":
        return value
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        v = ()
    if len(v) != 3 or not all(x == x and abs(x) != float("inf") for x in v):
        raise ConfigError(f"{key}={value!r}: give [x, y, z] (m, finite) or below_start")
    return v


@register_effect
@dataclass(frozen=True)
class Spring(Effect):
    name = "spring"
    body: str
    point: tuple[float, float, float]                            # on the body (body frame, m)
    anchor: object = field(metadata={"parse": _anchor})          # [x, y, z] in ground, or below_start
    stiffness: float = field(metadata={"ge": 0.0})               # N/m
    rest_length: float = field(metadata={"ge": 0.0})             # m

    def check(self, model, key: str) -> None:
        if self.body not in model.body_index:
            raise ConfigError(f"{key}.body={self.body!r}: the model has no such body (it has "
                              f"{', '.join(list(model.body_index)[:6])}, ...)")

    def apply(self, body: Body, world: World) -> str:
        model = body.model
        spring = SpringLoad(model, self.body, self.point, (0.0, 0.0, 0.0), self.stiffness, self.rest_length)
        if self.anchor == "below_start":
            if world.start is None or world.ground is None:
                raise ConfigError("effect spring: anchor below_start needs the motion's start and ground")
            x0 = spring.position(world.start).reshape(-1, 3)[0]
            spring.anchor.copy_(x0 - world.ground.height(x0) * world.ground.normal)
        else:
            spring.anchor.copy_(torch.tensor(self.anchor, dtype=model.dtype, device=model.device))
        world.loads.append(spring)
        return f"spring: {spring.stiffness:g} N/m from {self.body} to {spring.anchor.tolist()}"

    def metrics(self, base: Outcome, result: Outcome) -> dict:
        return {"min_attachment_height_m": {"base": self._min_height(base), "effect": self._min_height(result)}}

    def _min_height(self, outcome: Outcome) -> float:
        model = outcome.body.model
        b = model.body_index[self.body]
        kin = outcome.conversion.terms.kin
        x = kin.R[:, b] @ torch.as_tensor(self.point, dtype=model.dtype, device=model.device) + kin.p[:, b]
        return float(outcome.world.ground.height(x).min())
