"""``Thelen2003Muscle``'s curves."""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor
from .base import (
    _activation_like,
    _check_params_list,
    DEFAULT_MAXIMUM_PENNATION_ANGLE,
    _muscle_name,
    MuscleCurves,
    _read,
    _require,
)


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
