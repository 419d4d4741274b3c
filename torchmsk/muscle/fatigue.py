"""Muscle fatigue and recovery models as torch modules.

Two models share one interface (``rate``, ``integrate``, ``rest``, ``force_scale``,
``initial_state``); the state is a plain tensor that the caller carries across repetitions and
rest intervals — the modules keep no mutable state.

* :class:`GiatFatigue` — the model the paper uses (Komura et al. 2001, §5.2 and Appendix 3, after
  Giat, Mizrahi & Levy 1993/1996): the intracellular pH of each muscle falls along eq. 16 while the
  muscle works (activation above 0.5) and rises along eq. 17 while it rests; the force the
  contractile element can exert is scaled by the normalised force–pH relation f^N_pH (eqs. 18–20).
  Eqs. 16–17 are explicit functions of time since the start of an experiment; here they become an
  autonomous ODE in pH so that the phase may switch at any instant with pH continuous.
* :class:`ThreeCompartmentFatigue` — the 3CC-r model (Xia & Frey Law 2008, with the rest-recovery
  multiplier of Looft, Herkert & Frey Law 2018), as in MyoSuite's ``CumulativeFatigue``: the
  motor-unit pool is split into active M_A, fatigued M_F and resting M_R fractions; the remaining
  capacity 1 − M_F scales the peak force.

:func:`make_fatigue` builds either by name ("giat", "3cc-r"), e.g. from a Hydra config.

Time is in seconds, activation in [0, 1]. Shapes: Giat's state is the pH, ``(..., n_muscles)``;
3CC-r's state is ``(..., 3, n_muscles)`` with compartments ordered (M_A, M_F, M_R). Activation
histories are ``(..., T, n_muscles)`` sampled at ``times`` ``(T,)``; leading dims broadcast
against the state's.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType

import torch
from torch import Tensor, nn
from torchdiffeq import odeint

from torchmsk.errors import ConfigError, MotionError

__all__ = [
    "TABLE_1",
    "THREE_COMPARTMENT_DEFAULTS",
    "GiatFatigue",
    "ThreeCompartmentFatigue",
    "make_fatigue",
]

#: Table 1 of the paper: constants of Giat's fatigue (c1–c4, eq. 16), recovery (d1–d4, eq. 17) and
#: force–pH (d5–d7, eq. 18) relations. Times in seconds, pH dimensionless, d5 in newtons.
TABLE_1: Mapping[str, float] = MappingProxyType({
    "c1": 6.70, "c2": 0.502, "c3": 0.0406, "c4": 30.0,
    "d1": 6.55, "d2": 0.502, "d3": 0.0026, "d4": 475.806,
    "d5": 1136.0, "d6": -0.0097, "d7": 6.0934,
})

_GOLDEN_SECTION = (3.0 - math.sqrt(5.0)) / 2.0   # 0.381966...: see _FatigueModel.integrate
_ADAPTIVE_METHODS = frozenset({"dopri8", "dopri5", "bosh3", "fehlberg2", "adaptive_heun"})


# ---- shared machinery ---------------------------------------------------------------------------
class _SampledActivation:
    """A sampled activation history: its linear interpolant and its exact threshold crossings.

    ``times`` (T,) strictly increasing, ``values`` (..., T, n). Calling it at a scalar time gives
    the interpolated activation ``(..., n)`` (held constant outside ``times``) and whether it is
    above ``threshold``. That predicate is decided by comparing the time with the crossing time
    of each sample interval, not the interpolated value with the threshold, so the ODE solver,
    which evaluates just before and just after each crossing (``jump_t``), always sees the side it
    asks for. ``jumps`` holds the crossing times, sorted and unique; they are differentiable
    functions of the samples, which is how the gradient of an exact switch reaches them.
    """

    def __init__(self, times: Tensor, values: Tensor, threshold: float):
        self.times = times
        self.steps = times.diff()                                        # (T-1,)
        start, end = values[..., :-1, :], values[..., 1:, :]
        slope = (end - start) / self.steps.unsqueeze(-1)
        above_start, above_end = start > threshold, end > threshold
        flips = above_start != above_end
        rise = torch.where(flips, end - start, torch.ones_like(start))
        fraction = ((threshold - start) / rise).clamp(0.0, 1.0)
        crossing = times[:-1].unsqueeze(-1) + fraction * self.steps.unsqueeze(-1)
        switch_time = torch.where(flips, crossing, torch.full_like(crossing, math.inf))
        # One tensor per interval, (..., T-1, 5, n), so that each evaluation gathers once.
        self.table = torch.stack((start, slope, switch_time, above_start.to(start.dtype),
                                  above_end.to(start.dtype)), dim=-2)
        jumps = torch.sort(crossing[flips]).values
        if jumps.numel() > 1:  # torch.unique has no backward; drop repeats by mask instead
            jumps = jumps[torch.cat((jumps.new_ones(1, dtype=torch.bool), jumps[1:] > jumps[:-1]))]
        self.jumps = jumps

    def __call__(self, t: Tensor) -> tuple[Tensor, Tensor]:
        t = t.to(self.times.dtype).reshape(1)
        k = (torch.searchsorted(self.times, t, right=True) - 1).clamp(0, self.times.shape[0] - 2)
        # Clamping the offset holds the end values when a solver probes past the last sample.
        s = torch.minimum((t - self.times[k]).clamp(min=0.0), self.steps[k])
        start, slope, switch_time, above_start, above_end = self.table.index_select(-3, k).squeeze(-3).unbind(-2)
        above = torch.where(t < switch_time, above_start, above_end) > 0.5
        return start + slope * s, above


def _default_tolerance(dtype: torch.dtype) -> float:
    """rtol = atol for the adaptive solver: 1e-10 in float64, ``4·eps`` in lower precision."""
    return max(1e-10, 4.0 * torch.finfo(dtype).eps)


def _positive_int(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{what} must be a positive integer; got {value!r}.")
    return value


class _FatigueModel(nn.Module):
    """Interface and ODE integration common to the fatigue models.

    Subclasses define ``state_event_shape`` (the state's trailing shape), ``switch_threshold``
    (the activation level whose crossing switches the phase), ``_rate_in_phase``, ``rest`` and
    ``force_scale``. ``_rate_jumps``: the rate is discontinuous where the activation crosses the
    threshold. ``_rate_follows_activation``: the rate depends on the activation's value, not
    only on its side of the threshold. ``_state_offset`` is subtracted from the state while it is
    integrated, so that its significant digits are not spent on a constant (pH ≈ 7).
    """

    switch_threshold: float
    _rate_jumps: bool = True
    _rate_follows_activation: bool = True
    _state_offset: float = 0.0

    def __init__(self, n_muscles: int):
        super().__init__()
        self.n_muscles = _positive_int(n_muscles, "n_muscles")

    @property
    def state_event_shape(self) -> tuple[int, ...]:
        raise NotImplementedError

    def _rate_in_phase(self, state: Tensor, activation: Tensor, above: Tensor) -> Tensor:
        raise NotImplementedError

    def _rate_function(self, like: Tensor):
        """``_rate_in_phase``, with any parameters cast once to ``like``'s dtype and device."""
        return self._rate_in_phase

    def rate(self, state: Tensor, activation: Tensor) -> Tensor:
        """Time derivative of the state at the given activation ``(..., n_muscles)``."""
        return self._rate_in_phase(state, activation, activation > self.switch_threshold)

    def _check_history(self, state0: Tensor, times: Tensor, activation: Tensor):
        event = self.state_event_shape
        if tuple(state0.shape[state0.dim() - len(event):]) != event:
            raise MotionError(f"{type(self).__name__}: state of shape {tuple(state0.shape)} does not end "
                              f"in {event}; pass the state returned by initial_state() or integrate().")
        if activation.dim() < 2 or activation.shape[-1] != self.n_muscles:
            raise MotionError(f"{type(self).__name__}: activation history of shape {tuple(activation.shape)} "
                              f"is not (..., T, n_muscles={self.n_muscles}).")
        times = torch.as_tensor(times)
        if times.dim() != 1 or times.shape[0] != activation.shape[-2]:
            raise MotionError(f"{type(self).__name__}: times of shape {tuple(times.shape)} do not match the "
                              f"activation history's {activation.shape[-2]} samples (..., T, n).")
        if times.shape[0] > 1 and not bool((times.diff() > 0).all()):
            raise MotionError(f"{type(self).__name__}: times must be strictly increasing.")
        dtype = torch.promote_types(state0.dtype, activation.dtype)
        if not dtype.is_floating_point:
            dtype = torch.get_default_dtype()
        batch = torch.broadcast_shapes(state0.shape[:state0.dim() - len(event)], activation.shape[:-2])
        state0 = state0.to(dtype).expand(*batch, *event).contiguous()
        return state0, times.to(device=state0.device, dtype=dtype), activation.to(device=state0.device, dtype=dtype)

    def integrate(self, state0: Tensor, times: Tensor, activation: Tensor, *, method: str = "dopri5",
                  rtol: float | None = None, atol: float | None = None,
                  options: dict | None = None) -> Tensor:
        """Integrate the state through an activation history; the state at every sample time.

        Args:
            state0: state at ``times[0]``, ``(..., *state_event_shape)``.
            times: sample times (T,), strictly increasing, in seconds.
            activation: activation history ``(..., T, n_muscles)``, linearly interpolated in time
                inside the ODE function (held constant outside ``times``).
            method: a ``torchdiffeq.odeint`` method. Default ``dopri5`` (5th-order adaptive
                Dormand–Prince). Two things would defeat its error control, and both are placed
                on step boundaries instead:
                * where the rate jumps as the interpolated activation crosses
                  ``switch_threshold`` (Giat's exact switch, 3CC-r's rest), the crossing times,
                  computed exactly from the samples, go to the solver as ``jump_t``: it ends a
                  step on each and restarts just after it. Giat's exact switch is then
                  reproduced to round-off (1e-13 in pH against the piecewise closed form over 10
                  kicks), with long steps wherever the phase does not change;
                * where the rate also follows the activation's value (Giat's smooth switch,
                  3CC-r), the kinks of the linear interpolant at the samples: ``step_t`` holds
                  every sample time and one interior point per interval, so no step straddles a
                  sample and no activation feature can fall between the stages (measured: 6e-11
                  against scipy's DOP853, against ~1e-7 with steps that straddle the kinks).
                  The interior points work around torchdiffeq 0.2.5, which stops honouring
                  ``step_t`` for the rest of the run after a step lands exactly on the next grid
                  point without being clipped to it. On a uniform grid that is frequent, since
                  the step-size factor is often exactly 1 and a repeated step adds up to the
                  grid spacing. Splitting each interval at the golden section (0.382 : 0.618)
                  makes every gap an irrational multiple of its neighbours, so repeated steps
                  never add up to one. This costs two steps per sample.
                Fixed-step methods (``rk4``) run on the sample grid unless ``options`` give
                ``step_size``; they ignore the crossings and make an O(step × rate jump) error
                at each switch inside a step.
            rtol, atol: solver tolerances; default 1e-10 in float64 and ``4·eps`` in lower
                precision (4.8e-7 in float32; the state is integrated relative to
                ``_state_offset``, so for pH this is ~1e-7 absolute per step). Measured float32
                accuracy: ~1e-5 in pH and ~4e-6 in the 3CC-r fractions.
            options: solver options merged over the defaults above (``jump_t``, ``step_t``).

        Returns:
            ``(..., T, *state_event_shape)``: the state at each sample time (the first is
            ``state0``); its last sample is the state to carry into the next repetition.

        Gradients reach ``activation`` through the rate and, where the rate jumps, through the
        crossing times (the derivative of the exact switch).
        """
        state0, times, activation = self._check_history(state0, times, activation)
        event_dims = len(self.state_event_shape)
        if times.shape[0] == 1:
            return state0.unsqueeze(-event_dims - 1)
        history = _SampledActivation(times, activation, self.switch_threshold)
        solver_options = {}
        if method in _ADAPTIVE_METHODS:
            jumps = history.jumps if self._rate_jumps else history.jumps[:0]
            if jumps.numel():
                solver_options["jump_t"] = jumps
            if self._rate_follows_activation:
                grid = torch.cat((times, times[:-1] + _GOLDEN_SECTION * history.steps))
                # torchdiffeq refuses a time that is both a step and a jump point
                solver_options["step_t"] = grid[~torch.isin(grid, jumps.detach())] if jumps.numel() else grid
        solver_options.update(options or {})
        tol = _default_tolerance(state0.dtype)
        offset = self._state_offset
        rate = self._rate_function(state0)
        states = odeint(lambda t, y: rate(y + offset, *history(t)), state0 - offset, times,
                        method=method, rtol=tol if rtol is None else rtol, atol=tol if atol is None else atol,
                        options=solver_options)
        return states.movedim(0, -event_dims - 1) + offset

    def forward(self, state0: Tensor, times: Tensor, activation: Tensor, **solver) -> Tensor:
        """Same as :meth:`integrate`."""
        return self.integrate(state0, times, activation, **solver)


def _duration_tensor(duration, like: Tensor, who: str) -> Tensor:
    duration = torch.as_tensor(duration, dtype=like.dtype, device=like.device)
    if bool((duration < 0).any()):
        raise ConfigError(f"{who}.rest: duration must be >= 0 seconds; got {duration}.")
    return duration


# ---- Giat's pH model (paper, Appendix 3) ------------------------------------------------------------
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


# ---- three-compartment model 3CC-r ------------------------------------------------------------------
ACTIVE, FATIGUED, RESTING = 0, 1, 2

#: Defaults of :class:`ThreeCompartmentFatigue`: F, R (s^-1) and r as in MyoSuite's
#: CumulativeFatigue; LD = LR = 10 s^-1 as in Xia & Frey Law (2008).
THREE_COMPARTMENT_DEFAULTS: Mapping[str, float] = MappingProxyType(
    {"F": 0.0146, "R": 0.0022, "r": 15.0, "LD": 10.0, "LR": 10.0})


def _controller(active: Tensor, resting: Tensor, target: Tensor, LD: Tensor, LR: Tensor) -> Tensor:
    """Xia & Frey Law's C(t): recruit LD·min(TL − M_A, M_R) below the target, relax LR·(TL − M_A) above."""
    deficit = target - active
    return torch.where(deficit > 0, LD * torch.minimum(deficit, resting), LR * deficit)


class ThreeCompartmentFatigue(_FatigueModel):
    """Three-compartment fatigue model with rest recovery (3CC-r).

    Xia & Frey Law (2008), with Looft, Herkert & Frey Law (2018)'s recovery multiplier r, as in
    MyoSuite's ``CumulativeFatigue`` (myosuite/envs/myo/fatigue.py). The motor units of each muscle
    are split into fractions M_A (active), M_F (fatigued), M_R (resting), summing to 1:

        dM_A/dt = C − F M_A,   dM_F/dt = F M_A − R_r M_F,   dM_R/dt = R_r M_F − C,

    with the controller C(t) driving M_A toward the target load TL (here the activation):
    C = LD min(TL − M_A, M_R) while M_A < TL (recruit, limited by the resting pool) and
    C = LR (TL − M_A) otherwise (relax). C is continuous in state and target. R_r = r R during rest
    — Looft et al.'s rest periods of zero load, here TL ≤ ``rest_threshold`` (default 0) — and R
    otherwise. (MyoSuite uses r R whenever M_A ≥ TL instead.) The sum M_A + M_F + M_R is invariant;
    the fractions stay in [0, 1] in continuous time.

    **State** ``(..., 3, n_muscles)``, order (M_A, M_F, M_R) (indices ``ACTIVE, FATIGUED,
    RESTING``); :meth:`initial_state` is fresh (0, 0, 1). :meth:`force_scale` is the capacity
    1 − M_F, the fraction of the peak force still available.

    Args:
        n_muscles: number of muscles.
        F, R: fatigue and recovery rates (s^-1); r: recovery multiplier during rest;
            LD, LR: controller gains for recruitment and relaxation (s^-1). Each a number or a
            sequence of ``n_muscles`` numbers (per-muscle values, e.g. joint-specific F, R of
            Frey-Law et al. 2012). Stored as float64 buffers (moved with ``.to(device)``, cast to
            the state's dtype on use); never mutated.
        rest_threshold: a target at or below it counts as rest (R multiplied by r).

    Raises:
        ConfigError: a parameter that is not finite and positive, or a per-muscle sequence of the
            wrong length (message names the parameter).
    """

    def __init__(self, n_muscles: int, *, F=THREE_COMPARTMENT_DEFAULTS["F"], R=THREE_COMPARTMENT_DEFAULTS["R"],
                 r=THREE_COMPARTMENT_DEFAULTS["r"], LD=THREE_COMPARTMENT_DEFAULTS["LD"],
                 LR=THREE_COMPARTMENT_DEFAULTS["LR"], rest_threshold: float = 0.0):
        super().__init__(n_muscles)
        for name, value in (("F", F), ("R", R), ("r", r), ("LD", LD), ("LR", LR)):
            self.register_buffer(name, self._parameter(name, value), persistent=False)
        if not (math.isfinite(rest_threshold) and 0.0 <= rest_threshold < 1.0):
            raise ConfigError(f"ThreeCompartmentFatigue: rest_threshold must be in [0, 1); got {rest_threshold!r}.")
        self.rest_threshold = self.switch_threshold = float(rest_threshold)

    def _parameter(self, name: str, value) -> Tensor:
        try:
            tensor = torch.as_tensor(value, dtype=torch.float64).detach().clone()
        except (TypeError, ValueError):
            raise ConfigError(f"ThreeCompartmentFatigue: parameter {name!r} must be a number or a sequence of "
                              f"{self.n_muscles} numbers; got {value!r}.") from None
        if tensor.dim() > 1 or (tensor.dim() == 1 and tensor.shape[0] != self.n_muscles):
            raise ConfigError(f"ThreeCompartmentFatigue: parameter {name!r} has shape {tuple(tensor.shape)}; "
                              f"expected a number or {self.n_muscles} per-muscle values.")
        if not bool(torch.isfinite(tensor).all() and (tensor > 0).all()):
            raise ConfigError(f"ThreeCompartmentFatigue: parameter {name!r} must be finite and > 0; got {value!r}.")
        return tensor

    @property
    def state_event_shape(self) -> tuple[int, ...]:
        return (3, self.n_muscles)

    def extra_repr(self) -> str:
        return f"n_muscles={self.n_muscles}, rest_threshold={self.rest_threshold}"

    def initial_state(self, *batch_shape: int, dtype: torch.dtype | None = None,
                      device: torch.device | str | None = None) -> Tensor:
        """Fresh state M_A = M_F = 0, M_R = 1, ``(*batch_shape, 3, n_muscles)``."""
        state = torch.zeros((*batch_shape, 3, self.n_muscles), dtype=dtype, device=device)
        state[..., RESTING, :] = 1.0
        return state

    def _params(self, like: Tensor):
        return tuple(getattr(self, n).to(like) for n in ("F", "R", "r", "LD", "LR"))

    def controller(self, state: Tensor, target: Tensor) -> Tensor:
        """C(t), the flow M_R → M_A, ``(..., n_muscles)`` from state ``(..., 3, n)`` and target ``(..., n)``."""
        _, _, _, LD, LR = self._params(state)
        return _controller(state[..., ACTIVE, :], state[..., RESTING, :], target, LD, LR)

    def _rate_function(self, like: Tensor):
        F, R, r, LD, LR = self._params(like)
        R_rest = r * R

        def rate(state: Tensor, activation: Tensor, above: Tensor) -> Tensor:
            active, fatigued, resting = state.unbind(-2)
            C = _controller(active, resting, activation, LD, LR)
            recovery = torch.where(above, R, R_rest) * fatigued    # rest (not above): r R
            fatigue = F * active
            return torch.stack((C - fatigue, fatigue - recovery, recovery - C), dim=-2)

        return rate

    def _rate_in_phase(self, state: Tensor, activation: Tensor, above: Tensor) -> Tensor:
        return self._rate_function(state)(state, activation, above)

    def rate(self, state: Tensor, activation: Tensor) -> Tensor:
        """d(M_A, M_F, M_R)/dt, ``(..., 3, n_muscles)``; ``activation`` ``(..., n_muscles)`` is the target load."""
        return self._rate_in_phase(state, activation, activation > self.rest_threshold)

    def rest(self, state: Tensor, duration) -> Tensor:
        """State after ``duration`` seconds at zero target, in closed form.

        At TL = 0: M_A(t) = M_A e^{−k1 t} with k1 = LR + F, and
        M_F(t) = M_F e^{−k2 t} + F M_A (e^{−k2 t} − e^{−k1 t})/(k1 − k2) with k2 = r R;
        M_R takes what the other two release, so the sum is kept exactly.
        ``state`` ``(..., 3, n_muscles)``, ``duration`` ≥ 0 broadcastable to ``(..., n_muscles)``.
        """
        F, R, r, _, LR = self._params(state)
        t = _duration_tensor(duration, state, "ThreeCompartmentFatigue")
        active, fatigued, resting = state.unbind(-2)
        k1, k2 = LR + F, r * R
        gap = k1 - k2
        decay1, decay2 = torch.exp(-k1 * t), torch.exp(-k2 * t)
        # (e^{-k2 t} - e^{-k1 t})/(k1 - k2) without cancellation; -> t e^{-k2 t} as k1 -> k2.
        safe_gap = torch.where(gap.abs() > 1e-12, gap, torch.ones_like(gap))
        transfer = torch.where(gap.abs() > 1e-12, -decay2 * torch.expm1(-gap * t) / safe_gap, t * decay2)
        new_active = active * decay1
        new_fatigued = fatigued * decay2 + F * active * transfer
        new_resting = resting + (active - new_active) + (fatigued - new_fatigued)
        return torch.stack((new_active, new_fatigued, new_resting), dim=-2)

    def force_scale(self, state: Tensor) -> Tensor:
        """Capacity 1 − M_F in [0, 1], ``(..., n_muscles)`` from state ``(..., 3, n_muscles)``."""
        return 1.0 - state[..., FATIGUED, :]


# ---- factory --------------------------------------------------------------------------------------------
def make_fatigue(name: str, n_muscles: int, **params) -> GiatFatigue | ThreeCompartmentFatigue:
    """Build a fatigue model by name: ``"giat"`` or ``"3cc-r"`` (case-insensitive).

    ``params`` are the model's keyword arguments; for "giat", Table 1 keys (c1 ... d7) may also be
    given directly and override the corresponding constants, e.g. ``make_fatigue("giat", 4, c3=0.05)``.

    Raises:
        ConfigError: unknown name or parameter.
    """
    key = str(name).strip().lower()
    try:
        if key == "giat":
            constants = dict(params.pop("constants", None) or {})
            constants.update({k: params.pop(k) for k in list(params) if k in TABLE_1})
            return GiatFatigue(n_muscles, constants, **params)
        if key == "3cc-r":
            return ThreeCompartmentFatigue(n_muscles, **params)
    except TypeError as error:
        raise ConfigError(f"make_fatigue({name!r}): invalid parameters {sorted(params)}: {error}.") from None
    raise ConfigError(f"make_fatigue: unknown fatigue model {name!r}; expected 'giat' or '3cc-r'.")
