"""Options of the conversion after an effect written for the slope experiment: the longer double
support (``optim.effect_contact.double_support_extension``) and toe support
(``optim.effect_contact.heel_stance_fraction``), checked on synthetic contact schedules whose
result is known by hand; the friction cone (``optim.friction_coefficient``) on analytic forces;
and that every option is off by default (the other experiments and their checkpoints are
unchanged)."""
from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import yaml

from torchmsk.dynamics.schedule import extend_stance
from torchmsk.errors import ConfigError
from torchmsk.pipeline import Problem
from torchmsk.pipeline.config import config_hash, default_settings, parse_config
from torchmsk.pipeline.stages import effect_contact

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _schedule():
    """Two feet of two points each (heel, toe) over 10 frames at 0.1 s: the right foot is on the
    ground for frames 0-4 (its heel leaves after frame 2), the left from frame 4 on."""
    T, foot = 10, torch.tensor([0, 0, 1, 1])
    on = torch.zeros(T, 4, dtype=torch.bool)
    on[0:3, 0] = True          # right heel
    on[0:5, 1] = True          # right toe: the last on the ground
    on[4:, 2] = on[4:, 3] = True
    times = torch.arange(T, dtype=torch.float64) * 0.1
    prints = torch.randn(T, 4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    return on, prints, times, foot


def test_extension_keeps_the_last_points_riding_with_the_ground():
    """Analytic case: a 0.25 s extension after the right foot's lift-off at frame 5 adds frames 5
    and 6 (0.1 and 0.2 s after its last stance frame 4; frame 7 is 0.3 s after) for the toe only
    (the heel had left before); the footprints there are the last one moved by the belt velocity
    times the elapsed time; everything else is unchanged."""
    on, prints, times, foot = _schedule()
    belt = torch.tensor([-1.0, 0.0, 0.5], dtype=torch.float64)
    new_on, new_prints = extend_stance(on, prints, times, foot, 0.25, belt)
    expected = on.clone()
    expected[5:7, 1] = True
    assert torch.equal(new_on, expected)
    for j, dt in ((5, 0.1), (6, 0.2)):
        assert torch.allclose(new_prints[j, 1], prints[4, 1] + dt * belt, atol=1e-12)
    changed = torch.zeros(10, 4, dtype=torch.bool)
    changed[5:7, 1] = True
    assert torch.equal(new_prints[~changed], prints[~changed])
    assert torch.equal(on, _schedule()[0])          # the inputs are not modified


def test_extension_stops_at_the_next_touch_down_and_the_motions_end():
    """A foot that lands again within the extension gets no more than the gap; a lift-off near the
    last frame adds only the frames that exist (analytic schedules)."""
    on, prints, times, foot = _schedule()
    on[7:, 0] = on[7:, 1] = True                    # the right foot lands again at frame 7
    new_on, _ = extend_stance(on, prints, times, foot, 1.0)
    assert new_on[5:7, 1].all() and not new_on[5:7, 0].any()
    on2 = torch.zeros(4, 2, dtype=torch.bool)
    on2[:3, 0] = True
    new2, _ = extend_stance(on2, torch.zeros(4, 2, 3, dtype=torch.float64),
                            torch.arange(4, dtype=torch.float64) * 0.1, torch.tensor([0, 1]), 1.0)
    assert new2[:, 0].all() and not new2[:, 1].any()


def test_zero_extension_is_the_identity_and_negative_is_an_error():
    on, prints, times, foot = _schedule()
    new_on, new_prints = extend_stance(on, prints, times, foot, 0.0)
    assert torch.equal(new_on, on) and torch.equal(new_prints, prints)
    with pytest.raises(ConfigError, match="double_support_extension"):
        extend_stance(on, prints, times, foot, -0.1)


def test_effect_contact_options_are_off_by_default():
    """The shipped config leaves the schedule alone: default.yaml's effect_contact values are the
    identity, and with them the pipeline hands back the captured schedule and the same
    footprints; an unknown key is a ConfigError naming the group."""
    optim = yaml.safe_load((CONFIGS / "optim" / "default.yaml").read_text())
    assert optim["effect_contact"] == {"double_support_extension": 0.0, "extension_points": "last",
                                       "heel_stance_fraction": 1.0, "stance_shortening": [0.0],
                                       "stance_side": "right"}
    on, prints, times, foot = _schedule()

    class _Contact:
        pass
    contact = _Contact()
    contact.foot, contact.ground_velocity, contact.estimated_ground_velocity = foot, None, None
    contact.names = ["heel_r", "toe_r", "heel_l", "toe_l"]
    problem = Problem(None, None, contact, times.numpy(), None, on, prints, "synthetic")
    shipped = parse_config({}).optim.effect_contact
    phases, f = effect_contact(problem, shipped, prints)
    assert phases is on and f is prints
    longer = parse_config({"optim": {"effect_contact": {"double_support_extension": 0.15}}}).optim.effect_contact
    phases, f = effect_contact(problem, longer, prints)
    assert int(phases.sum()) > int(on.sum())
    with pytest.raises(ConfigError, match="optim.effect_contact has no key"):
        parse_config({"optim": {"effect_contact": {"toe_walk": 1}}})


def test_default_effect_contact_keeps_the_checkpoint_hash():
    """Runs checkpointed before the option existed still resume: the config hash with the default
    group equals the hash without it (and differs once an option is set)."""
    base = {"model": {"file": "m.osim"}, "optim": {"lm_steps": 60}}
    with_default = {"model": {"file": "m.osim"}, "optim": {"lm_steps": 60, "effect_contact": {
        "double_support_extension": 0.0, "extension_points": "last", "heel_stance_fraction": 1.0}}}
    assert config_hash(parse_config(base)) == config_hash(parse_config(with_default))
    with_default["optim"]["effect_contact"]["double_support_extension"] = 0.1
    assert config_hash(parse_config(base)) != config_hash(parse_config(with_default))


def test_heel_stance_fraction_lifts_the_heels_late_in_stance():
    """Analytic case: the left foot's stance covers frames 4-9 (6 frames); with fraction 0.5 its
    heel point is down for the first 3 and off after, the toe untouched; 0 removes the heels from
    every stance, 1 changes nothing; outside [0, 1] is an error."""
    from torchmsk.dynamics.schedule import limit_heel_stance
    on, _, _, foot = _schedule()
    names = ["heel_r", "toe_r", "heel_l", "toe_l"]
    half = limit_heel_stance(on, names, foot, 0.5)
    assert half[4:7, 2].all() and not half[7:, 2].any() and torch.equal(half[:, 3], on[:, 3])
    assert half[:2, 0].all() and not half[2:, 0].any()          # right stance 0-4: heel for 2 frames
    none = limit_heel_stance(on, names, foot, 0.0)
    assert not none[:, [0, 2]].any() and torch.equal(none[:, [1, 3]], on[:, [1, 3]])
    assert torch.equal(limit_heel_stance(on, names, foot, 1.0), on)
    with pytest.raises(ConfigError, match="heel_stance_fraction"):
        limit_heel_stance(on, names, foot, 1.5)


def test_friction_excess_is_the_force_outside_the_cone():
    """Analytic cases on a level ground (normal +y), μ = 0.5: f = (30, 40, 0) has |f_t| 30 > 20,
    excess 10 N; (10, 40, 0) is inside (0); a pulling (10, -5, 0) has no cone (10); a frame
    without contact counts 0. The option is off by default (μ = 0)."""
    from types import SimpleNamespace

    from torchmsk.optim.converter import MotionConverter
    assert default_settings().friction_coefficient == 0.0
    optim = yaml.safe_load((CONFIGS / "optim" / "default.yaml").read_text())
    assert optim["friction_coefficient"] == 0.0
    conv = MotionConverter.__new__(MotionConverter)
    conv.settings = default_settings(friction_coefficient=0.5)
    plane = SimpleNamespace(normal=torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    conv.feasibility = SimpleNamespace(contact=SimpleNamespace(plane=plane))
    f = torch.tensor([[30.0, 40.0, 0.0], [10.0, 40.0, 0.0], [10.0, -5.0, 0.0], [30.0, 40.0, 0.0]],
                     dtype=torch.float64)
    split = torch.stack([0.25 * f, 0.75 * f], -2)             # two feet share each frame's force
    balance = SimpleNamespace(loads=SimpleNamespace(force=split))
    contact = torch.tensor([[True], [True], [True], [False]])
    excess = conv.friction_excess(balance, contact)
    assert torch.allclose(excess, torch.tensor([10.0, 0.0, 10.0, 0.0], dtype=torch.float64), atol=1e-5)


def test_extension_of_every_point_delays_each_lift_off():
    """Analytic case: with ``points="all"`` and 0.15 s, the right heel (last down at frame 2) gains
    frame 3 and the right toe (last down at frame 4) frame 5, each riding with the belt from its
    own last footprint; an unknown mode is an error."""
    on, prints, times, foot = _schedule()
    belt = torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64)
    new_on, new_prints = extend_stance(on, prints, times, foot, 0.15, belt, points="all")
    expected = on.clone()
    expected[3, 0] = expected[5, 1] = True
    assert torch.equal(new_on, expected)
    assert torch.allclose(new_prints[3, 0], prints[2, 0] + 0.1 * belt, atol=1e-12)
    assert torch.allclose(new_prints[5, 1], prints[4, 1] + 0.1 * belt, atol=1e-12)
    with pytest.raises(ConfigError, match="extension_points"):
        extend_stance(on, prints, times, foot, 0.1, points="some")


def _lean_converter(model, gravity, weight=1.0, plane=None):
    """A MotionConverter around a stand-in feasibility: only what ``lean_offset`` reads."""
    from types import SimpleNamespace

    from torchmsk.dynamics.contact import GroundPlane
    from torchmsk.optim.converter import MotionConverter
    conv = MotionConverter.__new__(MotionConverter)
    conv.settings = default_settings(lean_weight=weight)
    plane = plane if plane is not None else GroundPlane((0.0, 1.0, 0.0), (0.0, 0.0, 0.0))
    conv.feasibility = SimpleNamespace(model=model, contact=SimpleNamespace(plane=plane),
                                       gravity=torch.as_tensor(gravity, dtype=torch.float64))
    return conv


class _PointMass:
    """A model whose centre of mass is its first three coordinates (a point mass)."""
    gravity = torch.tensor([0.0, -9.80665, 0.0], dtype=torch.float64)

    @staticmethod
    def enforce_couplers(q):
        return q

    @staticmethod
    def center_of_mass(q, kin=None):
        return q[..., :3]


def test_lean_offset_is_height_times_tan_of_the_slope():
    """Analytic case: a point mass at height h above a level ground, gravity turned by θ about the
    lateral axis (a slope rising along +x): its ground point along gravity lies h·tan θ behind the
    reference's (along the model's vertical gravity), so the offset is (0, −h tan θ) in the
    plane's (z, x) coordinates; a COM already h·tan θ ahead has no offset; an unchanged world and
    q = q_ref give zero. The option is off by default (default.yaml, as parsed)."""
    assert default_settings().lean_weight == 0.0
    optim = yaml.safe_load((CONFIGS / "optim" / "default.yaml").read_text())
    assert optim["lean_weight"] == 0.0
    theta, h = math.radians(30.0), 0.95
    g = 9.80665 * torch.tensor([-math.sin(theta), -math.cos(theta), 0.0], dtype=torch.float64)
    q_ref = torch.tensor([[0.3, h, 0.05], [0.8, h, -0.02]], dtype=torch.float64)
    conv = _lean_converter(_PointMass(), g)
    off = conv.lean_offset(q_ref, q_ref)
    expected = torch.tensor([[0.0, -h * math.tan(theta)]] * 2, dtype=torch.float64)
    assert torch.allclose(off, expected, atol=1e-12)
    ahead = q_ref + torch.tensor([h * math.tan(theta), 0.0, 0.0], dtype=torch.float64)
    assert torch.allclose(conv.lean_offset(ahead, q_ref), torch.zeros(2, 2, dtype=torch.float64), atol=1e-12)
    level = _lean_converter(_PointMass(), _PointMass.gravity)
    assert torch.equal(level.lean_offset(q_ref, q_ref), torch.zeros(2, 2, dtype=torch.float64))


def test_lean_offset_gradient_matches_finite_differences(data_root):
    """Finite differences (torch.autograd.gradcheck) of the lean offset of gait2392's whole-body
    centre of mass with respect to all coordinates, on two captured-like poses, under a 30° slope's
    gravity."""
    from torchmsk.model.model import load_model
    model = load_model(data_root / "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim")
    theta = math.radians(30.0)
    g = 9.80665 * torch.tensor([-math.sin(theta), -math.cos(theta), 0.0], dtype=torch.float64)
    conv = _lean_converter(model, g)
    gen = torch.Generator().manual_seed(1)
    q = model.enforce_couplers(0.2 * torch.randn(2, model.n_q, dtype=torch.float64, generator=gen))
    q_ref = q.detach().clone()
    q = q.detach().requires_grad_()
    assert torch.autograd.gradcheck(lambda x: conv.lean_offset(x, q_ref), (q,), eps=1e-6, atol=1e-6)


def test_default_lean_weight_keeps_the_checkpoint_hash():
    """Runs checkpointed before the options existed still resume: lean_weight and
    lean_start_steps 0 (top level or in optim.effect) hash like no key; a set weight changes the
    hash."""
    base = {"model": {"file": "m.osim"}, "optim": {"lm_steps": 60, "effect": {"lm_steps": None}}}
    zero = {"model": {"file": "m.osim"}, "optim": {"lm_steps": 60, "lean_weight": 0.0, "lean_start_steps": 0,
                                                   "effect": {"lm_steps": None, "lean_weight": 0}}}
    assert config_hash(parse_config(base)) == config_hash(parse_config(zero))
    zero["optim"]["effect"]["lean_weight"] = 1000.0
    assert config_hash(parse_config(base)) != config_hash(parse_config(zero))


def test_lean_start_leans_over_the_feet_on_their_footprints(data_root):
    """A standing gait2392 (the default pose, feet on the ground) under a 20° slope's gravity:
    its centre of mass starts h·tan 20° behind its level ground point (analytic, h its height
    above the ground); the kinematic lean start closes most of that gap (below 20 % of it inside,
    50 % at the two end frames) while the contact points stay within 1 cm of their footprints."""
    from types import SimpleNamespace

    from torchmsk.dynamics.contact import GroundContact
    from torchmsk.model.model import load_model
    from torchmsk.optim.converter import MotionConverter
    from torchmsk.optim.trajectory import BSplineTrajectory
    model = load_model(data_root / "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim")
    contact = GroundContact(model)
    T = 6
    q = torch.zeros(T, model.n_q, dtype=torch.float64)
    q = model.enforce_couplers(q)
    x = contact.positions(model.kinematics(q))
    contact.plane.point.copy_(x[0, :, 1].min() * contact.plane.normal)   # the ground under the soles
    footprints = x.detach()
    on = torch.ones(T, x.shape[1], dtype=torch.bool)
    theta = math.radians(20.0)
    g = 9.80665 * torch.tensor([-math.sin(theta), -math.cos(theta), 0.0], dtype=torch.float64)
    conv = MotionConverter.__new__(MotionConverter)
    MotionConverter.__init__(conv, SimpleNamespace(model=model, contact=contact, gravity=g),
                             default_settings(lean_weight=1e3, lean_start_steps=60))
    h = float(contact.plane.height(model.center_of_mass(q[:1]))[0])
    gap0 = conv.lean_offset(q, q)[:, 1]
    assert torch.allclose(gap0, torch.full((T,), -h * math.tan(theta), dtype=torch.float64), atol=1e-9)
    times = torch.arange(T, dtype=torch.float64) * 0.02
    traj = BSplineTrajectory.fit(times, q, knot_spacing=0.05)
    conv.lean_start(traj, q, on, footprints)
    q1 = traj()[0].detach()
    gap1 = conv.lean_offset(q1, q)[:, 1]
    assert gap1[1:-1].abs().max() < 0.2 * h * math.tan(theta)    # the ends: half-weight frames
    assert gap1.abs().max() < 0.5 * h * math.tan(theta)
    drift = (contact.positions(model.kinematics(model.enforce_couplers(q1))) - footprints).norm(dim=-1)
    assert drift.max() < 0.01
