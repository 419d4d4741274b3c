"""``Millard2012EquilibriumMuscle``'s curves, rebuilt from their parameters as OpenSim's
``SmoothSegmentedFunctionFactory`` does."""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from torch import Tensor

from ...errors import ModelError
from .base import (
    _check_params_list,
    DEFAULT_MAXIMUM_PENNATION_ANGLE,
    _muscle_name,
    MuscleCurves,
    _read,
    _read_flag,
    _require,
)
from .bezier import _BezierSpec, _corner, _scale_curviness, _SegmentedQuinticBezier, _SQRT_EPS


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
