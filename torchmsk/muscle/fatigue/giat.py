"""Giat's pH fatigue model (paper, Appendix 3: eqs. 16–20, Table 1)."""
from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType

import torch
from torch import Tensor

from ...errors import ConfigError
from .base import _duration_tensor, _FatigueModel


#: Table 1 of the paper: constants of Giat's fatigue (c1–c4, eq. 16), recovery (d1–d4, eq. 17) and
#: force–pH (d5–d7, eq. 18) relations. Times in seconds, pH dimensionless, d5 in newtons.
TABLE_1: Mapping[str, float] = MappingProxyType({
    "c1": 6.70, "c2": 0.502, "c3": 0.0406, "c4": 30.0,
    "d1": 6.55, "d2": 0.502, "d3": 0.0026, "d4": 475.806,
    "d5": 1136.0, "d6": -0.0097, "d7": 6.0934,
})


def _check_giat_constants(constants: Mapping[str, float] | None) -> dict[str, float]:
    """Table 1 overridden by ``constants``; each value checked against the signs eqs. 16–19 need."""
    merged = dict(TABLE_1)
    for key, value in (constants or {}).items():
        if key not in TABLE_1:
            raise ConfigError(f"GiatFatigue: unknown constant {key!r}; expected some of {sorted(TABLE_1)} "
                              "(Table 1 of the paper).")
        try:
            merged[key] = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"GiatFatigue: constant {key!r} must be a number; got {value!r}.") from None
    for key, value in merged.items():
        if not math.isfinite(value):
            raise ConfigError(f"GiatFatigue: constant {key!r} must be finite; got {value!r}.")

    def need(key: str, ok: bool, what: str):
        if not ok:
            raise ConfigError(f"GiatFatigue: constant {key!r} = {merged[key]!r} must be {what} "
                              f"(Table 1 gives {TABLE_1[key]!r}).")

    for key in ("c1", "d1", "d7"):
        need(key, 0.0 < merged[key] < 14.0, "a pH in (0, 14)")
    need("c2", merged["c2"] > 0, "> 0 (pH falls during fatigue, eq. 16)")
    need("c3", merged["c3"] > 0, "> 0 s^-1 (eq. 16)")
    need("c4", merged["c4"] >= 0, ">= 0 s (eq. 16)")
    need("d2", merged["d2"] > 0, "> 0 (pH rises during recovery, eq. 17)")
    need("d3", merged["d3"] > 0, "> 0 s^-1 (eq. 17)")
    need("d4", merged["d4"] >= 0, ">= 0 s (eq. 17)")
    need("d5", merged["d5"] > 0, "> 0 N (eq. 18)")
    need("d6", merged["d6"] < 0, "< 0 (force grows with pH, eq. 18)")
    c1, c2, d7 = merged["c1"], merged["c2"], merged["d7"]
    # eq. 19 needs f_pH > 0 all along the fatigue curve, down to its asymptote c1 - c2.
    need("d7", d7 < c1 - c2, f"below the fatigue asymptote c1 - c2 = {c1 - c2:g} so that f_pH > 0 (eq. 19)")
    return merged


class GiatFatigue(_FatigueModel):
    """Giat's fatigue/recovery model of the intracellular pH (paper eqs. 16–20, Table 1).

    **State**: pH of each muscle, ``(..., n_muscles)``; :meth:`initial_state` gives the fresh pH.

    **Dynamics.** Eq. 16, pH^F(t) = c1 − c2 tanh[c3 (t − c4)], solves
    dpH/dt = −c2 c3 (1 − u²) with u = (c1 − pH)/c2 = tanh[c3 (t − c4)]; eq. 17,
    pH^R(t) = d1 + d2 tanh[d3 (t − d4)], solves dpH/dt = d2 d3 (1 − v²) with v = (pH − d1)/d2.
    Evaluating the rate at the current pH is evaluating the time derivative of the curve at the
    *equivalent time* t_F(pH) = c4 + artanh(u)/c3 (resp. t_R(pH) = d4 + artanh(v)/d3, see
    :meth:`equivalent_time`): after any switch the muscle continues along the other curve from the
    point with the same pH, so pH is continuous and only its rate jumps. A muscle is in the fatigue
    phase while its activation is above ``threshold`` (0.5 in the paper), in recovery otherwise.

    **Ranges (clamping).** The equivalent times are clamped to [0, ∞):
      * u is clamped to [tanh(−c3 c4), 1]. At u = 1 (pH at the fatigue asymptote c1 − c2) the rate
        is 0, so fatigue never takes pH below c1 − c2. A pH *above* the fatigue curve's start
        pH^F(0) = c1 − c2 tanh(−c3 c4) (the fresh pH) has equivalent time 0: it falls at the curve's
        initial rate, linearly, until it meets the curve; above c1 + c2 the formula alone would
        give a zero or undefined rate.
      * v is clamped to [tanh(−d3 d4), 1]. At v = 1 (pH at the recovery asymptote d1 + d2) the rate
        is 0, so recovery never raises pH above d1 + d2, and a pH already above it stays put.
        With Table 1, d1 + d2 = 7.052 is below the fresh pH 7.1212: a muscle that has worked
        recovers at most to f^N ≈ 0.933 — a property of the published constants. A pH below the
        recovery curve's start pH^R(0) = d1 + d2 tanh(−d3 d4) (6.1256, only reachable from a user
        supplied state) rises linearly at the curve's initial rate until it meets the curve.
      Hence pH stays in [min(pH0, c1 − c2), max(pH0, d1 + d2)].

    **Switch.** By default (``switch_width=0``) the switch is the paper's exact one: fatigue
    iff a > threshold. The rate then jumps at a crossing but pH, the integral of the rate, is
    continuous; :meth:`integrate` stops the solver at each crossing, so the piecewise closed form
    is reproduced to round-off, and the gradient w.r.t. the activation samples is that of the
    crossing times (the rate itself does not depend on how far above the threshold a is).
    ``switch_width`` w > 0 blends the two rates with weight σ((a − threshold)/w) on fatigue
    (12 %–88 % for |a − threshold| < 2w; at w = 0.02 within 1.4e-11 of the exact phase at a = 0
    and a = 1), which makes the rate itself differentiable in the activation.

    **Force.** :meth:`force_scale` is eq. 19, f^N_pH = f_pH(pH)/f_pH(pH(t0)) with f_pH of eq. 18,
    normalised at the fresh pH pH(t0) = pH^F(0) (t0 = 0, the start of the fatigue curve).

    Args:
        n_muscles: number of muscles (the state's last dim).
        constants: overrides of Table 1 (keys c1–c4, d1–d7); missing keys keep Table 1's values.
        threshold: activation above which a muscle is in the fatigue phase.
        switch_width: sigmoid width of the phase switch; 0 (default) for the exact switch.
        min_force_scale: floor of :meth:`force_scale` so it stays in (0, 1] for a pH at or below
            d7, where eq. 18 is ≤ 0 (only reachable from a user-supplied state).

    Raises:
        ConfigError: a constant that is unknown, not finite, or outside the signs and ranges the
            equations need (message names the constant).
    """

    def __init__(self, n_muscles: int, constants: Mapping[str, float] | None = None, *,
                 threshold: float = 0.5, switch_width: float = 0.0, min_force_scale: float = 1e-6):
        super().__init__(n_muscles)
        self.constants = MappingProxyType(_check_giat_constants(constants))
        if not (math.isfinite(threshold) and 0.0 <= threshold <= 1.0):
            raise ConfigError(f"GiatFatigue: threshold must be an activation in [0, 1]; got {threshold!r}.")
        if not (math.isfinite(switch_width) and switch_width >= 0.0):
            raise ConfigError(f"GiatFatigue: switch_width must be >= 0 (0 = exact switch); got {switch_width!r}.")
        if not (0.0 < min_force_scale < 1.0):
            raise ConfigError(f"GiatFatigue: min_force_scale must be in (0, 1); got {min_force_scale!r}.")
        self.threshold = self.switch_threshold = float(threshold)
        self.switch_width = float(switch_width)
        # The smooth switch makes the rate continuous in time: no jump_t (passing the crossings
        # would also let the gradient see where the solver's steps happen to break).
        self._rate_jumps = self.switch_width == 0.0
        self._rate_follows_activation = self.switch_width > 0.0
        self.min_force_scale = float(min_force_scale)
        k = self.constants
        self._state_offset = k["c1"]
        self._u_start = math.tanh(-k["c3"] * k["c4"])   # u = tanh[c3 (t - c4)] at t = 0
        self._v_start = math.tanh(-k["d3"] * k["d4"])   # v = tanh[d3 (t - d4)] at t = 0
        self.pH_fresh = k["c1"] - k["c2"] * self._u_start   # pH^F(0) = pH(t0) of eq. 19
        self.pH_recovery_start = k["d1"] + k["d2"] * self._v_start
        self._f_fresh = self._force_pH(self.pH_fresh)

    @property
    def state_event_shape(self) -> tuple[int, ...]:
        return (self.n_muscles,)

    def extra_repr(self) -> str:
        return (f"n_muscles={self.n_muscles}, threshold={self.threshold}, switch_width={self.switch_width}, "
                f"pH_fresh={self.pH_fresh:.4f}")

    def initial_state(self, *batch_shape: int, dtype: torch.dtype | None = None,
                      device: torch.device | str | None = None) -> Tensor:
        """The fresh pH pH^F(0) for every muscle, ``(*batch_shape, n_muscles)``."""
        return torch.full((*batch_shape, self.n_muscles), self.pH_fresh, dtype=dtype, device=device)

    # -- closed forms (eqs. 16-18) -----------------------------------------------------------------
    def fatigue_curve(self, t: Tensor) -> Tensor:
        """Eq. 16, pH^F(t) = c1 − c2 tanh[c3 (t − c4)], t in seconds since fatigue began (any shape)."""
        k = self.constants
        return k["c1"] - k["c2"] * torch.tanh(k["c3"] * (t - k["c4"]))

    def recovery_curve(self, t: Tensor) -> Tensor:
        """Eq. 17, pH^R(t) = d1 + d2 tanh[d3 (t − d4)], t in seconds since recovery began (any shape)."""
        k = self.constants
        return k["d1"] + k["d2"] * torch.tanh(k["d3"] * (t - k["d4"]))

    def _force_pH(self, pH):
        """Eq. 18, f_pH = d5 [1 − exp(d6 (pH − d7))] in newtons (tensor or float)."""
        k = self.constants
        if isinstance(pH, Tensor):
            return -k["d5"] * torch.expm1(k["d6"] * (pH - k["d7"]))
        return -k["d5"] * math.expm1(k["d6"] * (pH - k["d7"]))

    def equivalent_time(self, pH: Tensor, phase: str) -> Tensor:
        """Time on the ``phase`` curve ("fatigue": eq. 16, "recovery": eq. 17) at which it reaches ``pH``.

        Clamped to [0, ∞) as the rates are (see the class docstring); ``inf`` at the asymptote.
        ``pH`` any shape.
        """
        k = self.constants
        if phase == "fatigue":
            u = ((k["c1"] - pH) / k["c2"]).clamp(self._u_start, 1.0)
            return k["c4"] + torch.atanh(u) / k["c3"]
        if phase == "recovery":
            v = ((pH - k["d1"]) / k["d2"]).clamp(self._v_start, 1.0)
            return k["d4"] + torch.atanh(v) / k["d3"]
        raise ConfigError(f"GiatFatigue.equivalent_time: phase must be 'fatigue' or 'recovery'; got {phase!r}.")

    # -- dynamics ------------------------------------------------------------------------------------
    def fatigue_rate(self, pH: Tensor) -> Tensor:
        """dpH/dt in the fatigue phase: d/dt of eq. 16 at the equivalent time, −c2 c3 (1 − u²). Any shape."""
        k = self.constants
        u = ((k["c1"] - pH) / k["c2"]).clamp(self._u_start, 1.0)
        return -k["c2"] * k["c3"] * (1.0 - u * u)

    def recovery_rate(self, pH: Tensor) -> Tensor:
        """dpH/dt in the recovery phase: d/dt of eq. 17 at the equivalent time, d2 d3 (1 − v²). Any shape."""
        k = self.constants
        v = ((pH - k["d1"]) / k["d2"]).clamp(self._v_start, 1.0)
        return k["d2"] * k["d3"] * (1.0 - v * v)

    def phase_weight(self, activation: Tensor, above: Tensor | None = None) -> Tensor:
        """Weight of the fatigue phase in [0, 1]: 1[a > threshold], or σ((a − threshold)/width).

        ``above`` (bool, same shape) overrides the comparison for the exact switch; the ODE
        function passes the side of the crossing it is integrating.
        """
        if self.switch_width == 0.0:
            above = activation > self.threshold if above is None else above
            return above.to(activation.dtype)
        return torch.sigmoid((activation - self.threshold) / self.switch_width)

    def _rate_in_phase(self, pH: Tensor, activation: Tensor, above: Tensor) -> Tensor:
        w = self.phase_weight(activation, above)
        return w * self.fatigue_rate(pH) + (1.0 - w) * self.recovery_rate(pH)

    def rate(self, pH: Tensor, activation: Tensor) -> Tensor:
        """dpH/dt, ``(..., n_muscles)`` from pH and activation ``(..., n_muscles)`` (broadcast)."""
        return self._rate_in_phase(pH, activation, activation > self.threshold)

    def rest(self, pH: Tensor, duration) -> Tensor:
        """pH after ``duration`` seconds of rest (recovery phase), in closed form.

        Along eq. 17 from the equivalent time: with v = (pH − d1)/d2 and b = tanh(d3 Δ),
        v(Δ) = (v + b)/(1 + v b) (tanh addition, no artanh, exact at the asymptote). A pH below
        pH^R(0) first rises linearly at the curve's initial rate (the rate's clamp); a pH at or
        above d1 + d2 is unchanged. ``pH`` ``(..., n_muscles)``, ``duration`` ≥ 0 broadcastable.
        Equals :meth:`integrate` with zero activation (with a smooth switch, up to its weight at 0).
        """
        k = self.constants
        duration = _duration_tensor(duration, pH, "GiatFatigue")
        slope = k["d2"] * k["d3"] * (1.0 - self._v_start ** 2)
        ramp = torch.minimum(duration, ((self.pH_recovery_start - pH) / slope).clamp(min=0.0))
        on_curve = pH + slope * ramp
        v = ((on_curve - k["d1"]) / k["d2"]).clamp(max=1.0)
        b = torch.tanh(k["d3"] * (duration - ramp))
        recovered = k["d1"] + k["d2"] * (v + b) / (1.0 + v * b)
        return torch.where(pH >= k["d1"] + k["d2"], pH, recovered)

    def force_scale(self, pH: Tensor) -> Tensor:
        """Eq. 19, f^N_pH = f_pH(pH)/f_pH(pH^F(0)) in (0, 1], ``(..., n_muscles)`` → same shape.

        pH above the fresh pH counts as fresh (1); the floor ``min_force_scale`` keeps it positive.
        Multiplies the contractile element's force (eq. 20), i.e. its peak isometric force.
        """
        scale = self._force_pH(pH.clamp(max=self.pH_fresh)) / self._f_fresh
        return scale.clamp(min=self.min_force_scale)
