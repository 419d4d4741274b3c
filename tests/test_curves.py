"""Tests of torchmsk.muscle.curves: the Hill-type muscle curves of three OpenSim muscle families.

Independent sources: OpenSim 4.6's own numbers (``tests/data/curve_reference.json`` from
``scripts/make_curve_reference.py``), OpenSim 4.6's static-optimisation reference outputs on
gait2392 (``$TORCHMSK_DATA/../reference/opensim-4.6/...``), finite differences / autograd's
gradcheck, and analytic cases.
"""
from __future__ import annotations

import csv
import inspect
import json
import math

import numpy as np
import pytest
import torch

from conftest import REFERENCE
from torchmsk.errors import ConfigError, ModelError
from torchmsk.muscle.curves import (
    DeGrooteFregly2016Curves,
    Millard2012Curves,
    MuscleCurves,
    Thelen2003Curves,
    make_curves,
    pennation_angle,
    rigid_tendon_fiber_length,
)

F64 = torch.float64
RTOL = 1e-9  # "exact" agreement with OpenSim (double precision, up to OpenSim's own iteration tolerances)
ATOL = 1e-12


@pytest.fixture(scope="module")
def ref() -> dict:
    with open(REFERENCE / "curve_reference.json") as f:
        return json.load(f)


def t64(values) -> torch.Tensor:
    return torch.as_tensor(np.asarray(values, dtype=np.float64))


def assert_close(actual: torch.Tensor, expected, rtol: float = RTOL, atol: float = ATOL) -> None:
    torch.testing.assert_close(actual, t64(expected).to(actual.dtype), rtol=rtol, atol=atol)


def columns(x, n: int) -> torch.Tensor:
    """Sample points (k,) as a (k, n_muscles) batch, the same points for every muscle."""
    return t64(x)[:, None].expand(-1, n).contiguous()


def own_column(curves: MuscleCurves, fn, x, muscle, **kwargs) -> torch.Tensor:
    """Evaluate sample i at its own muscle column muscle[i] (others get a harmless 1.0)."""
    x = t64(x)
    rows = torch.arange(len(x))
    muscle = torch.as_tensor(muscle)
    batch = torch.ones(len(x), curves.n_muscles, dtype=F64)
    batch[rows, muscle] = x
    kwargs = {k: t64(v)[:, None] for k, v in kwargs.items()}
    return fn(batch, **kwargs)[rows, muscle]


# ------------------------------------------------------------------------------------------------
# Thelen2003
# ------------------------------------------------------------------------------------------------
def test_thelen_curves_match_opensim_muscle_api(ref):
    """Source: OpenSim 4.6 Thelen2003Muscle on a one-muscle model (getActiveForceLengthMultiplier,
    getPassiveForceMultiplier, getTendonForce/F0, getPennationAngle), 3 parameter sets."""
    t = ref["thelen2003"]
    s = t["samples"]
    curves = make_curves("thelen2003", t["params"])
    m = s["muscle"]
    assert_close(own_column(curves, curves.active_force_length, s["l_norm"], m), s["fL"])
    assert_close(own_column(curves, curves.passive_force_length, s["l_norm"], m), s["fPE"])
    assert_close(own_column(curves, curves.tendon_force, s["strain"], m), s["fT"])
    assert min(s["strain"]) < 0 < max(s["strain"])  # slack, toe and linear regions all sampled
    g = t["geometry"]
    alpha = pennation_angle(t64(s["fiber_length"]), t64(g["optimal_fiber_length"]),
                            t64(g["pennation_angle_at_optimal"]), curves.maximum_pennation_angle[0])
    assert_close(alpha, s["alpha"])


def test_thelen_force_velocity_both_directions_match_opensim(ref):
    """Source: OpenSim's Thelen2003Muscle (f_V, v~) pairs, whose fibre velocity comes from its calcdlceN;
    activations 1, 0.5, 0.05; shortening, lengthening and both linear extrapolations are sampled."""
    s = ref["thelen2003"]["samples"]
    curves = make_curves("thelen2003", ref["thelen2003"]["params"])
    fv, v, a, m = s["fV"], s["v_norm"], s["activation"], s["muscle"]
    assert min(fv) < 0 and max(fv) > 1.8  # both extrapolated ends are exercised
    assert_close(own_column(curves, curves.force_velocity_inverse, fv, m, activation=a), v)
    assert_close(own_column(curves, curves.force_velocity, v, m, activation=a), fv)


def test_thelen_tendon_strain_inverts_opensim_tendon_curve(ref):
    """Source: OpenSim's (tendon strain, normalised tendon force) pairs where the force is positive."""
    s = ref["thelen2003"]["samples"]
    curves = make_curves("thelen2003", ref["thelen2003"]["params"])
    keep = [i for i, f in enumerate(s["fT"]) if f > 1e-6]
    pick = lambda key: [s[key][i] for i in keep]  # noqa: E731
    assert_close(own_column(curves, curves.tendon_strain, pick("fT"), pick("muscle")), pick("strain"))


def test_thelen_activation_none_means_one():
    """Analytic: Thelen's velocity scale (0.25 + 0.75 a) is 1 at a = 1."""
    curves = make_curves("thelen2003", [{}])
    v = torch.linspace(-1.2, 1.2, 13, dtype=F64)[:, None]
    torch.testing.assert_close(curves.force_velocity(v), curves.force_velocity(v, 1.0))
    torch.testing.assert_close(curves.force_velocity(v, torch.full_like(v, 0.5)),
                               curves.force_velocity(v / 0.625))  # 0.25 + 0.75*0.5 = 0.625


# ------------------------------------------------------------------------------------------------
# Pennation
# ------------------------------------------------------------------------------------------------
def test_pennation_matches_opensim_fixed_width_model(ref):
    """Source: OpenSim MuscleFixedWidthPennationModel::calcPennationAngle (lengths below its minimum
    fibre length included, where the angle saturates) and ::calcFiberLength."""
    p = ref["pennation"]
    assert min(p["l_M"]) < p["minimum_fiber_length"]
    alpha = pennation_angle(t64(p["l_M"]), t64(p["l0"]), t64(p["alpha0"]), p["maximum_pennation_angle"])
    assert_close(alpha, p["alpha"])
    l_m = rigid_tendon_fiber_length(t64(p["l_MT"]), t64(p["l_TS"]), t64(p["l0"]), t64(p["alpha0"]))
    assert_close(l_m, p["rigid_l_M"])


def test_pennation_analytic_cases():
    """Analytic: α = α0 at l_M = l0; α = 0 for unpennated muscles; cos α = (l_MT − l_TS)/l_M rigidly."""
    l0 = torch.tensor([0.1, 0.05], dtype=F64)
    alpha0 = torch.tensor([0.3, 0.0], dtype=F64)
    torch.testing.assert_close(pennation_angle(l0, l0, alpha0), alpha0)
    l_m = torch.tensor([[0.2, 0.2]], dtype=F64)
    assert pennation_angle(l_m, l0, alpha0)[0, 1] == 0
    l_mt = torch.tensor([[0.35, 0.3]], dtype=F64)
    l_ts = torch.tensor([0.25, 0.2], dtype=F64)
    lm = rigid_tendon_fiber_length(l_mt, l_ts, l0, alpha0)
    torch.testing.assert_close(torch.cos(pennation_angle(lm, l0, alpha0)), (l_mt - l_ts) / lm)


# ------------------------------------------------------------------------------------------------
# DeGrooteFregly2016
# ------------------------------------------------------------------------------------------------
def test_degroote_matches_opensim(ref):
    """Source: OpenSim 4.6 DeGrooteFregly2016Muscle curve functions and their derivatives/inverses,
    3 parameter sets (width scale, passive strain, tendon strain)."""
    d = ref["degroote2016"]
    curves = make_curves("degroote2016", d["params"])
    n = curves.n_muscles
    p = d["points"]
    cases = [("fL", curves.active_force_length, "l_norm"), ("dfL", curves.active_force_length_derivative, "l_norm"),
             ("fPE", curves.passive_force_length, "l_norm"),
             ("dfPE", curves.passive_force_length_derivative, "l_norm"),
             ("fV", curves.force_velocity, "v_norm"), ("fV_inverse", curves.force_velocity_inverse, "f_v"),
             ("fT", curves.tendon_force, "strain"), ("dfT", curves.tendon_force_derivative, "strain"),
             ("tendon_strain", curves.tendon_strain, "f_t")]
    for key, fn, x in cases:
        assert_close(fn(columns(p[x], n)).T, d[key], atol=1e-11)


def _published_numpy(l, v, strain, kt=35.0):
    """De Groote et al. 2016 supplement, transcribed independently (numpy, rounded constants)."""
    b = [(0.815, 1.055, 0.162, 0.063), (0.433, 0.717, -0.030, 0.200), (0.100, 1.000, 0.354, 0.000)]
    f_l = sum(b1 * np.exp(-0.5 * (l - b2) ** 2 / (b3 + b4 * l) ** 2) for b1, b2, b3, b4 in b)
    f_pe = (np.exp(4.0 * (l - 1.0) / 0.6) - 1.0) / (np.exp(4.0) - 1.0)
    f_v = -0.318 * np.log(-8.149 * v - 0.374 + np.sqrt((-8.149 * v - 0.374) ** 2 + 1.0)) + 0.886
    shift = (np.exp(35.0 * 0.005) - np.exp(kt * 0.005)) / 5.0
    f_t = np.exp(kt * (1.0 + strain - 0.995)) / 5.0 - 0.25 + shift
    return f_l, f_pe, f_v, f_t


def test_degroote_published_constants_match_the_paper():
    """Analytic: the supplement's formulas (numpy transcription), kT = 35 and a muscle with kT from
    its tendon strain plus the shift of De Groote/Falisse (getShift) that keeps f_T(ε = 0)."""
    curves = make_curves("degroote2016", [{}, {"tendon_strain_at_one_norm_force": 0.06}], constants="published")
    l = np.linspace(0.4, 1.7, 27)
    v = np.linspace(-1.0, 1.0, 27)
    strain = np.linspace(-0.01, 0.06, 27)
    kt1 = math.log(1.25 / 0.2) / (1.06 - 0.995)
    for j, kt in enumerate((35.0, kt1)):
        f_l, f_pe, f_v, f_t = _published_numpy(l, v, strain, kt)
        assert_close(curves.active_force_length(columns(l, 2))[:, j], f_l)
        assert_close(curves.passive_force_length(columns(l, 2))[:, j], f_pe)
        assert_close(curves.force_velocity(columns(v, 2))[:, j], f_v)
        assert_close(curves.tendon_force(columns(strain, 2))[:, j], f_t)
    zero = torch.zeros(1, 2, dtype=F64)
    assert_close(curves.tendon_force(zero)[0, 1], curves.tendon_force(zero)[0, 0])


def test_degroote_published_differs_from_opensim_by_little(ref):
    """Source: OpenSim's curves; the published rounded constants stay within the measured deviation
    over the sampled ranges (f_L 2.4e-3, f_V 1.3e-2; f_PE 1.9e-2 for l~ <= 1.6, where OpenSim's offset
    to zero force at l~ = 0.2 matters). The tendon curves differ more (published f_T(0) = -0.012,
    f_T(0.049) = 1.074) and are not compared."""
    d = ref["degroote2016"]
    pub = make_curves("degroote2016", [{}], constants="published")
    p = d["points"]
    assert_close(pub.active_force_length(columns(p["l_norm"], 1))[:, 0], d["fL"][0], rtol=0, atol=2.5e-3)
    assert_close(pub.force_velocity(columns(p["v_norm"], 1))[:, 0], d["fV"][0], rtol=0, atol=1.3e-2)
    short = np.asarray(p["l_norm"]) <= 1.6
    assert_close(pub.passive_force_length(columns(np.asarray(p["l_norm"])[short], 1))[:, 0],
                 np.asarray(d["fPE"][0])[short], rtol=0, atol=2e-2)


def test_degroote_ignore_passive_fiber_force():
    """Analytic: OpenSim's ignore_passive_fiber_force makes f_PE and its derivative 0 (XML text "true")."""
    curves = make_curves("degroote2016", [{}, {"ignore_passive_fiber_force": "true"}])
    l = torch.tensor([[1.3, 1.3]], dtype=F64)
    assert curves.passive_force_length(l)[0, 0] > 0
    assert curves.passive_force_length(l)[0, 1] == 0 and curves.passive_force_length_derivative(l)[0, 1] == 0
    with pytest.raises(ModelError, match="ignore_passive_fiber_force"):
        make_curves("degroote2016", [{"ignore_passive_fiber_force": "maybe"}])


# ------------------------------------------------------------------------------------------------
# Millard2012
# ------------------------------------------------------------------------------------------------
def test_millard_matches_opensim_curves(ref):
    """Source: OpenSim 4.6 ActiveForceLengthCurve, FiberForceLengthCurve, TendonForceLengthCurve and
    ForceVelocityCurve calcValue/calcDerivative: class defaults, the curves of gait2392_millard2012muscle
    glut_med1_r and Rajagopal2016 soleus_r as OpenSim loads them (params = the XML elements), curves
    with every parameter given, and glut_med1_r with fiber_damping = 0 (whose minimum_value and FV end
    slopes OpenSim raises). Points include the linear extrapolation outside each domain."""
    m = ref["millard2012"]
    curves = make_curves("millard2012", m["params"])
    n = curves.n_muscles
    p = m["points"]
    cases = [("fL", curves.active_force_length, "l_active"), ("dfL", curves.active_force_length_derivative, "l_active"),
             ("fPE", curves.passive_force_length, "l_passive"),
             ("dfPE", curves.passive_force_length_derivative, "l_passive"),
             ("fT", curves.tendon_force, "strain"), ("dfT", curves.tendon_force_derivative, "strain"),
             ("fV", curves.force_velocity, "v_norm"), ("dfV", curves.force_velocity_derivative, "v_norm")]
    for key, fn, x in cases:
        assert_close(fn(columns(p[x], n)).T, m[key], atol=1e-11)


def test_millard_force_velocity_inverse_curve_matches_opensim(ref):
    """Source: OpenSim ForceVelocityInverseCurve calcValue/calcDerivative (defaults and custom)."""
    m = ref["millard2012"]
    curves = make_curves("millard2012", [{"ForceVelocityInverseCurve": q} for q in m["inverse_params"]])
    f = columns(m["points"]["f_v"], curves.n_muscles).requires_grad_(True)
    v = curves.force_velocity_inverse(f)
    assert_close(v.T.detach(), m["fV_inverse"], atol=1e-11)
    (dv,) = torch.autograd.grad(v.sum(), f)
    assert_close(dv.T, m["dfV_inverse"], rtol=1e-8, atol=1e-11)


def test_millard_exact_inverses_invert_opensim_forward_curves(ref):
    """Source: OpenSim's ForceVelocityCurve and TendonForceLengthCurve values: the inverse methods map
    them back to the sampled velocities / strains (inside the invertible ranges, short of |v~| = 1 where
    the zero end slope makes v~(f) a cube root, too ill-conditioned to compare at 1e-8)."""
    m = ref["millard2012"]
    curves = make_curves("millard2012", m["params"])
    v = np.asarray(m["points"]["v_norm"])
    keep = np.abs(v) < 0.99
    f_v = t64(m["fV"]).T[keep]
    assert_close(curves.force_velocity_inverse(f_v), columns(v[keep], curves.n_muscles), rtol=1e-8, atol=1e-10)
    strain = np.asarray(m["points"]["strain"])
    keep = strain > 1e-4
    f_t = t64(m["fT"]).T[keep]
    assert_close(curves.tendon_strain(f_t), columns(strain[keep], curves.n_muscles), rtol=1e-8, atol=1e-11)


def test_millard_inverse_holds_where_the_end_slope_is_zero():
    """Analytic: with zero end slopes (gait2392's FV curve) f_V ∈ (−∞, 0] ∪ [fmax, ∞) has no preimage;
    the inverse saturates at v = −1 / +1."""
    curves = make_curves("millard2012", [{}])
    f = torch.tensor([[-0.5], [0.0], [1.4], [2.0]], dtype=F64)
    assert_close(curves.force_velocity_inverse(f)[:, 0], [-1.0, -1.0, 1.0, 1.0], atol=1e-12)


# ------------------------------------------------------------------------------------------------
# Derivatives
# ------------------------------------------------------------------------------------------------
# Points away from each family's kinks (Thelen: slack tendon, toe end, l~ = 1, v = 0).
POINTS = {
    "strain": [0.002, 0.015, 0.03, 0.06],
    "l_norm": [0.6, 0.95, 1.2, 1.5],
    "v_norm": [-0.85, -0.3, 0.2, 0.7],  # not -0.9, a Millard segment join
    "f_v": [0.1, 0.6, 1.2, 1.35],
    "f_t": [0.05, 0.2, 0.5, 1.2],
}
METHODS = [("tendon_force", "strain", "tendon_force_derivative"),
           ("tendon_strain", "f_t", None),
           ("active_force_length", "l_norm", "active_force_length_derivative"),
           ("passive_force_length", "l_norm", "passive_force_length_derivative"),
           ("force_velocity", "v_norm", "force_velocity_derivative"),
           ("force_velocity_inverse", "f_v", None)]
FAMILY_PARAMS = {
    "thelen2003": [{}, {"FmaxTendonStrain": 0.033, "Af": 0.3, "Flen": 1.8, "KshapeActive": 0.5}],
    "degroote2016": [{}, {"active_force_width_scale": 1.3, "tendon_strain_at_one_norm_force": 0.04}],
    "millard2012": [{}, {"ActiveForceLengthCurve": {"minimum_value": 0.0},
                         "ForceVelocityCurve": {"concentric_slope_near_vmax": 0.25, "eccentric_slope_near_vmax": 0.15}}],
}


def _x(name: str) -> torch.Tensor:
    return torch.tensor(POINTS[name], dtype=F64)[:, None].expand(-1, 2).contiguous()


@pytest.mark.parametrize("family", sorted(FAMILY_PARAMS))
@pytest.mark.parametrize("method, arg, _", METHODS)
def test_gradcheck(family, method, arg, _):
    """Source: finite differences (torch.autograd.gradcheck, float64), every curve of every family."""
    curves = make_curves(family, FAMILY_PARAMS[family])
    x = _x(arg).requires_grad_(True)
    assert torch.autograd.gradcheck(getattr(curves, method), (x,), eps=1e-7, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("family", sorted(FAMILY_PARAMS))
@pytest.mark.parametrize("method, arg, derivative", [m for m in METHODS if m[2]])
def test_analytic_derivatives_match_central_differences(family, method, arg, derivative):
    """Source: central finite differences (h = 1e-6) of the curve values."""
    curves = make_curves(family, FAMILY_PARAMS[family])
    x, h = _x(arg), 1e-6
    fn = getattr(curves, method)
    fd = (fn(x + h) - fn(x - h)) / (2 * h)
    torch.testing.assert_close(getattr(curves, derivative)(x), fd, rtol=1e-6, atol=1e-7)


def test_thelen_force_velocity_derivative_with_activation():
    """Source: central finite differences at activation 0.3, including the extrapolated ends."""
    curves = make_curves("thelen2003", [{}])
    v = torch.tensor([[-0.6], [-0.2], [0.1], [0.2], [0.5]], dtype=F64)  # w beyond both thresholds too
    a, h = torch.full_like(v, 0.3), 1e-6
    fd = (curves.force_velocity(v + h, a) - curves.force_velocity(v - h, a)) / (2 * h)
    torch.testing.assert_close(curves.force_velocity_derivative(v, a), fd, rtol=1e-6, atol=1e-7)


def test_millard_second_derivatives_through_autograd():
    """Source: finite differences of the autograd gradient (gradgradcheck): the Bézier parameter solve
    is twice differentiable."""
    curves = make_curves("millard2012", FAMILY_PARAMS["millard2012"])
    for method, arg, _ in METHODS:
        x = _x(arg).requires_grad_(True)
        assert torch.autograd.gradgradcheck(getattr(curves, method), (x,), eps=1e-6, atol=1e-5, rtol=1e-4)


# ------------------------------------------------------------------------------------------------
# Interface, batching, dtype, validation
# ------------------------------------------------------------------------------------------------
def test_families_share_one_interface():
    """Structural: the same public curve methods with the same signatures in every family."""
    names = [n for n, _ in inspect.getmembers(MuscleCurves, inspect.isfunction) if not n.startswith("_")
             and n not in dir(torch.nn.Module)]
    assert {"tendon_force", "force_velocity_inverse", "active_force_length"} <= set(names)
    for cls in (Thelen2003Curves, DeGrooteFregly2016Curves, Millard2012Curves):
        for name in names:
            assert inspect.signature(getattr(cls, name)) == inspect.signature(getattr(MuscleCurves, name)), (cls, name)


@pytest.mark.parametrize("family", sorted(FAMILY_PARAMS))
def test_batched_shapes_dtype_and_buffers(family):
    """Analytic: a (B, T, n) batch equals per-frame evaluation; float32 in gives float32 out, close to
    float64; per-muscle constants are (n_muscles,) buffers."""
    curves = make_curves(family, FAMILY_PARAMS[family])
    x = torch.linspace(0.7, 1.3, 12, dtype=F64).reshape(2, 3, 2)
    y = curves.active_force_length(x)
    assert y.shape == x.shape
    torch.testing.assert_close(y[1, 2], curves.active_force_length(x[1, 2][None])[0])
    y32 = curves.active_force_length(x.float())
    assert y32.dtype == torch.float32
    torch.testing.assert_close(y32.double(), y, rtol=1e-5, atol=1e-6)
    assert curves.max_contraction_velocity.shape == (2,)
    assert "max_contraction_velocity" in dict(curves.named_buffers())
    v = curves.normalized_fiber_velocity(torch.tensor([[1.0, -0.5]], dtype=F64), torch.tensor([0.1, 0.05], dtype=F64))
    torch.testing.assert_close(v, torch.tensor([[1.0, -1.0]], dtype=F64))  # v / (10 l0/s · l0)


def test_missing_keys_take_opensim_defaults(ref):
    """Source: OpenSim class defaults (the {} parameter sets of the reference): explicit default values
    give the same curves as missing keys."""
    explicit = {"FmaxTendonStrain": 0.04, "FmaxMuscleStrain": 0.6, "KshapeActive": 0.45, "KshapePassive": 5.0,
                "Af": 0.25, "Flen": 1.4, "fv_linear_extrap_threshold": 0.95}
    a, b = make_curves("thelen2003", [{}]), make_curves("thelen2003", [explicit])
    x = torch.linspace(-0.01, 0.1, 9, dtype=F64)[:, None]
    torch.testing.assert_close(a.tendon_force(x), b.tendon_force(x), rtol=0, atol=0)
    assert ref["thelen2003"]["params"][0] == {}


def test_invalid_parameters_raise_model_error_naming_muscle_and_key():
    """Analytic: non-positive or out-of-range parameters are rejected with the muscle and key named."""
    with pytest.raises(ModelError, match=r"soleus_r.*FmaxTendonStrain"):
        make_curves("thelen2003", [{"name": "soleus_r", "FmaxTendonStrain": -0.01}])
    with pytest.raises(ModelError, match=r"tib_ant.*Flen"):
        make_curves("thelen2003", [{"name": "tib_ant", "Flen": 0.9}])
    with pytest.raises(ModelError, match=r"vas_int.*tendon_strain_at_one_norm_force"):
        make_curves("degroote2016", [{"name": "vas_int", "tendon_strain_at_one_norm_force": 0.0}])
    with pytest.raises(ModelError, match=r"gmax.*FiberForceLengthCurve.*all together"):
        make_curves("millard2012", [{"name": "gmax", "FiberForceLengthCurve": {"curviness": 0.5}}])
    with pytest.raises(ModelError, match=r"gmax.*ActiveForceLengthCurve.*minimum_value"):
        make_curves("millard2012", [{"name": "gmax", "ActiveForceLengthCurve": {"minimum_value": -0.1}}])
    with pytest.raises(ModelError, match=r"Af.*number"):
        make_curves("thelen2003", [{"Af": "abc"}])


def test_factory_rejects_unknown_family_and_options():
    """Analytic: configuration errors are ConfigErrors listing what is accepted."""
    with pytest.raises(ConfigError, match="millard2012"):
        make_curves("hill1938", [{}])
    with pytest.raises(ConfigError, match="published"):
        make_curves("degroote2016", [{}], constants="rounded")
    with pytest.raises(ConfigError, match="option"):
        make_curves("thelen2003", [{}], constants="published")
    with pytest.raises(ConfigError):
        make_curves("thelen2003", [])
    assert isinstance(make_curves("Thelen2003", [{}]), Thelen2003Curves)


# ------------------------------------------------------------------------------------------------
# Static optimisation's force per unit activation (OpenSim 4.6 reference on gait2392 subject01)
# ------------------------------------------------------------------------------------------------
THELEN_KEYS = ("FmaxTendonStrain", "FmaxMuscleStrain", "KshapeActive", "KshapePassive", "Af", "Flen",
               "fv_linear_extrap_threshold", "maximum_pennation_angle", "max_contraction_velocity")


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def subject01(shared_reference):
    rows = [r for r in _read_csv(shared_reference / "muscles" / "muscle_parameters.csv")
            if r["model"] == "subject01_simbody"]
    col = lambda key: torch.tensor([float(r[key]) for r in rows], dtype=F64)  # noqa: E731
    params = [{"name": r["muscle"], **{k: float(r[k]) for k in THELEN_KEYS}} for r in rows]
    return {"names": [r["muscle"] for r in rows], "curves": make_curves("thelen2003", params),
            "F0": col("max_isometric_force"), "l0": col("optimal_fiber_length"), "l_TS": col("tendon_slack_length"),
            "alpha0": col("pennation_angle_at_optimal")}


def _force_per_unit_activation(m, l_mt, v_mt=None):
    """F0 · f_L(l~) · f_V(v~) · cos α with the rigid-tendon fibre length (OpenSim SO's factor)."""
    l_m = rigid_tendon_fiber_length(l_mt, m["l_TS"], m["l0"], m["alpha0"])
    cos_alpha = (l_mt - m["l_TS"]) / l_m
    curves = m["curves"]
    f_v = 1.0 if v_mt is None else curves.force_velocity(curves.normalized_fiber_velocity(v_mt * cos_alpha, m["l0"]))
    return m["F0"] * curves.active_force_length(l_m / m["l0"]) * f_v * cos_alpha


@pytest.mark.data
def test_so_unit_force_at_reference_poses(ref, subject01, shared_reference):
    """Source: OpenSim's calcInextensibleTendonActiveFiberForce(s, 1) at zero speed at the poses whose
    l_MT the reference's muscle_lengths_moment_arms.csv gives (default, ik_t0.6, ik_t1.0); the parameters
    and l_MT come from the reference CSVs: F0·f_L(l~)·cos α with l_M = sqrt((l_MT − l_TS)² + (l0 sin α0)²)."""
    so = ref["so_gait2392"]
    assert so["muscles"] == subject01["names"]
    lengths = {(r["pose"], r["muscle"]): float(r["mt_length"])
               for r in _read_csv(shared_reference / "muscles" / "muscle_lengths_moment_arms.csv")
               if r["model"] == "subject01_simbody"}
    for pose, expected in so["poses"].items():
        l_mt = torch.tensor([lengths[(pose, n)] for n in subject01["names"]], dtype=F64)
        assert_close(l_mt, expected["mt_length"], rtol=0, atol=0)
        assert_close(_force_per_unit_activation(subject01, l_mt), expected["inextensible_tendon_active_fiber_force"])


@pytest.mark.data
def test_so_force_per_unit_activation_column(ref, subject01, shared_reference):
    """Source: OpenSim 4.6 SO output so_force_per_unit_activation.csv (force.sto / activation.sto) at 5 of
    its frames, from l_MT and its speed in the frame's state (built as the reference's
    so_unit_force_check.py does, recorded by make_curve_reference.py): F0·f_L·f_V(v_MT cos α / v_max)·cos α.
    At zero speed the factor would be F0·f_L·cos α; f_V changes it by a median 12-27 % at these frames."""
    rows = _read_csv(shared_reference / "SO" / "so_force_per_unit_activation.csv")
    for k, frame in ref["so_gait2392"]["frames"].items():
        row = rows[int(k)]
        assert float(row["time"]) == frame["time"]
        expected = [float(row[n]) for n in subject01["names"]]
        actual = _force_per_unit_activation(subject01, t64(frame["mt_length"]), t64(frame["mt_lengthening_speed"]))
        assert_close(actual, expected)


@pytest.mark.data
@pytest.mark.parametrize("model, muscle, index", [
    ("opensim-models/Models/Gait2392_Simbody/gait2392_millard2012muscle.osim", "glut_med1_r", 1),
    ("opensim-models/Models/Rajagopal/Rajagopal2016.osim", "soleus_r", 2)])
def test_millard_curves_from_the_model_reader(ref, data_root, model, muscle, index):
    """Source: the curves OpenSim builds when it loads the model (reference sets 1 and 2); the
    parameter dicts come from torchmsk's .osim reader as {**params, **curves} of each MuscleSpec."""
    from torchmsk.model.osim import read_osim

    specs = read_osim(data_root / model).muscles
    curves = make_curves("millard2012", [{"name": m.name, **m.params, **m.curves} for m in specs])
    k = [m.name for m in specs].index(muscle)
    m = ref["millard2012"]
    p = m["points"]
    for key, fn, x in (("fL", curves.active_force_length, "l_active"), ("fPE", curves.passive_force_length, "l_passive"),
                       ("fT", curves.tendon_force, "strain"), ("fV", curves.force_velocity, "v_norm")):
        assert_close(fn(columns(p[x], curves.n_muscles))[:, k], m[key][index], atol=1e-11)
