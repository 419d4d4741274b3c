"""Injury (§8.2): weaker muscles — the paper's limp keeps the right leg at 1/5 of its peak force."""
from __future__ import annotations

import re
from dataclasses import dataclass, field

from ..errors import ConfigError
from ..muscle.hill import select_muscles
from .base import Body, Effect, Outcome, World, coordinate_ranges, register_effect

_LEG = ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l", "ankle_angle_l")


@register_effect
@dataclass(frozen=True)
class Injury(Effect):
    name = "injury"
    strength: float = field(metadata={"ge": 0.0, "le": 1.0})   # fraction of the peak force kept
    side: str | None = field(metadata={"choices": ("right", "left", None)})
    muscles: tuple[str, ...]
    pattern: str | None                                         # a regular expression on muscle names

    def validate(self, key: str) -> None:
        if self.pattern is not None:
            try:
                re.compile(self.pattern)
            except re.error as e:
                raise ConfigError(f"{key}.pattern={self.pattern!r}: not a regular expression ({e})") from None

    def select(self, names, key: str = "effect") -> list[int]:
        try:
            idx = select_muscles(names, list(self.muscles), self.pattern, self.side)
        except ConfigError as e:
            raise ConfigError(f"{key}: {e}") from None
        if not idx:
            raise ConfigError(f"{key}: injury selects no muscle: give side, muscles or pattern")
        return idx

    def check(self, model, key: str) -> None:
        self.select(model.muscle_names, key)

    def apply(self, body: Body, world: World) -> str:
        m = body.muscles
        idx = self.select(m.names)
        m.set_strength(m.strength[idx] * self.strength, idx)
        return f"injury: {len(idx)} muscles at {self.strength:g} of their peak force"

    def metrics(self, base: Outcome, result: Outcome) -> dict:
        """The leg joints' ranges; the right knee's peak extension moment (knee_angle is negative
        in flexion: a positive moment extends). The contact schedule is the captured one: the
        gait changes in its joints."""
        out = coordinate_ranges(base, result, _LEG)
        knee = base.body.model.coordinate_index.get("knee_angle_r")
        if knee is not None:
            out["peak_right_knee_extension_moment_Nm"] = {
                "base": float(base.conversion.terms.tau[:, knee].max()),
                "effect": float(result.conversion.terms.tau[:, knee].max())}
        return out
