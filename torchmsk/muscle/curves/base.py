"""What every curve family shares: OpenSim's fixed-width pennation model, reading and validating the
per-muscle parameters, and the :class:`MuscleCurves` interface."""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ...errors import ConfigError, ModelError


#: OpenSim's default maximum pennation angle, acos(0.1) (84.26°), of Thelen2003 and Millard2012.
DEFAULT_MAXIMUM_PENNATION_ANGLE = math.acos(0.1)


def pennation_angle(l_M: Tensor, l0: Tensor, alpha0: Tensor, max_pennation: Tensor | float | None = None
                    ) -> Tensor:
    """Pennation angle α of a fibre of length ``l_M`` at constant fibre height ``l0·sin α0``.

    OpenSim's ``MuscleFixedWidthPennationModel::calcPennationAngle``: sin α = l0 sin α0 / l_M,
    saturated at ``max_pennation`` (OpenSim's ``maximum_pennation_angle``, acos(0.1) by default for
    Thelen2003/Millard2012; pass None for no limit, as DeGrooteFregly2016 does). Muscles with
    α0 = 0 stay at α = 0.

    Args: l_M, l0, alpha0 broadcastable tensors, typically ``(..., n_muscles)`` and ``(n_muscles,)``.
    Returns: α with the broadcast shape, radians.
    """
    sin_alpha = l0 * torch.sin(alpha0) / l_M
    if max_pennation is not None:
        sin_alpha = torch.minimum(sin_alpha, torch.sin(torch.as_tensor(max_pennation, dtype=sin_alpha.dtype,
                                                                        device=sin_alpha.device)))
    return torch.asin(sin_alpha)


def rigid_tendon_fiber_length(l_MT: Tensor, l_TS: Tensor, l0: Tensor, alpha0: Tensor) -> Tensor:
    """Fibre length of a musculotendon with an inextensible tendon: l_M = sqrt((l_MT − l_TS)² + (l0 sin α0)²).

    Eq. (1) with l_T = l_TS and constant fibre height (OpenSim's
    ``MuscleFixedWidthPennationModel::calcFiberLength``, used by
    ``calcInextensibleTendonActiveFiberForce`` in static optimisation). The matching pennation is
    cos α = (l_MT − l_TS) / l_M.

    Args: l_MT ``(..., n_muscles)``; l_TS, l0, alpha0 ``(n_muscles,)`` (or broadcastable).
    Returns: l_M ``(..., n_muscles)``.
    """
    along_tendon = l_MT - l_TS
    height = l0 * torch.sin(alpha0)
    return torch.sqrt(along_tendon * along_tendon + height * height)


# =================================================================================================
# Parameter reading and validation
# =================================================================================================
def _muscle_name(params: Mapping, index: int) -> str:
    return str(params.get("name", f"#{index}"))


def _read(params: Mapping, key: str, default: float | None, where: str) -> float | None:
    """A float parameter, or ``default`` when the key is missing (None stays None)."""
    value = params.get(key)
    if value is None:
        return default
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ModelError(f"{where}: <{key}> must be a number, got {value!r}; fix the value in the model "
                         f"file or parameter dict") from None


def _read_flag(params: Mapping, key: str, default: bool, where: str) -> bool:
    value = params.get(key)
    if value is None:
        return default
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("true", "1", "1.0"):
        return True
    if text in ("false", "0", "0.0"):
        return False
    raise ModelError(f"{where}: <{key}> must be true or false, got {value!r}")


def _require(ok: bool, where: str, key: str, value: float, expected: str) -> None:
    if not ok:
        raise ModelError(f"{where}: <{key}> = {value!r} but it must be {expected}; fix it in the model "
                         f"file or parameter dict")


def _check_params_list(params: Sequence[Mapping], family: str) -> None:
    if isinstance(params, Mapping) or not isinstance(params, Sequence):
        raise ConfigError(f"{family} curves need a list with one parameter dict per muscle, "
                          f"got {type(params).__name__}")
    if len(params) == 0:
        raise ConfigError(f"{family} curves need at least one muscle's parameter dict, got an empty list")
    for i, p in enumerate(params):
        if not isinstance(p, Mapping):
            raise ConfigError(f"{family} curves: muscle #{i} parameters must be a dict, got {type(p).__name__}")


# =================================================================================================
# Common interface
# =================================================================================================
class MuscleCurves(nn.Module):
    """The normalised curves of ``n_muscles`` muscles of one family (common interface).

    Buffers (shape ``(n_muscles,)``): ``max_contraction_velocity`` (l0/s) and
    ``maximum_pennation_angle`` (rad; π/2 where the family has no limit). Subclasses add their
    curve constants. All curve methods take and return ``(..., n_muscles)`` tensors.
    """

    family: str = ""
    #: True where f̃_V depends on activation (Thelen2003); the others ignore ``activation``.
    activation_dependent_force_velocity: bool = False

    def __init__(self, names: list[str], max_contraction_velocity: list[float],
                 maximum_pennation_angle: list[float]) -> None:
        super().__init__()
        self.muscle_names = list(names)
        self._buffer("max_contraction_velocity", max_contraction_velocity)
        self._buffer("maximum_pennation_angle", maximum_pennation_angle)

    # ---- helpers
    def _buffer(self, name: str, values) -> None:
        self.register_buffer(name, torch.as_tensor(np.asarray(values, dtype=np.float64)))

    @staticmethod
    def _like(buffer: Tensor, x: Tensor) -> Tensor:
        return buffer.to(dtype=x.dtype, device=x.device)

    @property
    def n_muscles(self) -> int:
        return len(self.muscle_names)

    def extra_repr(self) -> str:
        return f"family={self.family!r}, n_muscles={self.n_muscles}"

    def normalized_fiber_velocity(self, v_M: Tensor, l0: Tensor) -> Tensor:
        """ṽ_M = v_M / (max_contraction_velocity · l0); v_M (m/s) ``(..., n_muscles)``, l0 (m) ``(n_muscles,)``."""
        return v_M / (self._like(self.max_contraction_velocity, v_M) * l0)

    # ---- the curves (each family implements them)
    def tendon_force(self, strain: Tensor) -> Tensor:
        """f̃_T(ε): tendon force / F0 at tendon strain ε = l_T / l_TS − 1 (eq. 5)."""
        raise NotImplementedError

    def tendon_force_derivative(self, strain: Tensor) -> Tensor:
        """d f̃_T / dε."""
        raise NotImplementedError

    def tendon_strain(self, force: Tensor) -> Tensor:
        """The inverse of :meth:`tendon_force`: ε at normalised tendon force f̃_T (where it is invertible)."""
        raise NotImplementedError

    def active_force_length(self, l_norm: Tensor) -> Tensor:
        """f̃_L(l̃_M): active force–length multiplier at normalised fibre length (eq. 3)."""
        raise NotImplementedError

    def active_force_length_derivative(self, l_norm: Tensor) -> Tensor:
        """d f̃_L / d l̃_M."""
        raise NotImplementedError

    def passive_force_length(self, l_norm: Tensor) -> Tensor:
        """f̃_PE(l̃_M): passive fibre force / F0 (eq. 4)."""
        raise NotImplementedError

    def passive_force_length_derivative(self, l_norm: Tensor) -> Tensor:
        """d f̃_PE / d l̃_M."""
        raise NotImplementedError

    def force_velocity(self, v_norm: Tensor, activation: Tensor | float | None = None) -> Tensor:
        """f̃_V(ṽ_M): force–velocity multiplier at ṽ_M = v_M / v_max (negative = shortening) (eq. 3).

        ``activation`` (broadcastable to ``v_norm``; None means 1) matters only where
        :attr:`activation_dependent_force_velocity` is True.
        """
        raise NotImplementedError

    def force_velocity_derivative(self, v_norm: Tensor, activation: Tensor | float | None = None) -> Tensor:
        """d f̃_V / d ṽ_M."""
        raise NotImplementedError

    def force_velocity_inverse(self, f_v: Tensor, activation: Tensor | float | None = None) -> Tensor:
        """ṽ_M at force–velocity multiplier ``f_v`` (the inverse of :meth:`force_velocity`)."""
        raise NotImplementedError


def _activation_like(activation: Tensor | float | None, x: Tensor) -> Tensor:
    if activation is None:
        return torch.ones((), dtype=x.dtype, device=x.device)
    return torch.as_tensor(activation, dtype=x.dtype, device=x.device)
