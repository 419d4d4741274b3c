"""The effect interface (paper §3 step 2): what changes between the motion the body performs and
the one it must perform next. An effect changes the body (muscle strengths) or the world (gravity,
external loads) — never the solver.

An effect is a frozen dataclass of its parameters with a registered ``name``; its defaults live in
``configs/effect/<name>.yaml`` (the Hydra group option) and nowhere else: the pipeline's config
(:mod:`torchmsk.pipeline.config`) reads them, validates every value from the field's type and
metadata (``ge``/``gt``/``le``/``lt`` bounds, ``choices``) and then calls :meth:`Effect.check`
against the loaded model. A new effect is one Python file with a :func:`register_effect` class and
one YAML file.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import torch
from torch import nn

from ..data import config_dir
from ..dynamics.rnea import BodyLoads
from ..errors import ConfigError

__all__ = ["Body", "World", "Outcome", "Effect", "register_effect", "effect_class", "EFFECTS", "blend",
           "coordinate_ranges"]

EFFECTS: dict[str, type["Effect"]] = {}


@dataclass
class Body:
    """The body an effect may change: the model and its muscles (strengths)."""
    model: object
    muscles: object                   # HillMuscles


@dataclass
class World:
    """The environment of a conversion: gravity ``(3,)``, external loads (modules → BodyLoads),
    and where the motion is: the ground plane and the model's kinematics at the motion's first
    frame (for loads placed relative to the motion; None where unknown)."""
    gravity: torch.Tensor
    loads: list = field(default_factory=list)
    ground: object = None             # GroundPlane
    start: object = None              # Kinematics of frame 0


@dataclass
class Outcome:
    """A conversion with the body and world it was made for (what :meth:`Effect.metrics` compares)."""
    conversion: object                # torchmsk.optim.converter.Conversion
    body: Body
    world: World


class Effect:
    """Base of the effects: a frozen dataclass of parameters with a registered ``name``."""
    name: ClassVar[str]

    @classmethod
    def config_file(cls) -> Path:
        """The YAML file that holds the defaults of this effect's parameters."""
        return config_dir() / "effect" / f"{cls.name}.yaml"

    def check(self, model, key: str) -> None:
        """Check names and values against the loaded model (before any optimisation); ``key``:
        the config key of this effect (``effect``, ``effect.with[0]``) for the messages."""

    def validate(self, key: str) -> None:
        """Checks between parameters (after each value was validated on its own)."""

    def apply(self, body: Body, world: World) -> str:
        """Change the body and/or the world in place; returns a one-line description."""
        raise NotImplementedError

    def metrics(self, base: Outcome, result: Outcome) -> dict:
        """The effect's measurable change from the unmodified conversion ``base``."""
        return {}


def register_effect(cls: type[Effect]) -> type[Effect]:
    """Register an effect class by its ``name`` (a class decorator)."""
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name or name == "none":
        raise ConfigError(f"{cls.__name__}: an effect needs a name other than 'none'")
    if name in EFFECTS and EFFECTS[name].__qualname__ != cls.__qualname__:
        raise ConfigError(f"effect {name!r} is registered twice ({EFFECTS[name].__name__}, {cls.__name__})")
    EFFECTS[name] = cls
    return cls


def effect_class(name, key: str = "effect.name") -> type[Effect]:
    if name not in EFFECTS:
        raise ConfigError(f"{key}={name!r}; the effects are none, {', '.join(sorted(EFFECTS))}")
    return EFFECTS[name]


def coordinate_ranges(base: Outcome, result: Outcome, names) -> dict:
    """Each named coordinate's range of motion (deg) in ``base`` and ``result``."""
    model = base.body.model

    def span(conv, name):
        v = conv.q[:, model.coordinate_index[name]]
        return float((v.max() - v.min()) * 180.0 / math.pi)
    return {f"{n}_range_deg": {"base": span(base.conversion, n), "effect": span(result.conversion, n)}
            for n in names if n in model.coordinate_index}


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
    """The world and muscle strengths ``(M,)`` a ``fraction`` of the way from the base to the
    effect — the steps of a continuation that applies a strong effect gradually: gravity turns
    (and scales) from the base's to the effect's, strengths move linearly, external loads scale."""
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
    return World(g, loads, world.ground, world.start), (1 - lam) * base_strength + lam * strength
