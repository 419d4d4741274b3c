"""The converter's naturalness terms (issue #16): muscle effort, trunk orientation against gravity
and comfort bands — each on a hand-built case with a closed-form value, each residual block by
``gradcheck`` (float64), the Gauss–Newton system with all three on against autograd and central
differences, the defaults leaving the residuals bit-identical, and their config keys validated."""
from __future__ import annotations

import math
import os

import pytest
import torch

from torchmsk.errors import ConfigError
from torchmsk.muscle.hill import HillMuscles
from torchmsk.optim.converter import EFFORT_REGULARIZATION, MotionConverter
from torchmsk.optim.feasibility import Feasibility
from torchmsk.optim.trajectory import BSplineTrajectory
from torchmsk.pipeline.config import default_settings, parse_config

from conftest import check_gauss_newton_system

from tests.test_loss_closed_form import ARM_MASS, B, C, G, H, _model as pendulum_model


@pytest.fixture(scope="module")
def walk(data_root):
    from torchmsk import pipeline
    os.environ["TORCHMSK_DATA"] = str(data_root)
    return pipeline.load_problem({"motion": {"start": 0.9, "end": 1.1}})


def _converter(problem, gravity=None, regularization=0.0, **settings):
    feas = Feasibility(problem.model, problem.muscles, problem.contact, gravity=gravity,
                       actuators=problem.actuators, regularization=regularization)
    return MotionConverter(feas, default_settings(progress=False, **settings))


def _rot_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


# ---- effort -------------------------------------------------------------------------------------
def _pendulum(tmp_path, theta, f0, regularization=EFFORT_REGULARIZATION, **settings):
    model, length = pendulum_model(tmp_path, theta, f0)
    muscles = HillMuscles(model.spec.muscles, family="degroote2016", tendon="rigid", passive=False)
    feas = Feasibility(model, muscles, None, regularization=regularization)
    return model, length, feas, MotionConverter(feas, default_settings(progress=False, **settings))


@pytest.mark.parametrize("theta, f0", [(0.0, 100.0), (0.4, 60.0), (0.0, 50.0)])
def test_effort_of_a_held_pendulum_by_hand(tmp_path, theta, f0):
    """One muscle of moment arm r = b h cos θ / l holds the arm still against τ = m g c cos θ; its
    bounds are [0, F0] (fibre at its optimal length, rigid tendon, no passive force). The QP with
    the Tikhonov term ½ ε (f/F0)² gives f = τ r / (r² + ε/F0²) inside the bounds, F0 where that
    exceeds them (θ = 0, F0 = 50: F0 r < τ), so the effort residual is √w f/F0."""
    w = 7.0
    model, length, feas, conv = _pendulum(tmp_path, theta, f0, effort_weight=w)
    tau = ARM_MASS * G * C * math.cos(theta)
    r = B * H * math.cos(theta) / length
    f = min(tau * r / (r * r + EFFORT_REGULARIZATION / f0 ** 2), f0)
    q = torch.full((4, 1), theta, dtype=torch.float64)
    zero = torch.zeros_like(q)
    rho = math.sqrt(w) * conv.effort(feas(q, zero, zero, None))
    assert rho.shape == (4, 1)
    assert torch.allclose(rho, torch.full((4, 1), math.sqrt(w) * f / f0, dtype=torch.float64), rtol=1e-8, atol=0)


def test_effort_needs_the_qp_tikhonov_term(tmp_path):
    """Without it the QP's forces are not unique where muscles are redundant: refused, naming the key."""
    with pytest.raises(ConfigError, match="optim.effort_weight=1 needs the feasibility QP's Tikhonov term"):
        _pendulum(tmp_path, 0.0, 100.0, regularization=0.0, effort_weight=1.0)


def test_the_pipeline_gives_the_effort_its_tikhonov_term(walk):
    from torchmsk.effects import Body, World
    from torchmsk.pipeline.checkpoint import Task
    task = Task(walk, Body(walk.model, walk.muscles), World(walk.model.gravity.clone()), walk.q, walk.phases,
                walk.footprints, 0.05)
    assert task.converter(default_settings(progress=False)).feasibility.regularization == 0.0
    on = task.converter(default_settings(progress=False, effort_weight=1.0))
    assert on.feasibility.regularization == EFFORT_REGULARIZATION


def test_effort_gradcheck(tmp_path, walk):
    """The effort column against central differences: on the pendulum (one muscle, inside its
    bounds) and on gait2392 (92 muscles, two frames of the walk, q, q̇ and q̈ all varied)."""
    _, _, feas, conv = _pendulum(tmp_path, 0.2, 100.0, effort_weight=1.0)
    q = torch.tensor([[0.2], [0.3], [-0.1]], dtype=torch.float64, requires_grad=True)
    zero = torch.zeros(3, 1, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda q: conv.effort(feas(q, zero, zero, None, warm_start=False)), (q,))
    conv = _converter(walk, regularization=EFFORT_REGULARIZATION, effort_weight=1.0)
    traj = BSplineTrajectory.fit(walk.times, walk.q, knot_spacing=0.05)
    with torch.no_grad():
        x = [t[1:3].clone().requires_grad_() for t in traj()]
    contact = walk.phases[1:3]
    assert torch.autograd.gradcheck(
        lambda q, qd, qdd: conv.effort(conv.feasibility(q, qd, qdd, contact, warm_start=False)), x,
        eps=1e-6, atol=1e-5, rtol=1e-4)


# ---- trunk ---------------------------------------------------------------------------------------
def _tilted(model, coordinate: str, angle: float, T: int = 2) -> torch.Tensor:
    q = torch.zeros(T, model.n_q, dtype=torch.float64)
    q[:, model.coordinate_index[coordinate]] = angle
    return q


def test_trunk_offset_of_a_tilted_pose_by_hand(walk):
    """gait2392 at its zero pose has the torso's y axis along ground y (up); pelvis_tilt θ (the
    root's first rotation, about ground z) turns it to (−sin θ, cos θ, 0), so the residual's
    squared norm is w ‖u − e_y‖² = w (2 − 2 cos θ) = 4 w sin²(θ/2). With gravity turned by α
    about z (a slope), the same tilt θ = α is upright against it: zero; the zero pose is then
    α away."""
    model, w = walk.model, 250.0
    conv = _converter(walk, trunk_weight=w)
    ref = _tilted(model, "pelvis_tilt", 0.0)
    R0 = model.kinematics(ref).R[0, model.body_index["torso"]]
    assert torch.allclose(R0, torch.eye(3, dtype=torch.float64), atol=1e-12)     # the premise
    for theta in (0.3, -0.5):
        q = _tilted(model, "pelvis_tilt", theta)
        kin = model.kinematics(q)
        block = conv.kinematic_blocks(kin, q, q, ref, walk.phases[:2], walk.footprints[:2])[-1]
        assert block.shape == (2, 3)
        assert torch.allclose((block ** 2).sum(-1), torch.full((2,), 4 * w * math.sin(theta / 2) ** 2,
                                                                  dtype=torch.float64), rtol=1e-12)
    alpha = 0.2
    turned = _converter(walk, gravity=_rot_z(alpha) @ model.gravity, trunk_weight=1.0)
    upright = _tilted(model, "pelvis_tilt", alpha)
    assert turned.trunk_offset(model.kinematics(upright), ref).abs().max() < 1e-12
    off = turned.trunk_offset(model.kinematics(ref), ref)
    assert torch.allclose((off ** 2).sum(-1), torch.full((2,), 4 * math.sin(alpha / 2) ** 2, dtype=torch.float64),
                          rtol=1e-12)


def test_trunk_gradcheck(walk):
    model = walk.model
    conv = _converter(walk, gravity=_rot_z(0.1) @ model.gravity, trunk_weight=3.0)
    q = walk.q[1:3].clone().requires_grad_()
    ref = walk.q[:2]

    def trunk(q):
        return conv.kinematic_blocks(model.kinematics(q), q, q, ref, walk.phases[1:3], walk.footprints[1:3])[-1]
    assert torch.autograd.gradcheck(trunk, (q,))


def test_trunk_needs_a_torso(tmp_path):
    with pytest.raises(ConfigError, match=r"optim.trunk_weight=2: the model has no torso body \(none of torso, "
                                          r"thorax, trunk\)"):
        _pendulum(tmp_path, 0.0, 100.0, trunk_weight=2.0)


# ---- comfort -------------------------------------------------------------------------------------
def _comfort(conv, model, q, walk):
    return conv.kinematic_blocks(model.kinematics(q), q, q, q, walk.phases[:len(q)], walk.footprints[:len(q)])[-1]


def test_comfort_band_excess_by_hand(walk):
    """knee_angle_r a hundredth of a radian inside its upper limit hi: the band with fraction
    0.8 ends at mid + 0.4 (hi − lo), so the excess is 0.1 (hi − lo) − 0.01 rad; lumbar_extension
    with the explicit band [−30°, 10°] at 20° and −40° exceeds it by 10°; a translation (pelvis_tx
    far out) has no band by default; only free coordinates have columns. (A straight knee is
    outside the 0.8 band of gait2392's [−120°, 10°] knee range — it ends at −3° — so the left
    knee is held bent here: explicit bands are what a normative knee range needs.)"""
    model, w = walk.model, 40.0
    spec = {c.name: c for c in model.spec.coordinates}
    lo, hi = spec["knee_angle_r"].range
    conv = _converter(walk, comfort_weight=w, comfort_bands={"lumbar_extension": [-30, 10]})
    free = [c.name for c in model.spec.coordinates
            if not c.locked and c.name not in {cp.dependent for cp in model.spec.couplers}]
    q = torch.zeros(3, model.n_q, dtype=torch.float64)
    q[:, model.coordinate_index["knee_angle_r"]] = hi - 0.01
    q[:, model.coordinate_index["lumbar_extension"]] = torch.tensor([20.0, -40.0, 0.0], dtype=torch.float64) * math.pi / 180
    q[:, model.coordinate_index["pelvis_tx"]] = 4.9
    q[:, model.coordinate_index["knee_angle_l"]] = -0.5      # a straight knee (0) is outside its 0.8 band
    block = _comfort(conv, model, q, walk)
    assert block.shape == (3, len(free))
    expected = torch.zeros(3, len(free), dtype=torch.float64)
    expected[:, free.index("knee_angle_r")] = math.sqrt(w) * (0.1 * (hi - lo) - 0.01)
    expected[:2, free.index("lumbar_extension")] = math.sqrt(w) * 10 * math.pi / 180
    assert torch.allclose(block, expected, rtol=1e-12, atol=1e-12)


def test_comfort_gradcheck(walk):
    model = walk.model
    conv = _converter(walk, comfort_weight=2.0, comfort_fraction=0.3)
    q = walk.q[1:3].clone().requires_grad_()
    assert float(_comfort(conv, model, q.detach(), walk).abs().sum()) > 0     # some coordinates outside
    assert torch.autograd.gradcheck(lambda q: _comfort(conv, model, q, walk), (q,))


def test_comfort_bands_checked_against_the_model(walk):
    with pytest.raises(ConfigError, match="optim.comfort_bands.knee_x: the model has no such coordinate"):
        _converter(walk, comfort_weight=1.0, comfort_bands={"knee_x": [0, 10]})
    with pytest.raises(ConfigError, match=r"optim.comfort_bands.knee_angle_r=\[-30, 40\]: must lie inside the "
                                          r"coordinate's range \[-120, 10\] deg"):
        _converter(walk, comfort_weight=1.0, comfort_bands={"knee_angle_r": [-30, 40]})


# ---- config --------------------------------------------------------------------------------------
@pytest.mark.parametrize("optim, match", [
    ({"effort_weight": -1}, r"optim.effort_weight=-1: must be >= 0"),
    ({"trunk_weight": -0.5}, r"optim.trunk_weight=-0.5: must be >= 0"),
    ({"comfort_weight": -2}, r"optim.comfort_weight=-2: must be >= 0"),
    ({"comfort_fraction": 0}, r"optim.comfort_fraction=0: must be in \(0, 1\]"),
    ({"comfort_fraction": 1.5}, r"optim.comfort_fraction=1.5: must be in \(0, 1\]"),
    ({"lbfgs_max_step": 0}, r"optim.lbfgs_max_step=0: must be > 0"),
    ({"comfort_bands": {"lumbar_extension": [10, -30]}}, r"optim.comfort_bands.lumbar_extension=\[10, -30\]: lo must "
                                                         r"be below hi"),
    ({"comfort_bands": {"lumbar_extension": [10]}}, r"optim.comfort_bands.lumbar_extension=\[10\]: must be two finite"),
    ({"comfort_bands": {"lumbar_extension": [0, float("nan")]}}, r"must be two finite numbers"),
    ({"comfort_bands": [1, 2]}, r"optim.comfort_bands=\[1, 2\]: must be a mapping"),
    ({"effect": {"trunk_weight": -1}}, r"optim.effect.trunk_weight=-1: must be >= 0"),
])
def test_config_keys_validated(optim, match):
    with pytest.raises(ConfigError, match=match):
        parse_config({"optim": optim})


def test_terms_at_their_defaults_leave_hash_and_residuals_unchanged(walk):
    """Off (weight 0), the terms add no column and change no value: the residuals are bit-identical
    to those of settings whose band parameters differ, and the config hash ignores the new keys at
    their defaults; each term on adds its columns (effort 1, trunk 3, comfort one per free
    coordinate)."""
    from torchmsk.pipeline.config import config_hash
    base = parse_config({})
    spelled = parse_config({"optim": {"effort_weight": 0.0, "trunk_weight": 0, "comfort_weight": 0,
                                      "comfort_fraction": 0.8, "comfort_bands": {}, "lbfgs_max_step": 0.1}})
    assert config_hash(spelled) == config_hash(base)
    assert config_hash(parse_config({"optim": {"trunk_weight": 1.0}})) != config_hash(base)
    traj = BSplineTrajectory.fit(walk.times, walk.q, knot_spacing=0.05)
    with torch.no_grad():
        q, qd, qdd = (t + 0.01 for t in traj())
    args = (q, qd, qdd, walk.q, walk.phases, walk.footprints, qdd)

    def rho(**settings):
        with torch.no_grad():
            return _converter(walk, **settings).residuals(*args)[0]
    off = rho()
    assert torch.equal(off, rho(comfort_fraction=0.3, comfort_bands={"lumbar_extension": [-5, 5]}, lbfgs_max_step=3.0))
    n_free = int((~(walk.model.locked | walk.model.dependent)).sum())
    assert rho(trunk_weight=1.0).shape[-1] == off.shape[-1] + 3
    assert rho(comfort_weight=1.0).shape[-1] == off.shape[-1] + n_free
    with torch.no_grad():
        effort = _converter(walk, regularization=EFFORT_REGULARIZATION, effort_weight=1.0).residuals(*args)[0]
    assert effort.shape[-1] == off.shape[-1] + 1


# ---- the Gauss–Newton system with the terms on ---------------------------------------------------
def test_gauss_newton_system_with_the_terms_on(walk):
    """As tests/test_convert.py's check of the LM stage, with effort, trunk (gravity turned 5°)
    and comfort on: g = Jᵀr is half the autograd gradient of the objective, and H = JᵀJ matches
    the Jacobian-vector products of the weighted residuals by central differences."""
    model = walk.model
    conv = _converter(walk, gravity=_rot_z(5 * math.pi / 180) @ model.gravity, regularization=EFFORT_REGULARIZATION,
                      effort_weight=2.0, trunk_weight=300.0, comfort_weight=50.0, comfort_fraction=0.5)
    check_gauss_newton_system(conv, walk.times, walk.q, walk.phases, walk.footprints)
