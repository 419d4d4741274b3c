"""Fatigue (§8.1, Appendix 3): repetitions whose activations tire the muscles. It needs the
motion's activation history, so the pipeline's repetitions stage drives it
(:func:`torchmsk.pipeline.stages.repetitions`); applying it changes nothing up front."""
from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import ConfigError
from .base import Body, Effect, World, register_effect


@register_effect
@dataclass(frozen=True)
class Fatigue(Effect):
    name = "fatigue"
    repetitions: int = field(metadata={"ge": 1})
    rest: float = field(metadata={"ge": 0.0})                   # s between repetitions
    model: str = field(metadata={"choices": ("giat", "3cc-r")})
    criterion: str = field(metadata={"choices": ("crowninshield", "activation-squared")})
    save: tuple[int, ...]        # repetitions whose full outputs are kept (and the last; later ones are not run)

    def validate(self, key: str) -> None:
        bad = [s for s in self.save if s < 1]
        if bad:
            raise ConfigError(f"{key}.save={list(self.save)}: repetitions count from 1, got {bad}")

    def apply(self, body: Body, world: World) -> str:
        return f"fatigue: {self.repetitions} repetitions, {self.model} model"
