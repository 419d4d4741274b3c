"""Normalised Hill-type muscle curves as torch modules (Komura et al. 2001, §5, eqs. 1–7).

The paper's muscle model (Delp et al.) needs four dimensionless curves, evaluated for every
muscle at every frame:

- the tendon force–strain curve        f̃_T(ε),   ε = (l_T − l_TS) / l_TS          (eq. 5)
- the active fibre force–length curve  f̃_L(l̃_M), l̃_M = l_M / l0                 (eq. 3)
- the passive fibre force–length curve f̃_PE(l̃_M)                                  (eq. 4)
- the force–velocity curve             f̃_V(ṽ_M), ṽ_M = v_M / v_max,
  v_max = max_contraction_velocity · l0 (OpenSim's max_contraction_velocity is in optimal
  fibre lengths per second; the paper uses 10 l0/s)                                  (eq. 3)

Three families are provided, each reproducing an OpenSim 4.6 muscle class:

- :class:`Thelen2003Curves` — ``Thelen2003Muscle``: exponential tendon toe and linear part,
  Gaussian active curve, exponential passive curve, and Thelen's force–velocity relation, which
  OpenSim defines as velocity-from-force (``calcdlceN``) with linear extrapolation beyond
  ``fv_linear_extrap_threshold``; its inverse is taken in closed form here.
- :class:`DeGrooteFregly2016Curves` — ``DeGrooteFregly2016Muscle`` (De Groote et al., Ann
  Biomed Eng 2016): smooth everywhere, so the default for gradient-based optimisation. By default
  OpenSim's constants (its refit of the published ones, so that f̃_L(1) = 1, f̃_V(0) = 1,
  f̃_V(−1) = 0, f̃_T(0) = 0); ``constants="published"`` gives the paper's supplement values.
- :class:`Millard2012Curves` — ``Millard2012EquilibriumMuscle``'s quintic Bézier curves
  (``ActiveForceLengthCurve``, ``FiberForceLengthCurve``, ``TendonForceLengthCurve``,
  ``ForceVelocityCurve``, ``ForceVelocityInverseCurve``), rebuilt from their parameters exactly as
  OpenSim's ``SmoothSegmentedFunctionFactory`` does (control points in numpy at construction),
  evaluated in torch by solving the Bézier parameter u(x) with a fixed number of vectorised
  bisection and Newton steps.

Every family is a :class:`MuscleCurves` (``torch.nn.Module``) with the same methods; per-muscle
constants are buffers of shape ``(n_muscles,)`` and every method takes tensors of shape
``(..., n_muscles)``, returns the same shape, and follows the input's dtype and device. Build one
with :func:`make_curves` from plain per-muscle parameter dicts keyed exactly like the OpenSim XML
elements (missing keys take OpenSim's class defaults).

Pennation follows OpenSim's ``MuscleFixedWidthPennationModel`` (constant fibre height
l0·sin α0): :func:`pennation_angle`, and the rigid-tendon fibre length
:func:`rigid_tendon_fiber_length` used by OpenSim's static optimisation.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ..errors import ConfigError, ModelError

__all__ = [
    "FAMILIES",
    "MuscleCurves",
    "Thelen2003Curves",
    "DeGrooteFregly2016Curves",
    "Millard2012Curves",
    "make_curves",
    "pennation_angle",
    "rigid_tendon_fiber_length",
]

#: OpenSim's default maximum pennation angle, acos(0.1) (84.26°), of Thelen2003 and Millard2012.
DEFAULT_MAXIMUM_PENNATION_ANGLE = math.acos(0.1)


# =================================================================================================
# Pennation (MuscleFixedWidthPennationModel)
# =================================================================================================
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


# =================================================================================================
# Thelen2003Muscle
# =================================================================================================
#: OpenSim 4.6 ``Thelen2003Muscle`` property defaults (constructProperties).
THELEN2003_DEFAULTS = {
    "FmaxTendonStrain": 0.04, "FmaxMuscleStrain": 0.6, "KshapeActive": 0.45, "KshapePassive": 5.0,
    "Af": 0.25, "Flen": 1.4, "fv_linear_extrap_threshold": 0.95,
    "maximum_pennation_angle": DEFAULT_MAXIMUM_PENNATION_ANGLE, "max_contraction_velocity": 10.0,
}
# Thelen's tendon toe: exponential up to force FTOE at strain eToe, with shape KTOE (OpenSim's
# calcfse uses the exact eToe = 99 e0 e³ / (166 e³ − 67) instead of the paper's rounded 0.609 e0).
_THELEN_KTOE = 3.0
_THELEN_FTOE = 33.0 / 100.0


class Thelen2003Curves(MuscleCurves):
    """OpenSim's ``Thelen2003Muscle`` curves (Thelen, J Biomech Eng 2003), per muscle.

    Parameters per muscle (XML element names): FmaxTendonStrain, FmaxMuscleStrain, KshapeActive,
    KshapePassive, Af, Flen, fv_linear_extrap_threshold, max_contraction_velocity,
    maximum_pennation_angle. Buffers hold each of them with shape ``(n_muscles,)``, plus the
    tendon's toe strain ``e_toe`` and linear stiffness ``k_lin``.

    Curves (OpenSim ``calcfse``, ``calcfal``, ``calcfpe``, ``calcdlceN``):

    - f̃_T(ε) = 0 (ε ≤ 0); F_toe (e^{3ε/ε_toe} − 1)/(e³ − 1) (0 < ε ≤ ε_toe); k_lin (ε − ε_toe) + F_toe.
    - f̃_L(l̃) = exp(−(l̃ − 1)² / KshapeActive).
    - f̃_PE(l̃) = (exp(KshapePassive (l̃ − 1)/FmaxMuscleStrain) − 1)/(exp(KshapePassive) − 1) for
      l̃ > 1, else 0.
    - Force–velocity: OpenSim defines ṽ from f̃_V (``calcdlceN``): with w = ṽ/(0.25 + 0.75 a),
      w = (f − 1)/(1 + f/Af) when shortening (0 < f ≤ 1), w = (f − 1)(Flen − 1)/((2 + 2/Af)(Flen − f))
      when lengthening (1 < f < thr·Flen), extended linearly for f ≤ 0 and f ≥ thr·Flen. That is
      :meth:`force_velocity_inverse`; :meth:`force_velocity` is its exact closed-form inverse (what
      OpenSim's Newton ``calcfvInv`` converges to, to 1e-6).
    """

    family = "thelen2003"
    activation_dependent_force_velocity = True

    def __init__(self, params: Sequence[Mapping]) -> None:
        _check_params_list(params, "Thelen2003")
        rows = [self._read_muscle(p, i) for i, p in enumerate(params)]
        names = [_muscle_name(p, i) for i, p in enumerate(params)]
        col = {k: [r[k] for r in rows] for k in THELEN2003_DEFAULTS}
        super().__init__(names, col["max_contraction_velocity"], col["maximum_pennation_angle"])
        for key in ("FmaxTendonStrain", "FmaxMuscleStrain", "KshapeActive", "KshapePassive", "Af", "Flen",
                    "fv_linear_extrap_threshold"):
            self._buffer(key, col[key])
        e0 = np.asarray(col["FmaxTendonStrain"])
        e3 = math.exp(3.0)
        e_toe = 99.0 * e0 * e3 / (166.0 * e3 - 67.0)
        self._buffer("e_toe", e_toe)
        self._buffer("k_lin", 0.67 / (e0 - e_toe))

    @staticmethod
    def _read_muscle(p: Mapping, i: int) -> dict:
        where = f"Thelen2003Muscle '{_muscle_name(p, i)}'"
        r = {k: _read(p, k, d, where) for k, d in THELEN2003_DEFAULTS.items()}
        for key in ("FmaxTendonStrain", "FmaxMuscleStrain", "KshapeActive", "KshapePassive", "Af",
                    "max_contraction_velocity"):
            _require(r[key] > 0, where, key, r[key], "> 0")
        _require(r["Flen"] > 1, where, "Flen", r["Flen"], "> 1 (the eccentric force asymptote)")
        thr = r["fv_linear_extrap_threshold"]
        # OpenSim's setter demands thr > 1/Flen; thr < 1 keeps the extrapolation point before the
        # eccentric asymptote f = Flen, where Thelen's curve is singular.
        _require(1.0 / r["Flen"] < thr < 1.0, where, "fv_linear_extrap_threshold", thr,
                 f"in (1/Flen, 1) = ({1.0 / r['Flen']:.6g}, 1)")
        mpa = r["maximum_pennation_angle"]
        _require(0 <= mpa <= math.pi / 2, where, "maximum_pennation_angle", mpa, "in [0, pi/2]")
        return r

    # ---- tendon
    def tendon_force(self, strain: Tensor) -> Tensor:
        e_toe, k_lin = self._like(self.e_toe, strain), self._like(self.k_lin, strain)
        toe_strain = strain.clamp(min=0.0)
        toe = _THELEN_FTOE / math.expm1(_THELEN_KTOE) * torch.expm1(_THELEN_KTOE * torch.minimum(toe_strain, e_toe)
                                                                      / e_toe)
        linear = k_lin * (strain - e_toe) + _THELEN_FTOE
        return torch.where(strain > e_toe, linear, toe)

    def tendon_force_derivative(self, strain: Tensor) -> Tensor:
        e_toe, k_lin = self._like(self.e_toe, strain), self._like(self.k_lin, strain)
        toe = (_THELEN_FTOE / math.expm1(_THELEN_KTOE) * (_THELEN_KTOE / e_toe)
               * torch.exp(_THELEN_KTOE * torch.minimum(strain, e_toe) / e_toe))
        return torch.where(strain > e_toe, k_lin.expand_as(toe), torch.where(strain > 0, toe, torch.zeros_like(toe)))

    def tendon_strain(self, force: Tensor) -> Tensor:
        """Inverse of f̃_T; forces ≤ 0 map to ε = 0 (the slack tendon is not invertible)."""
        e_toe, k_lin = self._like(self.e_toe, force), self._like(self.k_lin, force)
        toe_force = force.clamp(0.0, _THELEN_FTOE)
        toe = e_toe / _THELEN_KTOE * torch.log1p(toe_force * math.expm1(_THELEN_KTOE) / _THELEN_FTOE)
        linear = e_toe + (force - _THELEN_FTOE) / k_lin
        return torch.where(force > _THELEN_FTOE, linear, toe)

    # ---- fibre force-length
    def active_force_length(self, l_norm: Tensor) -> Tensor:
        k = self._like(self.KshapeActive, l_norm)
        return torch.exp(-(l_norm - 1.0) ** 2 / k)

    def active_force_length_derivative(self, l_norm: Tensor) -> Tensor:
        k = self._like(self.KshapeActive, l_norm)
        return -2.0 * (l_norm - 1.0) / k * torch.exp(-(l_norm - 1.0) ** 2 / k)

    def passive_force_length(self, l_norm: Tensor) -> Tensor:
        kpe, e0 = self._like(self.KshapePassive, l_norm), self._like(self.FmaxMuscleStrain, l_norm)
        return torch.expm1(kpe * (l_norm.clamp(min=1.0) - 1.0) / e0) / torch.expm1(kpe)

    def passive_force_length_derivative(self, l_norm: Tensor) -> Tensor:
        kpe, e0 = self._like(self.KshapePassive, l_norm), self._like(self.FmaxMuscleStrain, l_norm)
        d = kpe / e0 * torch.exp(kpe * (l_norm.clamp(min=1.0) - 1.0) / e0) / torch.expm1(kpe)
        return torch.where(l_norm > 1.0, d, torch.zeros_like(d))

    # ---- force-velocity
    def _fv_constants(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Af, Flen, c = 2 + 2/Af, f0 = thr·Flen, w0 = w(f0), s0 = dw/df(f0) (the eccentric extrapolation)."""
        af, flen = self._like(self.Af, x), self._like(self.Flen, x)
        c = 2.0 + 2.0 / af
        f0 = self._like(self.fv_linear_extrap_threshold, x) * flen
        w0 = (f0 - 1.0) * (flen - 1.0) / (c * (flen - f0))
        s0 = (flen - 1.0) ** 2 / (c * (flen - f0) ** 2)
        return af, flen, c, f0, w0, s0

    @staticmethod
    def _velocity_scale(activation: Tensor) -> Tensor:
        # Thelen 2003 eq. 6: the velocity scales with (0.25 + 0.75 a).
        return 0.25 + 0.75 * activation

    def force_velocity_inverse(self, f_v: Tensor, activation: Tensor | float | None = None) -> Tensor:
        """ṽ_M from f̃_V: OpenSim's ``calcdlceN(a, fal, a·fal·f_v)`` (independent of fal)."""
        af, flen, c, f0, w0, s0 = self._fv_constants(f_v)
        f_conc = f_v.clamp(0.0, 1.0)
        f_ecc = torch.minimum(f_v.clamp(min=1.0), f0)
        w = torch.where(
            f_v <= 0.0, -1.0 + (1.0 + 1.0 / af) * f_v,
            torch.where(f_v <= 1.0, (f_conc - 1.0) / (1.0 + f_conc / af),
                        torch.where(f_v < f0, (f_ecc - 1.0) * (flen - 1.0) / (c * (flen - f_ecc)),
                                    w0 + s0 * (f_v - f0))))
        return self._velocity_scale(_activation_like(activation, f_v)) * w

    def force_velocity(self, v_norm: Tensor, activation: Tensor | float | None = None) -> Tensor:
        af, flen, c, f0, w0, s0 = self._fv_constants(v_norm)
        w = v_norm / self._velocity_scale(_activation_like(activation, v_norm))
        w_conc = w.clamp(-1.0, 0.0)
        w_ecc = torch.minimum(w.clamp(min=0.0), w0)
        return torch.where(
            w <= -1.0, (w + 1.0) / (1.0 + 1.0 / af),
            torch.where(w <= 0.0, (1.0 + w_conc) / (1.0 - w_conc / af),
                        torch.where(w < w0, (w_ecc * c * flen + flen - 1.0) / (flen - 1.0 + w_ecc * c),
                                    f0 + (w - w0) / s0)))

    def force_velocity_derivative(self, v_norm: Tensor, activation: Tensor | float | None = None) -> Tensor:
        af, flen, c, f0, w0, s0 = self._fv_constants(v_norm)
        scale = self._velocity_scale(_activation_like(activation, v_norm))
        f = self.force_velocity(v_norm, activation)
        f_conc = f.clamp(0.0, 1.0)
        f_ecc = torch.minimum(f.clamp(min=1.0), f0)
        # dw/df of each branch of calcdlceN; the curve has a kink at f = 1 (isometric).
        dw_df = torch.where(
            f <= 0.0, (1.0 + 1.0 / af).expand_as(f),
            torch.where(f <= 1.0, (1.0 + 1.0 / af) / (1.0 + f_conc / af) ** 2,
                        torch.where(f < f0, (flen - 1.0) ** 2 / (c * (flen - f_ecc) ** 2), s0.expand_as(f))))
        return 1.0 / (scale * dw_df)


# =================================================================================================
# DeGrooteFregly2016Muscle
# =================================================================================================
#: OpenSim 4.6 ``DeGrooteFregly2016Muscle`` property defaults used by the curves.
DEGROOTE2016_DEFAULTS = {
    "active_force_width_scale": 1.0, "passive_fiber_strain_at_one_norm_force": 0.6,
    "tendon_strain_at_one_norm_force": 0.049, "max_contraction_velocity": 10.0,
}

# Curve constants: "opensim" = DeGrooteFregly2016Muscle.h (b11 and d1, d4 refit so that the curves
# pass through f_L(1) = 1, f_V(-1) = 0, f_V(0) = 1; tendon c2 = 1, c3 = 0.2 so that f_T(0) = 0;
# passive curve offset to be 0 at l~ = 0.2); "published" = De Groote et al. 2016 supplement.
_DEGROOTE_CONSTANTS = {
    "opensim": {
        "b": ((0.8150671134243542, 1.055033428970575, 0.162384573599574, 0.063303448465465),
              (0.433004984392647, 0.716775413397760, -0.029947116970696, 0.200356847296188),
              (0.1, 1.0, 0.353553390593274, 0.0)),
        "d": (-0.3211346127989808, -8.149, -0.374, 0.8825327733249912),
        "kPE": 4.0, "c": (0.200, 1.0, 0.200), "passive_zero_at": 0.2,
    },
    "published": {
        "b": ((0.815, 1.055, 0.162, 0.063), (0.433, 0.717, -0.030, 0.200), (0.100, 1.000, 0.354, 0.000)),
        "d": (-0.318, -8.149, -0.374, 0.886),
        "kPE": 4.0, "c": (0.200, 0.995, 0.250), "passive_zero_at": 1.0,
    },
}
_DEGROOTE_PUBLISHED_KT = 35.0


class DeGrooteFregly2016Curves(MuscleCurves):
    """De Groote et al. (2016) curves, as OpenSim's ``DeGrooteFregly2016Muscle`` (smooth everywhere).

    Parameters per muscle: active_force_width_scale (≥ 1), passive_fiber_strain_at_one_norm_force
    (e0 > 0), tendon_strain_at_one_norm_force (> 0), max_contraction_velocity,
    ignore_passive_fiber_force (f̃_PE ≡ 0 when true).

    - f̃_L(l̃) = Σ_{i=1..3} b1i exp(−½ (x − b2i)² / (b3i + b4i x)²), x = (l̃ − 1)/scale + 1.
    - f̃_PE(l̃) = (exp(kPE (l̃ − 1)/e0) − o)/(exp(kPE) − o), o = exp(kPE (l̃_0 − 1)/e0), with l̃_0 = 0.2
      (OpenSim: zero force at the minimum fibre length) or 1 (published).
    - f̃_V(ṽ) = d1 asinh(d2 ṽ + d3) + d4; its inverse ṽ = (sinh((f − d4)/d1) − d3)/d2.
    - f̃_T(ε) = c1 exp(kT (1 + ε − c2)) − c3 + shift.

    ``constants="opensim"`` (default) uses OpenSim 4.6's values (c2 = 1, c3 = 0.2,
    kT = ln((1 + c3)/c1)/ε₁ from tendon_strain_at_one_norm_force ε₁, shift = 0), which reproduce
    OpenSim to rounding. ``constants="published"`` uses the supplement's rounded b, d, c2 = 0.995,
    c3 = 0.250 and the passive curve through (1, 0). Its tendon stiffness is the paper's kT = 35
    (then shift = 0), unless a muscle's dict gives tendon_strain_at_one_norm_force ε₁: then
    kT = ln((1 + c3)/c1)/(1 + ε₁ − c2) and, as in De Groote's and Falisse's code (getShift), the
    curve is shifted by c1 (e^{35(1−c2)} − e^{kT(1−c2)}) so that f̃_T(0) stays that of kT = 35.
    """

    family = "degroote2016"

    def __init__(self, params: Sequence[Mapping], constants: str = "opensim") -> None:
        _check_params_list(params, "DeGrooteFregly2016")
        if constants not in _DEGROOTE_CONSTANTS:
            raise ConfigError(f"DeGrooteFregly2016 constants={constants!r} is unknown; use one of "
                              f"{sorted(_DEGROOTE_CONSTANTS)}")
        names = [_muscle_name(p, i) for i, p in enumerate(params)]
        rows = [self._read_muscle(p, i) for i, p in enumerate(params)]
        col = {key: [r[key] for r in rows] for key in DEGROOTE2016_DEFAULTS}
        super().__init__(names, col["max_contraction_velocity"], [math.pi / 2] * len(rows))
        self.constants = constants
        k = _DEGROOTE_CONSTANTS[constants]
        self._b, self._d, self._c, self._kpe = k["b"], k["d"], k["c"], k["kPE"]
        self._passive_zero_at = k["passive_zero_at"]
        self._buffer("active_force_width_scale", col["active_force_width_scale"])
        self._buffer("passive_fiber_strain_at_one_norm_force", col["passive_fiber_strain_at_one_norm_force"])
        # OpenSim's ignore_passive_fiber_force makes f_PE (and its derivative) identically 0.
        self._buffer("passive_on", [0.0 if _read_flag(p, "ignore_passive_fiber_force", False,
                                                      f"DeGrooteFregly2016Muscle '{n}'") else 1.0
                                    for p, n in zip(params, names)])
        given = [p.get("tendon_strain_at_one_norm_force") is not None for p in params]
        k_t = [self._tendon_stiffness(e, g) for e, g in zip(col["tendon_strain_at_one_norm_force"], given)]
        self._buffer("kT", k_t)
        self._buffer("tendon_shift", [self._tendon_shift(kt) for kt in k_t])

    def _tendon_stiffness(self, strain_at_one: float, given: bool) -> float:
        """kT with f_T(strain_at_one) = 1 (before the shift); the published curve keeps kT = 35 by default."""
        c1, c2, c3 = self._c
        if self.constants == "published" and not given:
            return _DEGROOTE_PUBLISHED_KT
        return math.log((1.0 + c3) / c1) / (1.0 + strain_at_one - c2)

    def _tendon_shift(self, k_t: float) -> float:
        """De Groote/Falisse's getShift: keeps f_T at zero strain equal to the kT = 35 curve's (published)."""
        if self.constants == "opensim":
            return 0.0
        c1, c2, _ = self._c
        return c1 * (math.exp(_DEGROOTE_PUBLISHED_KT * (1.0 - c2)) - math.exp(k_t * (1.0 - c2)))

    @staticmethod
    def _read_muscle(p: Mapping, i: int) -> dict:
        where = f"DeGrooteFregly2016Muscle '{_muscle_name(p, i)}'"
        r = {key: _read(p, key, d, where) for key, d in DEGROOTE2016_DEFAULTS.items()}
        _require(r["active_force_width_scale"] >= 1, where, "active_force_width_scale",
                 r["active_force_width_scale"], ">= 1")
        for key in ("passive_fiber_strain_at_one_norm_force", "tendon_strain_at_one_norm_force",
                    "max_contraction_velocity"):
            _require(r[key] > 0, where, key, r[key], "> 0")
        return r

    def extra_repr(self) -> str:
        return super().extra_repr() + f", constants={self.constants!r}"

    # ---- tendon
    def tendon_force(self, strain: Tensor) -> Tensor:
        c1, c2, c3 = self._c
        k_t, shift = self._like(self.kT, strain), self._like(self.tendon_shift, strain)
        return c1 * torch.exp(k_t * (1.0 + strain - c2)) - c3 + shift

    def tendon_force_derivative(self, strain: Tensor) -> Tensor:
        c1, c2, _ = self._c
        k_t = self._like(self.kT, strain)
        return c1 * k_t * torch.exp(k_t * (1.0 + strain - c2))

    def tendon_strain(self, force: Tensor) -> Tensor:
        """OpenSim's ``calcTendonForceLengthInverseCurve`` minus 1 (defined for f̃_T > shift − c3)."""
        c1, c2, c3 = self._c
        k_t, shift = self._like(self.kT, force), self._like(self.tendon_shift, force)
        return torch.log((force + c3 - shift) / c1) / k_t + c2 - 1.0

    # ---- fibre force-length
    def _scaled_length(self, l_norm: Tensor) -> tuple[Tensor, Tensor]:
        scale = self._like(self.active_force_width_scale, l_norm)
        return (l_norm - 1.0) / scale + 1.0, scale

    def active_force_length(self, l_norm: Tensor) -> Tensor:
        x, _ = self._scaled_length(l_norm)
        out = torch.zeros_like(x)
        for b1, b2, b3, b4 in self._b:
            out = out + b1 * torch.exp(-0.5 * (x - b2) ** 2 / (b3 + b4 * x) ** 2)
        return out

    def active_force_length_derivative(self, l_norm: Tensor) -> Tensor:
        x, scale = self._scaled_length(l_norm)
        out = torch.zeros_like(x)
        for b1, b2, b3, b4 in self._b:
            den = b3 + b4 * x
            out = out + b1 * torch.exp(-0.5 * (x - b2) ** 2 / den ** 2) * (b2 - x) * (b3 + b2 * b4) / den ** 3
        return out / scale

    def _passive_offset(self, x: Tensor) -> tuple[Tensor, Tensor]:
        e0 = self._like(self.passive_fiber_strain_at_one_norm_force, x)
        return e0, torch.exp(self._kpe * (self._passive_zero_at - 1.0) / e0)

    def passive_force_length(self, l_norm: Tensor) -> Tensor:
        e0, offset = self._passive_offset(l_norm)
        on = self._like(self.passive_on, l_norm)
        return on * (torch.exp(self._kpe * (l_norm - 1.0) / e0) - offset) / (math.exp(self._kpe) - offset)

    def passive_force_length_derivative(self, l_norm: Tensor) -> Tensor:
        e0, offset = self._passive_offset(l_norm)
        on = self._like(self.passive_on, l_norm)
        return on * self._kpe / e0 * torch.exp(self._kpe * (l_norm - 1.0) / e0) / (math.exp(self._kpe) - offset)

    # ---- force-velocity (activation-independent)
    def force_velocity(self, v_norm: Tensor, activation: Tensor | float | None = None) -> Tensor:
        d1, d2, d3, d4 = self._d
        return d1 * torch.asinh(d2 * v_norm + d3) + d4

    def force_velocity_derivative(self, v_norm: Tensor, activation: Tensor | float | None = None) -> Tensor:
        d1, d2, d3, _ = self._d
        t = d2 * v_norm + d3
        return d1 * d2 / torch.sqrt(t * t + 1.0)

    def force_velocity_inverse(self, f_v: Tensor, activation: Tensor | float | None = None) -> Tensor:
        d1, d2, d3, d4 = self._d
        return (torch.sinh((f_v - d4) / d1) - d3) / d2


# =================================================================================================
# Quintic Bézier smooth segmented functions (OpenSim SmoothSegmentedFunction)
# =================================================================================================
_SQRT_EPS = math.sqrt(np.finfo(float).eps)
# Power-basis coefficients of the Bernstein basis of degree 5: a = _BEZIER_TO_POWER @ p.
_BEZIER_TO_POWER = np.array([[math.comb(5, i) * math.comb(5 - i, k - i) * (-1) ** (k - i) if k >= i else 0.0
                              for i in range(6)] for k in range(6)], dtype=np.float64)


def _scale_curviness(curviness: float) -> float:
    # SmoothSegmentedFunctionFactory::scaleCurviness
    return 0.1 + 0.8 * curviness


def _corner(x0: float, y0: float, dydx0: float, x1: float, y1: float, dydx1: float, c: float,
            where: str) -> tuple[list[float], list[float]]:
    """The 6 control points of a C-shaped quintic Bézier corner from (x0, y0) with slope dydx0 to
    (x1, y1) with slope dydx1 (SegmentedQuinticBezierToolkit::calcQuinticBezierCornerControlPoints)."""
    if abs(dydx0 - dydx1) > _SQRT_EPS:
        xc = (y1 - y0 - x1 * dydx1 + x0 * dydx0) / (dydx0 - dydx1)
    else:
        xc = 0.5 * (x1 + x0)
    yc = (xc - x1) * dydx1 + y1
    a = (xc - x0) ** 2 + (yc - y0) ** 2
    b = (xc - x1) ** 2 + (yc - y1) ** 2
    d = (x1 - x0) ** 2 + (y1 - y0) ** 2
    if not (d > a and d > b):
        raise ModelError(f"{where}: the curve parameters do not form a C-shaped Bezier corner between "
                         f"({x0:.6g}, {y0:.6g}) and ({x1:.6g}, {y1:.6g}); use OpenSim-valid parameter values")
    x0m, y0m = x0 + c * (xc - x0), y0 + c * (yc - y0)
    x1m, y1m = x1 + c * (xc - x1), y1 + c * (yc - y1)
    return [x0, x0m, x0m, x1m, x1m, x1], [y0, y0m, y0m, y1m, y1m, y1]


class _BezierSpec:
    """One muscle's curve: control points (n_segments, 6) and the linear extrapolation outside."""

    def __init__(self, corners: list[tuple[list[float], list[float]]], x0: float, x1: float, y0: float,
                 y1: float, dydx0: float, dydx1: float) -> None:
        self.px = np.array([c[0] for c in corners], dtype=np.float64)
        self.py = np.array([c[1] for c in corners], dtype=np.float64)
        self.ends = (x0, x1, y0, y1, dydx0, dydx1)

    def swapped(self) -> _BezierSpec:
        """The inverse function x(y): the same control points with x and y exchanged; an end slope
        of 0 becomes a held (constant) end, since the inverse has no slope there."""
        x0, x1, y0, y1, s0, s1 = self.ends
        spec = _BezierSpec([], y0, y1, x0, x1, 1.0 / s0 if s0 != 0 else 0.0, 1.0 / s1 if s1 != 0 else 0.0)
        spec.px, spec.py = self.py.copy(), self.px.copy()
        return spec


class _SegmentedQuinticBezier(nn.Module):
    """Per-muscle quintic Bézier spline y(x), evaluated batched over ``(..., n_muscles)``.

    Buffers: ``ax``, ``ay`` (6, n_muscles·n_segments) power-basis coefficients of x(u) and y(u)
    (coefficient k of muscle m's segment s at column m·n_segments + s); ``starts``
    (n_muscles, n_segments) the first x of each segment; ``ends`` (6, n_muscles) = x0, x1, y0, y1,
    dydx0, dydx1. Inside [x0, x1] the segment's u is solved from x(u) = x by bisection then Newton
    (no graph), then two differentiable Newton steps restore exact first and second derivatives
    through autograd; outside, y is linear (SmoothSegmentedFunction).
    """

    # 16 bisections bracket u to 1.5e-5, so that Newton converges even next to an inverse curve's
    # end (a near-triple root, where it gains only a factor 2/3 per step until close).
    BISECTION_STEPS = 16
    NEWTON_STEPS = 5

    def __init__(self, specs: list[_BezierSpec]) -> None:
        super().__init__()
        n_seg = {s.px.shape[0] for s in specs}
        assert len(n_seg) == 1, "all muscles' curves of one kind have the same number of segments"
        self.n_segments = n_seg.pop()
        px = np.stack([s.px for s in specs])
        py = np.stack([s.py for s in specs])
        # Coefficient-major layout: each gathered coefficient is a contiguous (..., n_muscles) tensor.
        self.register_buffer("ax", torch.as_tensor((px @ _BEZIER_TO_POWER.T).reshape(-1, 6).T.copy()))
        self.register_buffer("ay", torch.as_tensor((py @ _BEZIER_TO_POWER.T).reshape(-1, 6).T.copy()))
        self.register_buffer("starts", torch.as_tensor(px[:, :, 0].copy()))
        self.register_buffer("ends", torch.as_tensor(np.array([s.ends for s in specs], dtype=np.float64).T.copy()))

    @staticmethod
    def _poly(a: Tensor, u: Tensor) -> Tensor:
        out = a[5]
        for k in (4, 3, 2, 1, 0):
            out = out * u + a[k]
        return out

    @staticmethod
    def _poly_du(a: Tensor, u: Tensor) -> Tensor:
        out = 5.0 * a[5]
        for k in (4, 3, 2, 1):
            out = out * u + k * a[k]
        return out

    def _segment_coefficients(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The power-basis coefficients ``(6, ..., n_muscles)`` of the segment holding each x."""
        starts = self.starts.to(dtype=x.dtype, device=x.device)
        segment = (x.unsqueeze(-1) >= starts[:, 1:]).sum(-1)  # (..., n_muscles)
        column = segment + self.n_segments * torch.arange(x.shape[-1], device=x.device)
        ax = self.ax.to(dtype=x.dtype, device=x.device)[:, column]
        ay = self.ay.to(dtype=x.dtype, device=x.device)[:, column]
        return ax, ay

    def _solve_u(self, ax: Tensor, x: Tensor) -> Tensor:
        with torch.no_grad():
            xd = x.detach()
            u = torch.full_like(xd, 0.5)
            step = 0.25
            for _ in range(self.BISECTION_STEPS):  # x(u) increases on every segment
                u = u + torch.where(self._poly(ax, u) < xd, step, -step)
                step *= 0.5
            for _ in range(self.NEWTON_STEPS):
                u = (u - (self._poly(ax, u) - xd) / self._poly_du(ax, u)).clamp(0.0, 1.0)
        for _ in range(2):  # differentiable: du/dx = 1/x'(u) and d2u/dx2 exact at convergence
            u = u - (self._poly(ax, u) - x) / self._poly_du(ax, u)
        return u

    @staticmethod
    def _inside(x: Tensor, x0: Tensor, x1: Tensor) -> Tensor:
        # torch.where rather than min/max, whose gradient is halved at x == x0 or x1.
        return torch.where(x < x0, x0, torch.where(x > x1, x1, x))

    def _end(self, i: int, x: Tensor) -> Tensor:
        return self.ends[i].to(dtype=x.dtype, device=x.device)

    def forward(self, x: Tensor) -> Tensor:
        """y(x), ``(..., n_muscles)``."""
        x0, x1, y0, y1, s0, s1 = (self._end(i, x) for i in range(6))
        inside = self._inside(x, x0, x1)
        ax, ay = self._segment_coefficients(inside)
        y = self._poly(ay, self._solve_u(ax, inside))
        # The ends themselves take the linear branch: exact y0, y1 there, where an inverse curve
        # (whose end slope was 0) has a triple root in u that Newton would approach only linearly.
        return torch.where(x <= x0, y0 + s0 * (x - x0), torch.where(x >= x1, y1 + s1 * (x - x1), y))

    def derivative(self, x: Tensor) -> Tensor:
        """dy/dx = y'(u)/x'(u) inside, the end slopes outside; ``(..., n_muscles)``."""
        x0, x1, _, _, s0, s1 = (self._end(i, x) for i in range(6))
        inside = self._inside(x, x0, x1)
        ax, ay = self._segment_coefficients(inside)
        u = self._solve_u(ax, inside)
        d = self._poly_du(ay, u) / self._poly_du(ax, u)
        return torch.where(x <= x0, s0.expand_as(d), torch.where(x >= x1, s1.expand_as(d), d))


# =================================================================================================
# Millard2012EquilibriumMuscle
# =================================================================================================
#: OpenSim 4.6 curve property defaults (ActiveForceLengthCurve, ForceVelocityCurve,
#: ForceVelocityInverseCurve, FiberForceLengthCurve, TendonForceLengthCurve); None = optional.
MILLARD2012_CURVE_DEFAULTS = {
    "ActiveForceLengthCurve": {
        "min_norm_active_fiber_length": 0.47 - 0.0259, "transition_norm_fiber_length": 0.73,
        "max_norm_active_fiber_length": 1.8123, "shallow_ascending_slope": 0.8616, "minimum_value": 0.1},
    "ForceVelocityCurve": {
        "concentric_slope_at_vmax": 0.0, "concentric_slope_near_vmax": 0.25, "isometric_slope": 5.0,
        "eccentric_slope_at_vmax": 0.0, "eccentric_slope_near_vmax": 0.15,
        "max_eccentric_velocity_force_multiplier": 1.4, "concentric_curviness": 0.6, "eccentric_curviness": 0.9},
    "ForceVelocityInverseCurve": {
        "concentric_slope_at_vmax": 0.1, "concentric_slope_near_vmax": 0.25, "isometric_slope": 5.0,
        "eccentric_slope_at_vmax": 0.1, "eccentric_slope_near_vmax": 0.15,
        "max_eccentric_velocity_force_multiplier": 1.4, "concentric_curviness": 0.6, "eccentric_curviness": 0.9},
    "FiberForceLengthCurve": {
        "strain_at_zero_force": 0.0, "strain_at_one_norm_force": 0.7, "stiffness_at_low_force": None,
        "stiffness_at_one_norm_force": None, "curviness": None},
    "TendonForceLengthCurve": {
        "strain_at_one_norm_force": 0.049, "stiffness_at_one_norm_force": None, "norm_force_at_toe_end": None,
        "curviness": None},
}
MILLARD2012_DEFAULTS = {"max_contraction_velocity": 10.0, "maximum_pennation_angle": DEFAULT_MAXIMUM_PENNATION_ANGLE,
                        "fiber_damping": 0.1}
# An undamped Millard muscle with an elastic tendon needs f_L > 0 and an invertible f_V: OpenSim 4.6
# then raises these settings to at least these values when the system is initialised (measured
# with its API: minimum_value 0 -> 0.1, concentric 0.05 -> 0.125 and 0.2 stays, eccentric 0 -> 0.075).
_MILLARD_UNDAMPED_MINIMA = {("ActiveForceLengthCurve", "minimum_value"): 0.1,
                            ("ForceVelocityCurve", "concentric_slope_at_vmax"): 0.125,
                            ("ForceVelocityCurve", "eccentric_slope_at_vmax"): 0.075}


def _curve_params(p: Mapping, curve: str, where: str, undamped: bool = False) -> dict:
    nested = p.get(curve) or {}
    if not isinstance(nested, Mapping):
        raise ModelError(f"{where}: <{curve}> must be a dict of its XML elements, got {type(nested).__name__}")
    cwhere = f"{where} <{curve}>"
    q = {k: _read(nested, k, d, cwhere) for k, d in MILLARD2012_CURVE_DEFAULTS[curve].items()}
    if undamped:
        for (c, key), minimum in _MILLARD_UNDAMPED_MINIMA.items():
            if c == curve:
                q[key] = max(q[key], minimum)
    return q


def _millard_active_force_length(q: dict, where: str) -> _BezierSpec:
    """ActiveForceLengthCurve: SmoothSegmentedFunctionFactory::createFiberActiveForceLengthCurve (5 corners)."""
    x0, x1 = q["min_norm_active_fiber_length"], q["transition_norm_fiber_length"]
    x2, x3 = 1.0, q["max_norm_active_fiber_length"]
    ylow, dydx = q["minimum_value"], q["shallow_ascending_slope"]
    _require(x0 >= 0, where, "min_norm_active_fiber_length", x0, ">= 0")
    _require(x1 > x0 + _SQRT_EPS, where, "transition_norm_fiber_length", x1, "> min_norm_active_fiber_length")
    _require(x2 > x1 + _SQRT_EPS, where, "transition_norm_fiber_length", x1, "< 1")
    _require(x3 > x2 + _SQRT_EPS, where, "max_norm_active_fiber_length", x3, "> 1")
    _require(ylow >= 0, where, "minimum_value", ylow, ">= 0")
    _require(0 <= dydx < (1 - ylow) / (x2 - x1), where, "shallow_ascending_slope", dydx,
             f"in [0, (1 - minimum_value)/(1 - transition_norm_fiber_length)) = [0, {(1 - ylow) / (x2 - x1):.6g})")
    c = _scale_curviness(1.0)
    x_delta = 0.05 * x2  # the shoulder's half width (the factory widens Gollapudi & Lin's 0.0259)
    xs = x2 - x_delta
    y0, dydx0 = 0.0, 0.0
    y1 = 1.0 - dydx * (xs - x1)
    dydx01 = 1.25 * (y1 - y0) / (x1 - x0)
    x01, y01 = x0 + 0.5 * (x1 - x0), y0 + 0.5 * (y1 - y0)
    x1s, y1s, dydx1s = x1 + 0.5 * (xs - x1), y1 + 0.5 * (1.0 - y1), dydx
    y2, dydx2, y3, dydx3 = 1.0, 0.0, 0.0, 0.0
    x23, y23 = (x2 + x_delta) + 0.5 * (x3 - (x2 + x_delta)), y2 + 0.5 * (y3 - y2)
    dydx23 = (y3 - y2) / ((x3 - x_delta) - (x2 + x_delta))
    corners = [_corner(x0, ylow, dydx0, x01, y01, dydx01, c, where),
               _corner(x01, y01, dydx01, x1s, y1s, dydx1s, c, where),
               _corner(x1s, y1s, dydx1s, x2, y2, dydx2, c, where),
               _corner(x2, y2, dydx2, x23, y23, dydx23, c, where),
               _corner(x23, y23, dydx23, x3, ylow, dydx3, c, where)]
    return _BezierSpec(corners, x0, x3, ylow, ylow, 0.0, 0.0)


def _millard_force_velocity(q: dict, where: str, inverse_curve: bool) -> _BezierSpec:
    """ForceVelocityCurve / ForceVelocityInverseCurve: createFiberForceVelocity(Inverse)Curve (4 corners)."""
    fmax = q["max_eccentric_velocity_force_multiplier"]
    dydx_c, dydx_near_c = q["concentric_slope_at_vmax"], q["concentric_slope_near_vmax"]
    dydx_iso = q["isometric_slope"]
    dydx_e, dydx_near_e = q["eccentric_slope_at_vmax"], q["eccentric_slope_near_vmax"]
    c_conc, c_ecc = q["concentric_curviness"], q["eccentric_curviness"]
    low = _SQRT_EPS if inverse_curve else 0.0  # the inverse curve needs non-zero end slopes
    _require(fmax > 1, where, "max_eccentric_velocity_force_multiplier", fmax, "> 1")
    _require(low <= dydx_c < 1 and (dydx_c > 0 or not inverse_curve), where, "concentric_slope_at_vmax", dydx_c,
             "in (0, 1)" if inverse_curve else "in [0, 1)")
    _require(dydx_c < dydx_near_c <= 1, where, "concentric_slope_near_vmax", dydx_near_c,
             "in (concentric_slope_at_vmax, 1]")
    _require(dydx_iso > 1, where, "isometric_slope", dydx_iso, "> 1")
    _require(low <= dydx_e < fmax - 1 and (dydx_e > 0 or not inverse_curve), where, "eccentric_slope_at_vmax",
             dydx_e, f"in ({'0' if inverse_curve else '[0'}, max_eccentric_velocity_force_multiplier - 1)")
    _require(dydx_e <= dydx_near_e < fmax - 1, where, "eccentric_slope_near_vmax", dydx_near_e,
             "in [eccentric_slope_at_vmax, max_eccentric_velocity_force_multiplier - 1)")
    for key, value in (("concentric_curviness", c_conc), ("eccentric_curviness", c_ecc)):
        _require(0 <= value <= 1, where, key, value, "in [0, 1]")
    cc, ce = _scale_curviness(c_conc), _scale_curviness(c_ecc)
    x_c, y_c, x_iso, y_iso, x_e, y_e = -1.0, 0.0, 0.0, 1.0, 1.0, fmax
    x_near_c = -0.9
    y_near_c = y_c + 0.5 * dydx_near_c * (x_near_c - x_c) + 0.5 * dydx_c * (x_near_c - x_c)
    x_near_e = 0.9
    y_near_e = y_e + 0.5 * dydx_near_e * (x_near_e - x_e) + 0.5 * dydx_e * (x_near_e - x_e)
    corners = [_corner(x_c, y_c, dydx_c, x_near_c, y_near_c, dydx_near_c, cc, where),
               _corner(x_near_c, y_near_c, dydx_near_c, x_iso, y_iso, dydx_iso, cc, where),
               _corner(x_iso, y_iso, dydx_iso, x_near_e, y_near_e, dydx_near_e, ce, where),
               _corner(x_near_e, y_near_e, dydx_near_e, x_e, y_e, dydx_e, ce, where)]
    return _BezierSpec(corners, x_c, x_e, y_c, y_e, dydx_c, dydx_e)


def _millard_fiber_force_length(q: dict, where: str) -> _BezierSpec:
    """FiberForceLengthCurve: createFiberForceLengthCurve (2 corners), OpenSim's fitted defaults when
    stiffness_at_low_force, stiffness_at_one_norm_force and curviness are all omitted."""
    e_zero, e_iso = q["strain_at_zero_force"], q["strain_at_one_norm_force"]
    optional = (q["stiffness_at_low_force"], q["stiffness_at_one_norm_force"], q["curviness"])
    _require(e_iso > e_zero, where, "strain_at_one_norm_force", e_iso, "> strain_at_zero_force")
    if all(v is None for v in optional):
        k_low, k_iso, curviness = 0.2, 2.0 / (e_iso - e_zero), 0.75
    elif any(v is None for v in optional):
        raise ModelError(f"{where}: stiffness_at_low_force, stiffness_at_one_norm_force and curviness must be "
                         f"given all together or not at all (as in OpenSim); got {optional}")
    else:
        k_low, k_iso, curviness = optional
    _require(k_iso > 1.0 / (e_iso - e_zero), where, "stiffness_at_one_norm_force", k_iso,
             f"> 1/(strain_at_one_norm_force - strain_at_zero_force) = {1.0 / (e_iso - e_zero):.6g}")
    _require(0 < k_low < 1.0 / (e_iso - e_zero), where, "stiffness_at_low_force", k_low,
             f"in (0, {1.0 / (e_iso - e_zero):.6g})")
    _require(0 <= curviness <= 1, where, "curviness", curviness, "in [0, 1]")
    c = _scale_curviness(curviness)
    x_zero, y_zero, x_iso, y_iso = 1.0 + e_zero, 0.0, 1.0 + e_iso, 1.0
    delta_x = min(0.1 * (1.0 / k_iso), 0.1 * (x_iso - x_zero))
    x_low = x_zero + delta_x
    x_foot = x_zero + 0.5 * (x_low - x_zero)
    y_low = 0.0 + k_low * (x_low - x_foot)
    corners = [_corner(x_zero, y_zero, 0.0, x_low, y_low, k_low, c, where),
               _corner(x_low, y_low, k_low, x_iso, y_iso, k_iso, c, where)]
    return _BezierSpec(corners, x_zero, x_iso, y_zero, y_iso, 0.0, k_iso)


def _millard_tendon_force_length(q: dict, where: str) -> _BezierSpec:
    """TendonForceLengthCurve: createTendonForceLengthCurve (2 corners, linear beyond the toe), with
    OpenSim's fitted defaults (k = 1.375/e0, toe force 2/3, curviness 0.5) when the optional
    stiffness_at_one_norm_force, norm_force_at_toe_end and curviness are all omitted."""
    e_iso = q["strain_at_one_norm_force"]
    optional = (q["stiffness_at_one_norm_force"], q["norm_force_at_toe_end"], q["curviness"])
    _require(e_iso > 0, where, "strain_at_one_norm_force", e_iso, "> 0")
    if all(v is None for v in optional):
        k_iso, f_toe, curviness = 1.375 / e_iso, 2.0 / 3.0, 0.5
    elif any(v is None for v in optional):
        raise ModelError(f"{where}: stiffness_at_one_norm_force, norm_force_at_toe_end and curviness must be "
                         f"given all together or not at all (as in OpenSim); got {optional}")
    else:
        k_iso, f_toe, curviness = optional
    _require(0 < f_toe < 1, where, "norm_force_at_toe_end", f_toe, "in (0, 1)")
    _require(k_iso > 1.0 / e_iso, where, "stiffness_at_one_norm_force", k_iso,
             f"> 1/strain_at_one_norm_force = {1.0 / e_iso:.6g}")
    _require(0 <= curviness <= 1, where, "curviness", curviness, "in [0, 1]")
    c = _scale_curviness(curviness)
    x0, y0, dydx0 = 1.0, 0.0, 0.0
    x_iso, y_iso = 1.0 + e_iso, 1.0
    y_toe = f_toe
    x_toe = (y_toe - 1.0) / k_iso + x_iso
    x_foot, y_foot = 1.0 + (x_toe - 1.0) / 10.0, 0.0
    y_toe_mid = 0.5 * y_toe
    x_toe_mid = (y_toe_mid - y_iso) / k_iso + x_iso
    dydx_toe_mid = (y_toe_mid - y_foot) / (x_toe_mid - x_foot)
    x_toe_ctrl = x_foot + 0.5 * (x_toe_mid - x_foot)
    y_toe_ctrl = y_foot + dydx_toe_mid * (x_toe_ctrl - x_foot)
    corners = [_corner(x0, y0, dydx0, x_toe_ctrl, y_toe_ctrl, dydx_toe_mid, c, where),
               _corner(x_toe_ctrl, y_toe_ctrl, dydx_toe_mid, x_toe, y_toe, k_iso, c, where)]
    return _BezierSpec(corners, x0, x_toe, y0, y_toe, dydx0, k_iso)


class Millard2012Curves(MuscleCurves):
    """OpenSim's ``Millard2012EquilibriumMuscle`` curves (Millard et al., J Biomech Eng 2013), exactly.

    Each muscle's dict holds the nested curve elements as dicts of their XML elements, e.g.
    ``{"ActiveForceLengthCurve": {"minimum_value": 0.0}, "ForceVelocityCurve": {...},
    "FiberForceLengthCurve": {...}, "TendonForceLengthCurve": {...}, "max_contraction_velocity": 10}``;
    missing curves and keys take OpenSim's defaults (the optional fibre/tendon curve keys fall back
    to OpenSim's fitted values only when all of a curve's optional keys are missing). With
    ``fiber_damping`` = 0 (default 0.1) and a compliant tendon (``ignore_tendon_compliance`` false),
    OpenSim raises ``minimum_value`` to ≥ 0.1 and the FV end slopes to ≥ 0.125 (concentric) and
    ≥ 0.075 (eccentric); so do these curves. An optional
    ``"ForceVelocityInverseCurve"`` dict makes :meth:`force_velocity_inverse` use that OpenSim curve;
    without it the inverse is the exact inverse of the muscle's ``ForceVelocityCurve`` (the same
    Bézier control points with axes exchanged), held at ṽ = ∓1 beyond [0, fmax] where an end slope
    is 0.

    Submodules ``active``, ``passive``, ``tendon``, ``fv``, ``fv_inverse``, ``tendon_inverse`` are
    :class:`_SegmentedQuinticBezier` splines whose coefficient buffers are ``(6, n_muscles·n_seg)``.
    """

    family = "millard2012"

    def __init__(self, params: Sequence[Mapping]) -> None:
        _check_params_list(params, "Millard2012")
        names = [_muscle_name(p, i) for i, p in enumerate(params)]
        muscles = [self._read_muscle(p, name) for p, name in zip(params, names)]
        super().__init__(names, [m["max_contraction_velocity"] for m in muscles],
                         [m["maximum_pennation_angle"] for m in muscles])
        self.active = _SegmentedQuinticBezier([m["active"] for m in muscles])
        self.passive = _SegmentedQuinticBezier([m["passive"] for m in muscles])
        self.tendon = _SegmentedQuinticBezier([m["tendon"] for m in muscles])
        self.tendon_inverse = _SegmentedQuinticBezier([m["tendon"].swapped() for m in muscles])
        self.fv = _SegmentedQuinticBezier([m["fv"] for m in muscles])
        self.fv_inverse = _SegmentedQuinticBezier([m["fv_inverse"] for m in muscles])

    @staticmethod
    def _read_muscle(p: Mapping, name: str) -> dict:
        """One muscle's scalars and curve control points."""
        where = f"Millard2012EquilibriumMuscle '{name}'"
        out = {k: _read(p, k, d, where) for k, d in MILLARD2012_DEFAULTS.items()}
        _require(out["max_contraction_velocity"] > 0, where, "max_contraction_velocity",
                 out["max_contraction_velocity"], "> 0")
        _require(0 <= out["maximum_pennation_angle"] <= math.pi / 2, where, "maximum_pennation_angle",
                 out["maximum_pennation_angle"], "in [0, pi/2]")
        _require(out["fiber_damping"] >= 0, where, "fiber_damping", out["fiber_damping"], ">= 0")
        undamped = out["fiber_damping"] == 0 and not _read_flag(p, "ignore_tendon_compliance", False, where)

        def curve(kind: str, raise_minima: bool = False) -> tuple[dict, str]:
            return _curve_params(p, kind, where, raise_minima), f"{where} <{kind}>"

        out["active"] = _millard_active_force_length(*curve("ActiveForceLengthCurve", undamped))
        out["passive"] = _millard_fiber_force_length(*curve("FiberForceLengthCurve"))
        out["tendon"] = _millard_tendon_force_length(*curve("TendonForceLengthCurve"))
        out["fv"] = _millard_force_velocity(*curve("ForceVelocityCurve", undamped), inverse_curve=False)
        if p.get("ForceVelocityInverseCurve") is not None:
            out["fv_inverse"] = _millard_force_velocity(*curve("ForceVelocityInverseCurve"),
                                                        inverse_curve=True).swapped()
        else:
            out["fv_inverse"] = out["fv"].swapped()
        return out

    # The Bézier curves take normalised tendon length 1 + ε.
    def tendon_force(self, strain: Tensor) -> Tensor:
        return self.tendon(1.0 + strain)

    def tendon_force_derivative(self, strain: Tensor) -> Tensor:
        return self.tendon.derivative(1.0 + strain)

    def tendon_strain(self, force: Tensor) -> Tensor:
        """Inverse of f̃_T; forces ≤ 0 map to ε = 0."""
        return self.tendon_inverse(force) - 1.0

    def active_force_length(self, l_norm: Tensor) -> Tensor:
        return self.active(l_norm)

    def active_force_length_derivative(self, l_norm: Tensor) -> Tensor:
        return self.active.derivative(l_norm)

    def passive_force_length(self, l_norm: Tensor) -> Tensor:
        return self.passive(l_norm)

    def passive_force_length_derivative(self, l_norm: Tensor) -> Tensor:
        return self.passive.derivative(l_norm)

    def force_velocity(self, v_norm: Tensor, activation: Tensor | float | None = None) -> Tensor:
        return self.fv(v_norm)

    def force_velocity_derivative(self, v_norm: Tensor, activation: Tensor | float | None = None) -> Tensor:
        return self.fv.derivative(v_norm)

    def force_velocity_inverse(self, f_v: Tensor, activation: Tensor | float | None = None) -> Tensor:
        return self.fv_inverse(f_v)


# =================================================================================================
# Factory
# =================================================================================================
FAMILIES = {
    "thelen2003": Thelen2003Curves,
    "degroote2016": DeGrooteFregly2016Curves,
    "millard2012": Millard2012Curves,
}


def make_curves(family: str, params: Sequence[Mapping], **options) -> MuscleCurves:
    """The curves of one family for a list of muscles.

    Args:
        family: ``"thelen2003"``, ``"degroote2016"`` or ``"millard2012"`` (case-insensitive).
        params: one dict per muscle, keyed like the OpenSim XML elements (an optional ``"name"``
            names the muscle in error messages); missing keys take OpenSim's defaults.
        options: family-specific keyword arguments (``constants=`` for degroote2016).

    Raises:
        ConfigError: unknown family or option. ModelError: an invalid muscle parameter.
    """
    key = str(family).lower()
    if key not in FAMILIES:
        raise ConfigError(f"unknown muscle curve family {family!r}; choose one of {sorted(FAMILIES)}")
    try:
        return FAMILIES[key](params, **options)
    except TypeError as err:
        if "unexpected keyword" in str(err):
            raise ConfigError(f"muscle curve family {key!r} does not take option(s) {sorted(options)}: {err}") from None
        raise
