"""Effects: what changes between the motion the body performs and the one it must perform next
(paper §3 step 2). An effect changes the body (muscle strength: injury, fatigue) or the world
(gravity: slope, any vector; external loads: springs) — never the solver.

Each effect is a plain mapping (a Hydra config node) with a ``name`` and its parameters; ``with``
lists further effects to combine. :func:`apply_effects` applies them to a :class:`World` and a
:class:`~torchmsk.muscle.hill.HillMuscles`; fatigue, which needs the motion's activation history,
is driven by the pipeline and only validated here.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from torch import nn

from .dynamics.loads import Spring
from .dynamics.rnea import BodyLoads
from .errors import ConfigError
from .muscle.hill import select_muscles

__all__ = ["World", "apply_effects", "effect_list", "EFFECTS"]

EFFECTS = ("none", "injury", "slope", "spring", "gravity", "fatigue")

_KEYS = {
    "none": set(),
    "injury": {"strength", "side", "muscles", "pattern"},
    "slope": {"angle_deg", "direction"},
    "spring": {"body", "point", "anchor", "stiffness", "rest_length"},
    "gravity": {"vector"},
    "fatigue": {"repetitions", "rest", "model", "criterion", "save"},
}


@dataclass
class World:
    """The environment of a conversion: gravity and external loads (modules -> BodyLoads)."""
    gravity: torch.Tensor
    loads: list = field(default_factory=list)


def effect_list(effect: Mapping) -> list[dict]:
    """The effect and the ones it combines (``with``), as plain dicts, validated."""
    first = {k: v for k, v in dict(effect).items() if k != "with"}
    out = [first] + [dict(e) for e in (effect.get("with") or [])]
    for e in out:
        name = e.get("name")
        if name not in EFFECTS:
            raise ConfigError(f"effect.name={name!r}; the effects are {', '.join(EFFECTS)}")
        unknown = set(e) - {"name"} - _KEYS[name]
        if unknown:
            raise ConfigError(f"effect {name!r} has no parameter(s) {sorted(unknown)}; it takes "
                              f"{sorted(_KEYS[name])}")
    if sum(e["name"] == "fatigue" for e in out) > 1:
        raise ConfigError("only one fatigue effect can be combined")
    return [e for e in out if e["name"] != "none"]


def _vector(value, key: str) -> list[float]:
    try:
        v = [float(x) for x in value]
    except (TypeError, ValueError):
        raise ConfigError(f"{key} must be three numbers, got {value!r}") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ConfigError(f"{key} must be three finite numbers, got {value!r}")
    return v


def slope_gravity(gravity: torch.Tensor, angle_deg: float, direction) -> torch.Tensor:
    """Gravity for walking up a slope of ``angle_deg`` along ``direction`` on the unchanged ground:
    g' = |g| (−sin θ d − cos θ u), u the up direction (−g/|g|), d the walking direction made
    horizontal."""
    g = gravity
    up = -g / g.norm()
    d = torch.as_tensor(direction, dtype=g.dtype, device=g.device)
    d = d - (d @ up) * up
    if d.norm() < 1e-9:
        raise ConfigError("slope direction is vertical; give a horizontal walking direction")
    d = d / d.norm()
    th = math.radians(angle_deg)
    return g.norm() * (-math.sin(th) * d - math.cos(th) * up)


def apply_effects(effects: list[dict], model, muscles, world: World, *, kin0=None, plane=None) -> list[str]:
    """Apply non-fatigue effects; returns a one-line description of each.

    Args:
        kin0: the model's kinematics at the motion's first frame (for spring anchors placed
            relative to the motion); plane: the ground plane (same).
    """
    said = []
    for e in effects:
        name = e["name"]
        if name == "injury":
            strength = float(e.get("strength", 0.2))
            idx = select_muscles(muscles.names, e.get("muscles") or [], e.get("pattern"), e.get("side"))
            if not idx:
                raise ConfigError("effect injury selects no muscle: give side, muscles or pattern")
            current = muscles.strength[idx]
            muscles.set_strength(current * strength, idx)
            said.append(f"injury: {len(idx)} muscles at {strength:g} of their peak force")
        elif name == "slope":
            angle = float(e.get("angle_deg", 30.0))
            if not -89.0 < angle < 89.0:
                raise ConfigError(f"slope angle_deg must be within (-89, 89), got {angle}")
            world.gravity = slope_gravity(world.gravity, angle, _vector(e.get("direction", [1, 0, 0]),
                                                                       "effect.direction"))
            said.append(f"slope: {angle:g} degrees (gravity {world.gravity.tolist()})")
        elif name == "gravity":
            world.gravity = torch.tensor(_vector(e.get("vector"), "effect.vector"),
                                         dtype=world.gravity.dtype, device=world.gravity.device)
            said.append(f"gravity: {world.gravity.tolist()}")
        elif name == "spring":
            body = str(e.get("body", "talus_r"))
            point = _vector(e.get("point", [0.0, 0.0, 0.0]), "effect.point")
            anchor = e.get("anchor", "below_start")
            spring = Spring(model, body, point, (0.0, 0.0, 0.0), float(e.get("stiffness", 300.0)),
                            float(e.get("rest_length", 0.0)))
            if isinstance(anchor, str):
                if anchor != "below_start" or kin0 is None or plane is None:
                    raise ConfigError(f"effect.anchor={anchor!r}: give [x, y, z] or below_start")
                x0 = spring.position(kin0).reshape(-1, 3)[0]
                spring.anchor.copy_(x0 - plane.height(x0) * plane.normal)
            else:
                spring.anchor.copy_(torch.tensor(_vector(anchor, "effect.anchor"), dtype=model.dtype))
            world.loads.append(spring)
            said.append(f"spring: {spring.stiffness:g} N/m from {body} to {spring.anchor.tolist()}")
        elif name == "fatigue":
            reps = int(e.get("repetitions", 50))
            if reps < 1:
                raise ConfigError(f"fatigue repetitions must be >= 1, got {reps}")
            if float(e.get("rest", 0.0)) < 0:
                raise ConfigError("fatigue rest must be >= 0 s")
            said.append(f"fatigue: {reps} repetitions, {e.get('model', 'giat')} model")
    return said


class _ScaledLoad(nn.Module):
    """A load module's loads times a factor (for continuation)."""

    def __init__(self, load: nn.Module, factor: float):
        super().__init__()
        self.load, self.factor = load, float(factor)

    def forward(self, kin) -> BodyLoads:
        b = self.load(kin)
        return BodyLoads(b.body, self.factor * b.force, b.point, self.factor * b.torque)


def blend(base_world: World, world: World, base_strength: torch.Tensor, strength: torch.Tensor,
          fraction: float) -> tuple[World, torch.Tensor]:
    """The world and muscle strengths a ``fraction`` of the way from the base to the effect — the
    steps of a continuation that applies a strong effect gradually: gravity turns (and scales)
    from the base's to the effect's, strengths move linearly, external loads scale."""
    lam = float(fraction)
    g0, g1 = base_world.gravity, world.gravity
    n0, n1 = g0.norm(), g1.norm()
    magnitude = (1 - lam) * n0 + lam * n1
    if float(n0) < 1e-12 or float(n1) < 1e-12:
        g = (1 - lam) * g0 + lam * g1
    else:                                           # slerp: the direction turns at a constant rate
        u0, u1 = g0 / n0, g1 / n1
        theta = torch.arccos((u0 @ u1).clamp(-1.0, 1.0))
        if float(theta) < 1e-9:
            g = u0 * magnitude
        else:
            g = (torch.sin((1 - lam) * theta) * u0 + torch.sin(lam * theta) * u1) / torch.sin(theta) * magnitude
    loads = [_ScaledLoad(l, lam) for l in world.loads if not any(l is b for b in base_world.loads)]
    loads = list(base_world.loads) + loads
    return World(g, loads), (1 - lam) * base_strength + lam * strength
