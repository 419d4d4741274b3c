"""What both fatigue models share: the sampled activation history, the ODE integration over a
repetition (torchdiffeq) and the rest phase, and argument checks."""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torchdiffeq import odeint

from ...errors import ConfigError, MotionError
from ...shapes import broadcast_shapes


_GOLDEN_SECTION = (3.0 - math.sqrt(5.0)) / 2.0   # 0.381966...: see _FatigueModel.integrate
_ADAPTIVE_METHODS = frozenset({"dopri8", "dopri5", "bosh3", "fehlberg2", "adaptive_heun"})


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
        batch = torch.Size(broadcast_shapes(state0.shape[:state0.dim() - len(event)], activation.shape[:-2]))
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
