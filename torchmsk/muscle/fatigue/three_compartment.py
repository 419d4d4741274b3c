"""The three-compartment fatigue model with rest recovery, 3CC-r (Xia & Frey Law 2008; Looft et
al. 2018)."""
from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType

import torch
from torch import Tensor

from ...errors import ConfigError
from .base import _duration_tensor, _FatigueModel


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
