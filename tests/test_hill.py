"""The Hill musculotendon model (paper §5, eqs. 1–7, Appendix 2): equilibrium residuals, the
rigid-tendon limit, implicit-function gradients (gradcheck), OpenSim 4.6's force per unit
activation on the whole walk, activation from force, and strength scaling."""
from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

import torchmsk
from torchmsk.dynamics.tool import prepare_motion
from torchmsk.errors import ConfigError
from torchmsk.muscle.hill import HillMuscles, select_muscles

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"


@pytest.fixture(scope="module")
def walk(data_root):
    model = torchmsk.load_model(data_root / PIPE / "OutputReference/subject01_simbody.osim")
    prepared = prepare_motion(model, torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot"),
                              lowpass_hz=6.0, time_range=(0.5, 2.5))
    l_mt, r = model.moment_arms(prepared.q)
    v_mt = -(r @ prepared.qd[..., None])[..., 0]
    return model, prepared, l_mt, v_mt


@pytest.mark.parametrize("family,frames", [("degroote2016", slice(None, None, 5)),
                                           ("thelen2003", slice(None, None, 5)),
                                           ("millard2012", slice(0, 2))])
def test_equilibrium_residual_below_1e8_newton(walk, family, frames):
    model, _, l_mt, v_mt = walk
    h = HillMuscles(model.spec.muscles, family=family)
    l, v = l_mt[frames], v_mt[frames]
    for a in (0.0, 0.3, 1.0):
        A = torch.full_like(l, a)
        l_M = h.fiber_length(l, A, v)
        v_norm = h.normalized_velocity(v * h._cos_alpha(h.rigid_fiber_length(l)))
        fv = h.curves.force_velocity(v_norm, A).clamp(min=0.0)
        g, _ = h._residual(l_M / h.optimal_fiber_length, l, A, fv, None, None)
        slack = l_M >= h.rigid_fiber_length(l) - 1e-12      # tendon slack: f_T = 0, no balance to meet
        assert (g * h.max_isometric_force)[~slack].abs().max() < 1e-8
        f_T = h.tendon_force(l, A, v)
        assert (f_T[slack] < 1e-9).all() and (f_T >= 0).all()


def test_stiff_tendon_approaches_rigid_tendon(walk):
    """Analytic limit: as FmaxTendonStrain → 0 the elastic equilibrium force tends to the
    rigid-tendon force."""
    model, _, l_mt, v_mt = walk
    import copy
    stiff = copy.deepcopy(model.spec.muscles)
    for m in stiff:
        m.params["FmaxTendonStrain"] = 1e-5
    elastic = HillMuscles(stiff, family="thelen2003")
    rigid = HillMuscles(stiff, family="thelen2003", tendon="rigid")
    l, v = l_mt[::20], v_mt[::20]
    fe, fr = elastic.tendon_force(l, 1.0, v), rigid.tendon_force(l, 1.0, v)
    assert ((fe - fr).abs() / (1 + fr)).max() < 5e-3


def test_gradcheck_through_equilibrium_and_bounds(walk):
    model, _, l_mt, v_mt = walk
    h = HillMuscles(model.spec.muscles[:6], family="degroote2016")
    l = l_mt[:2, :6].clone().requires_grad_()
    v = v_mt[:2, :6].clone().requires_grad_()
    a = torch.rand(2, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0)).requires_grad_()
    assert torch.autograd.gradcheck(lambda x, y, z: h.tendon_force(x, y, z), (l, a, v))
    assert torch.autograd.gradcheck(lambda x, z: torch.cat(h.bounds(x, z), -1), (l, v))


def test_force_per_unit_activation_matches_opensim_static_optimization(walk, shared_reference):
    """OpenSim 4.6's calcInextensibleTendonActiveFiberForce(s, 1) at every frame of the SO run
    (so_force_per_unit_activation.csv): rigid tendon, F0 f_L f_V cos α, fibre velocity
    v_MT cos α (measured: 1.5e-7 N, 9e-11 relative)."""
    model, prepared, l_mt, v_mt = walk
    with open(shared_reference / "SO" / "so_force_per_unit_activation.csv") as f:
        rows = list(csv.reader(f))
    header, data = rows[0], np.array(rows[1:], float)
    assert np.abs(data[:, 0] - prepared.time).max() < 1e-9
    h = HillMuscles(model.spec.muscles, family="thelen2003", tendon="rigid", passive=False)
    ours = h.active_force_per_activation(l_mt, v_mt).numpy()
    ref = data[:, [header.index(n) for n in h.names]]
    assert (np.abs(ours - ref) / np.maximum(np.abs(ref), 1.0)).max() < 1e-9


@pytest.mark.parametrize("tendon", ["elastic", "rigid"])
def test_activation_from_force_inverts_the_model(walk, tendon):
    """Appendix 2 against the forward model: a -> f_T(a) -> activation(f_T) = a (DeGroote's
    force–velocity does not depend on activation, so the inverse is exact)."""
    model, _, l_mt, v_mt = walk
    h = HillMuscles(model.spec.muscles, family="degroote2016", tendon=tendon)
    l, v = l_mt[::30], v_mt[::30]
    a = torch.rand(l.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    f = h.tendon_force(l, a, v)
    f_min, f_max = h.bounds(l, v)
    ok = (f > f_min + 1.0) & (f_max - f_min > 5.0)          # well inside the bounds
    back = h.activation(f, l, v, clamp=True)
    assert (back - a)[ok].abs().max() < 1e-6
    with pytest.raises(ConfigError, match="outside"):
        h.activation(f_max * 1.5 + 10.0, l, v)


def test_strength_scales_the_contractile_force(walk):
    """Injury / fatigue (eq. 20): strength s scales f_max − f_min exactly with a rigid tendon."""
    model, _, l_mt, v_mt = walk
    h = HillMuscles(model.spec.muscles, family="degroote2016", tendon="rigid")
    f_min, f_max = h.bounds(l_mt[:5], v_mt[:5])
    right = select_muscles(h.names, side="right")
    assert len(right) == 46 and all(h.names[i].endswith("_r") for i in right)  # 43 leg + 3 trunk
    h.set_strength(0.2, right)
    g_min, g_max = h.bounds(l_mt[:5], v_mt[:5])
    assert torch.allclose(g_min, f_min)
    assert torch.allclose((g_max - g_min)[:, right], 0.2 * (f_max - f_min)[:, right])
    left = [i for i in range(h.n_muscles) if i not in right]
    assert torch.allclose(g_max[:, left], f_max[:, left])
    with pytest.raises(ConfigError, match="no muscle named"):
        select_muscles(h.names, muscles=["soleus_x"])
    with pytest.raises(ConfigError, match="\\[0, 1\\]"):
        h.set_strength(1.5)


@pytest.mark.parametrize("family", ["degroote2016", "thelen2003", "millard2012"])
def test_rigid_bounds_are_the_forces_at_no_and_full_activation(walk, family):
    """Eq. 7 with a rigid tendon: f_min = f_T(a = 0), f_max = f_T(a = 1) of the forward model."""
    model, _, l_mt, v_mt = walk
    h = HillMuscles(model.spec.muscles, family=family, tendon="rigid")
    l, v = l_mt[::20], v_mt[::20]
    f_min, f_max = h.bounds(l, v)
    assert torch.allclose(f_min, h.tendon_force(l, 0.0, v), rtol=1e-12, atol=1e-9)
    assert torch.allclose(f_max, h.tendon_force(l, 1.0, v), rtol=1e-12, atol=1e-9)
