"""``DeGrooteFregly2016Muscle``'s curves (De Groote et al., Ann Biomed Eng 2016)."""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from ...errors import ConfigError
from .base import _check_params_list, _muscle_name, MuscleCurves, _read, _read_flag, _require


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
