"""Tests of torchmsk.muscle.fatigue (paper Appendix 3 and the 3CC-r model).

Independent sources: the paper's closed forms (eqs. 16–19, Table 1's numbers typed here, evaluated
with numpy — never through the module), the analytic fixed point of the 3CC-r ODEs, scipy's
solve_ivp on 3CC-r equations written out here, and finite differences.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from torchmsk.errors import ConfigError, MotionError
from torchmsk.muscle.fatigue import GiatFatigue, ThreeCompartmentFatigue, make_fatigue

# ---- the paper's closed forms, numpy only -------------------------------------------------------
# Table 1 of Komura et al. 2001.
C1, C2, C3, C4 = 6.70, 0.502, 0.0406, 30.0
D1, D2, D3, D4 = 6.55, 0.502, 0.0026, 475.806
D5, D6, D7 = 1136.0, -0.0097, 6.0934


def ph_fatigue(t):
    """Eq. 16."""
    return C1 - C2 * np.tanh(C3 * (np.asarray(t) - C4))


def ph_recovery(t):
    """Eq. 17."""
    return D1 + D2 * np.tanh(D3 * (np.asarray(t) - D4))


def f_ph(ph):
    """Eq. 18."""
    return D5 * (1.0 - np.exp(D6 * (np.asarray(ph) - D7)))


PH_FRESH = ph_fatigue(0.0)   # pH(t0), the start of the fatigue curve


def f_normalised(ph):
    """Eq. 19, normalised at the start of the fatigue curve."""
    return f_ph(ph) / f_ph(PH_FRESH)


def t_fatigue(ph):
    """Inverse of eq. 16: the time at which the fatigue curve has pH ``ph``."""
    return C4 + np.arctanh((C1 - ph) / C2) / C3


def t_recovery(ph):
    """Inverse of eq. 17."""
    return D4 + np.arctanh((ph - D1) / D2) / D3


def advance(ph, duration, fatigue: bool):
    """Follow eq. 16 or 17 for ``duration`` seconds from the point of the curve at ``ph``."""
    if fatigue:
        return ph_fatigue(t_fatigue(ph) + duration)
    return ph_recovery(t_recovery(ph) + duration)


def piecewise_ph(ph0, times, activation, threshold=0.5):
    """pH along a linearly interpolated activation history with the exact phase switch at 0.5."""
    out = [ph0]
    ph = ph0
    for k in range(len(times) - 1):
        a0, a1, h = activation[k], activation[k + 1], times[k + 1] - times[k]
        if (a0 > threshold) != (a1 > threshold):
            frac = (threshold - a0) / (a1 - a0)
            ph = advance(advance(ph, frac * h, a0 > threshold), (1 - frac) * h, a1 > threshold)
        else:
            ph = advance(ph, h, a0 > threshold)
        out.append(ph)
    return np.array(out)


def t64(x):
    return torch.as_tensor(np.asarray(x), dtype=torch.float64)


# ---- Giat: closed forms ---------------------------------------------------------------------------
def test_sustained_activation_follows_eqs_16_18_19():
    """Source: eqs. 16, 18, 19 with Table 1, evaluated with numpy (a = 1 from the fresh state)."""
    model = GiatFatigue(2)
    times = np.linspace(0.0, 300.0, 61)
    activation = torch.ones(len(times), 2, dtype=torch.float64)
    ph = model.integrate(model.initial_state(dtype=torch.float64), t64(times), activation)
    expected = f_normalised(ph_fatigue(times))
    np.testing.assert_allclose(model.initial_state(dtype=torch.float64).numpy(), PH_FRESH, rtol=1e-15)
    for j in range(2):
        np.testing.assert_allclose(ph[:, j].numpy(), ph_fatigue(times), rtol=1e-9)
        np.testing.assert_allclose(model.force_scale(ph)[:, j].numpy(), expected, rtol=1e-6)
    assert expected[-1] < 0.15   # the check spans the whole decline, not just its flat start


def test_recovery_from_fatigued_state_follows_eqs_17_19():
    """Source: eqs. 17–19 with numpy; the equivalent start time is found by inverting eq. 17 here."""
    model = GiatFatigue(1)
    ph_start = ph_fatigue(60.0)                      # after 60 s of fatigue
    t_start = D4 + np.arctanh((ph_start - D1) / D2) / D3
    times = np.linspace(0.0, 3000.0, 31)
    expected_ph = ph_recovery(t_start + times)
    ph = model.integrate(t64([ph_start]), t64(times), torch.zeros(len(times), 1, dtype=torch.float64))
    np.testing.assert_allclose(ph[:, 0].numpy(), expected_ph, rtol=1e-9)
    np.testing.assert_allclose(model.force_scale(ph)[:, 0].numpy(), f_normalised(expected_ph), rtol=1e-6)
    rested = model.rest(t64([ph_start]).expand(len(times), 1), t64(times)[:, None])
    np.testing.assert_allclose(rested[:, 0].numpy(), expected_ph, rtol=1e-12)
    assert expected_ph[-1] - ph_start > 0.7


@pytest.mark.parametrize("pattern", ["square", "sine"])
def test_phase_switch_is_continuous_and_piecewise_exact(pattern):
    """Source: eqs. 16–17 followed piecewise from the equivalent times (numpy), switching where the
    linearly interpolated activation crosses 0.5; plus the bound |ΔpH| <= max|rate| Δt."""
    times = np.linspace(0.0, 40.0, 161)
    if pattern == "square":
        activation = np.where((times % 4.0) < 1.5, 0.9, 0.2)
    else:
        activation = 0.5 + 0.3 * np.sin(2 * np.pi * times / 3.1)
    ph0 = ph_fatigue(20.0)   # a worked muscle: below the recovery asymptote, so no clamp is involved
    expected = piecewise_ph(ph0, times, activation)
    model = GiatFatigue(1)
    ph = model.integrate(t64([ph0]), t64(times), t64(activation)[:, None])[:, 0].numpy()
    np.testing.assert_allclose(ph, expected, rtol=1e-9)
    max_rate = max(C2 * C3, D2 * D3)
    assert np.abs(np.diff(ph)).max() <= max_rate * (times[1] - times[0]) * (1 + 1e-9)
    assert ((activation[1:] > 0.5) != (activation[:-1] > 0.5)).sum() >= 10   # it really switches


def test_smooth_switch_is_continuous_and_tends_to_the_exact_one():
    """Source: the piecewise closed form (numpy) as the sigmoid narrows; |ΔpH| <= max|rate| Δt."""
    times = np.linspace(0.0, 12.0, 97)
    activation = 0.5 + 0.3 * np.sin(2 * np.pi * times / 3.1)
    ph0 = ph_fatigue(20.0)
    expected = piecewise_ph(ph0, times, activation)
    max_rate = max(C2 * C3, D2 * D3)
    errors = []
    for width in (0.05, 1e-3):
        model = GiatFatigue(1, switch_width=width)
        ph = model.integrate(t64([ph0]), t64(times), t64(activation)[:, None])[:, 0].numpy()
        assert np.abs(np.diff(ph)).max() <= max_rate * (times[1] - times[0]) * (1 + 1e-9)
        errors.append(np.abs(ph - expected).max())
    assert errors[1] < errors[0] / 20 and errors[1] < 1e-4, errors   # error ∝ width (4.7e-5 at 1e-3)


def test_no_jump_at_a_single_switch():
    """Source: eq. 16 up to the crossing and eq. 17 after it (numpy), sampled 1 µs either side."""
    times = np.array([0.0, 9.9, 10.0 - 1e-6, 10.0 + 1e-6, 10.1, 20.0])
    activation = np.clip(1.0 - (times - 9.9) / 0.2, 0.0, 1.0)    # a ramp through 0.5 at t = 10
    ph0 = ph_fatigue(20.0)
    model = GiatFatigue(1)
    ph = model.integrate(t64([ph0]), t64(times), t64(activation)[:, None])[:, 0].numpy()
    at_switch = advance(ph0, 10.0, True)
    expected = [advance(ph0, 10.0 - 1e-6, True), advance(at_switch, 1e-6, False)]
    np.testing.assert_allclose(ph[2:4], expected, rtol=1e-10)
    assert abs(ph[3] - ph[2]) < 3e-8
    rates = model.rate(t64([at_switch, at_switch]), t64([0.51, 0.49]))   # ... while the rate jumps
    assert rates[0] < -0.01 and rates[1] > 1e-4


def test_repetitions_and_rests_carry_the_state():
    """Source: eqs. 16–17 followed piecewise (numpy): 3 × (2 s at a = 1, then 30 s of rest)."""
    model = GiatFatigue(1)
    ph = t64([ph_fatigue(20.0)])
    expected = ph_fatigue(20.0)
    work_times = np.linspace(0.0, 2.0, 5)
    for _ in range(3):
        ph = model.integrate(ph, t64(work_times), torch.ones(5, 1, dtype=torch.float64))[-1]
        ph = model.rest(ph, 30.0)
        expected = advance(advance(expected, 2.0, True), 30.0, False)
        np.testing.assert_allclose(ph.numpy(), [expected], rtol=1e-9)


def test_clamping_at_the_ends_of_the_curves():
    """Source: the documented clamping, closed form: a pH above the fresh pH falls at eq. 16's
    initial slope until it meets the curve; recovery stops at the asymptote d1 + d2; fatigue never
    passes c1 - c2; eq. 19 stays in (0, 1]."""
    model = GiatFatigue(1)
    slope0 = C2 * C3 * (1 - np.tanh(C3 * C4) ** 2)
    ph0 = PH_FRESH + 0.02
    t_meet = 0.02 / slope0
    times = np.array([0.0, 0.5 * t_meet, t_meet, t_meet + 40.0])
    ph = model.integrate(t64([ph0]), t64(times), torch.ones(4, 1, dtype=torch.float64))[:, 0].numpy()
    # the kink of the rate where the line meets the curve costs the solver ~1e-8
    np.testing.assert_allclose(ph, [ph0, ph0 - 0.01, PH_FRESH, ph_fatigue(40.0)], rtol=1e-7)
    high = t64([D1 + D2 + 0.03])
    assert torch.equal(model.rest(high, 1e4), high)
    np.testing.assert_allclose(model.rest(t64([7.0]), 1e6).numpy(), [D1 + D2], rtol=1e-12)
    long = model.integrate(t64([PH_FRESH]), t64([0.0, 1e4, 1e5]), torch.ones(3, 1, dtype=torch.float64))
    assert (long >= C1 - C2 - 1e-9).all()
    scale = model.force_scale(t64([7.5, PH_FRESH, 6.5, C1 - C2, 6.0]))
    np.testing.assert_allclose(scale[1:4].numpy(), f_normalised([PH_FRESH, 6.5, C1 - C2]), rtol=1e-12)
    assert scale[0] == 1.0 and 0.0 < scale[-1] <= 1e-6


# ---- Giat: gradients, batching, dtypes --------------------------------------------------------------
def test_gradient_of_exact_switch_matches_finite_differences_of_closed_form():
    """Source: central finite differences of the piecewise closed form (numpy)."""
    times = np.linspace(0.0, 14.0, 8)
    activation = np.array([0.2, 0.9, 0.7, 0.3, 0.45, 0.8, 0.1, 0.6])
    ph0 = 6.9
    a = t64(activation)[:, None].requires_grad_(True)
    GiatFatigue(1).integrate(t64([ph0]), t64(times), a)[-1].sum().backward()
    eps = 1e-6
    fd = []
    for j in range(len(activation)):
        up, down = activation.copy(), activation.copy()
        up[j] += eps
        down[j] -= eps
        fd.append((piecewise_ph(ph0, times, up)[-1] - piecewise_ph(ph0, times, down)[-1]) / (2 * eps))
    np.testing.assert_allclose(a.grad[:, 0].numpy(), fd, rtol=1e-5, atol=1e-9)
    assert np.abs(fd).min() > 1e-3


def test_gradient_of_smooth_switch_matches_finite_differences():
    """Source: torch.autograd.gradcheck (finite differences) on a fixed-step solution with a
    sigmoid switch; the default adaptive solver's gradient against central differences of a
    fine fixed-step solution."""
    model = GiatFatigue(2, switch_width=0.1)
    times = t64(np.linspace(0.0, 6.0, 4))
    activation = t64([[0.45, 0.6], [0.55, 0.52], [0.4, 0.35], [0.62, 0.5]]).requires_grad_(True)
    ph0 = t64([6.9, 6.6])
    fixed = dict(method="rk4", options={"step_size": 0.2})
    fn = lambda a: model.integrate(ph0, times, a, **fixed)[-1]  # noqa: E731
    assert torch.autograd.gradcheck(fn, (activation,), eps=1e-6, atol=1e-9, rtol=1e-5)
    (grad,) = torch.autograd.grad(model.integrate(ph0, times, activation)[-1].sum(), activation)
    with torch.no_grad():
        fd = torch.zeros_like(activation)
        for idx in np.ndindex(*activation.shape):
            bump = torch.zeros_like(activation)
            bump[idx] = 1e-5
            fd[idx] = (fn(activation + bump) - fn(activation - bump)).sum() / 2e-5
    np.testing.assert_allclose(grad.numpy(), fd.numpy(), rtol=1e-4)
    assert grad.abs().min() > 1e-3


def test_batching_broadcasts_leading_dims():
    """Source: eqs. 16 and 17 from each start's equivalent time (numpy); start pH (4, 1, n) against
    two activation histories (1, 2, T, n) -> (4, 2, T, n)."""
    model = GiatFatigue(3)
    starts = ph_fatigue(np.array([10.0, 20.0, 40.0, 90.0]))   # below the recovery asymptote
    times = np.linspace(0.0, 120.0, 13)
    activation = torch.stack([torch.ones(13, 3), torch.zeros(13, 3)])[None].double()   # (1, 2, T, n)
    ph0 = t64(starts)[:, None, None].expand(4, 1, 3)
    ph = model.integrate(ph0, t64(times), activation)
    assert ph.shape == (4, 2, 13, 3)
    for i, start in enumerate(starts):
        fatigue = ph_fatigue(t_fatigue(start) + times)
        recovery = ph_recovery(t_recovery(start) + times)
        np.testing.assert_allclose(ph[i, 0].numpy(), np.repeat(fatigue[:, None], 3, 1), rtol=1e-9)
        np.testing.assert_allclose(ph[i, 1].numpy(), np.repeat(recovery[:, None], 3, 1), rtol=1e-9)


def test_float32_follows_closed_form():
    """Source: eqs. 16, 18, 19 (numpy) in float32 at float32's tolerances."""
    model = GiatFatigue(2)
    times = np.linspace(0.0, 200.0, 21)
    ph = model.integrate(model.initial_state(dtype=torch.float32), torch.tensor(times, dtype=torch.float32),
                         torch.ones(21, 2))
    assert ph.dtype == torch.float32 and model.force_scale(ph).dtype == torch.float32
    np.testing.assert_allclose(model.force_scale(ph)[:, 0].numpy(), f_normalised(ph_fatigue(times)), rtol=1e-4)


# ---- 3CC-r -----------------------------------------------------------------------------------------
def three_cc_rhs(state, target, F, R, r, LD, LR, rest_threshold=0.0):
    """Xia & Frey Law (2008) with Looft et al. (2018)'s r during rest, written out with numpy."""
    ma, mf, mr = state
    if ma < target:
        c = LD * (target - ma) if mr > target - ma else LD * mr
    else:
        c = LR * (target - ma)
    rr = r * R if target <= rest_threshold else R
    return np.array([c - F * ma, F * ma - rr * mf, rr * mf - c])


def three_cc_fixed_point(target, F, R, LD):
    """Fixed point under a constant target > 0 (no rest): C = F M_A and F M_A = R M_F."""
    ma = LD * target / (LD + F)                       # C = LD (TL - M_A), if M_R > TL - M_A
    mf = F * ma / R
    mr = 1.0 - ma - mf
    if mr > target - ma:
        return np.array([ma, mf, mr])
    ma = 1.0 / (1.0 + F / R + F / LD)                 # C = LD M_R: the resting pool limits recruitment
    return np.array([ma, F * ma / R, F * ma / LD])


FAST = dict(F=0.2, R=0.1, r=4.0, LD=2.0, LR=3.0)


@pytest.mark.parametrize("target", [0.2, 0.8])
def test_three_compartment_steady_state(target):
    """Source: the analytic fixed point of the 3CC-r equations (both controller branches)."""
    fixed = three_cc_fixed_point(target, FAST["F"], FAST["R"], FAST["LD"])
    model = ThreeCompartmentFatigue(1, **FAST)
    rate = model.rate(t64(fixed)[:, None], t64([target]))
    np.testing.assert_allclose(rate.numpy(), 0.0, atol=1e-13)
    times = np.linspace(0.0, 250.0, 4)
    states = model.integrate(model.initial_state(dtype=torch.float64), t64(times),
                             torch.full((4, 1), target, dtype=torch.float64))
    np.testing.assert_allclose(states[-1, :, 0].numpy(), fixed, atol=1e-8)
    np.testing.assert_allclose(model.force_scale(states[-1]).numpy(), [1 - fixed[1]], atol=1e-8)


def kick_pattern(times, level=0.8, period=1.5, on=0.3):
    return np.where((times % period) < on - 1e-9, level, 0.0)


def test_three_compartment_matches_solve_ivp():
    """Source: scipy solve_ivp (DOP853, rtol 1e-12) on the 3CC-r ODEs written out here, interval by
    interval of the linearly interpolated target; compartments sum to 1."""
    params = dict(F=0.0146, R=0.0022, r=15.0, LD=10.0, LR=10.0)
    times = np.arange(0.0, 6.0 + 1e-9, 0.05)
    targets = np.stack([kick_pattern(times), 0.4 + 0.3 * np.sin(times)], axis=1)   # (T, 2)
    model = ThreeCompartmentFatigue(2, **params)
    states = model.integrate(model.initial_state(dtype=torch.float64), t64(times), t64(targets))
    for j in range(2):
        y = np.array([0.0, 0.0, 1.0])
        expected = [y]
        for k in range(len(times) - 1):
            t0, t1, a0, a1 = times[k], times[k + 1], targets[k, j], targets[k + 1, j]
            target = lambda t: a0 + (a1 - a0) * (t - t0) / (t1 - t0)  # noqa: E731
            # Inside an interval the target is 0 only if it is 0 at both ends.
            rest = a0 <= 0 and a1 <= 0
            sol = solve_ivp(lambda t, s: three_cc_rhs(s, 0.0 if rest else max(target(t), 1e-300), **params),
                            (t0, t1), y, method="DOP853", rtol=1e-12, atol=1e-14)
            y = sol.y[:, -1]
            expected.append(y)
        np.testing.assert_allclose(states[:, :, j].numpy(), np.array(expected), atol=1e-9)
    np.testing.assert_allclose(states.sum(-2).numpy(), 1.0, atol=1e-12)
    assert states[-1, 1].min() > 1e-3   # some fatigue has built up


def test_three_compartment_rest_closed_form_matches_solve_ivp():
    """Source: scipy solve_ivp of the 3CC-r ODEs at zero target (rest, R multiplied by r)."""
    params = dict(F=0.0146, R=0.0022, r=15.0, LD=10.0, LR=10.0)
    model = ThreeCompartmentFatigue(1, **params)
    start = np.array([0.3, 0.25, 0.45])
    durations = np.array([0.0, 0.05, 1.0, 30.0, 300.0])
    rested = model.rest(t64(start)[:, None].expand(5, 3, 1), t64(durations)[:, None])
    sol = solve_ivp(lambda t, s: three_cc_rhs(s, 0.0, **params), (0.0, durations[-1]), start,
                    method="Radau", t_eval=durations, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(rested[:, :, 0].numpy(), sol.y.T, atol=1e-9)


def test_three_compartment_gradcheck_and_batching():
    """Source: torch.autograd.gradcheck (finite differences); batched equals per-element runs."""
    model = ThreeCompartmentFatigue(2, F=[0.05, 0.1], R=[0.02, 0.03], r=5.0)
    times = t64(np.linspace(0.0, 1.0, 5))
    target = t64([[0.1, 0.6], [0.4, 0.5], [0.3, 0.8], [0.5, 0.2], [0.2, 0.3]]).requires_grad_(True)
    state0 = t64([[0.05, 0.1], [0.02, 0.05], [0.93, 0.85]])
    fn = lambda a: model.integrate(state0, times, a, method="rk4", options={"step_size": 0.05})[-1]  # noqa: E731
    assert torch.autograd.gradcheck(fn, (target,), eps=1e-6, atol=1e-9, rtol=1e-5)
    batch = torch.stack([target.detach(), target.detach().flip(0)])        # (2, T, n)
    together = model.integrate(state0, times, batch)
    for b in range(2):
        alone = model.integrate(state0, times, batch[b])
        np.testing.assert_allclose(together[b].numpy(), alone.numpy(), atol=1e-10)
    f32 = model.integrate(state0.float(), times.float(), batch.float())
    assert f32.dtype == torch.float32
    np.testing.assert_allclose(f32.numpy(), together.numpy(), atol=1e-5)


# ---- configuration -----------------------------------------------------------------------------------
@pytest.mark.parametrize("key,value", [("c3", -0.04), ("c2", 0.0), ("d6", 0.0097), ("d5", -1.0),
                                       ("d7", 6.3), ("c1", 20.0), ("d3", float("nan"))])
def test_giat_rejects_out_of_range_constants(key, value):
    """Source: Table 1's signs and the ranges eqs. 16–19 need; the error names the constant."""
    with pytest.raises(ConfigError, match=repr(key)):
        GiatFatigue(3, {key: value})


def test_configuration_errors_and_factory():
    """Source: the documented interface (names, types and shapes)."""
    with pytest.raises(ConfigError, match="'c9'"):
        GiatFatigue(3, {"c9": 1.0})
    with pytest.raises(ConfigError, match="'F'"):
        ThreeCompartmentFatigue(3, F=-0.1)
    with pytest.raises(ConfigError, match="'R'"):
        ThreeCompartmentFatigue(3, R=[0.1, 0.2])
    with pytest.raises(ConfigError, match="n_muscles"):
        GiatFatigue(0)
    with pytest.raises(ConfigError, match="unknown fatigue model"):
        make_fatigue("lactate", 3)
    with pytest.raises(ConfigError, match="invalid parameters"):
        make_fatigue("3cc-r", 3, tau=1.0)
    giat = make_fatigue("giat", 4, c3=0.05, switch_width=0.01)
    assert isinstance(giat, GiatFatigue) and giat.constants["c3"] == 0.05 and giat.constants["c1"] == C1
    assert isinstance(make_fatigue("3CC-r", 4, F=0.02), ThreeCompartmentFatigue)
    model = GiatFatigue(3)
    with pytest.raises(MotionError, match="n_muscles=3"):
        model.integrate(model.initial_state(), torch.arange(4.0), torch.ones(4, 2))
    with pytest.raises(MotionError, match="times"):
        model.integrate(model.initial_state(), torch.arange(5.0), torch.ones(4, 3))
    with pytest.raises(MotionError, match="increasing"):
        model.integrate(model.initial_state(), torch.tensor([0.0, 2.0, 1.0, 3.0]), torch.ones(4, 3))
    with pytest.raises(ConfigError, match="duration"):
        model.rest(model.initial_state(), -1.0)
