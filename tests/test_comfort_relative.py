"""Comfort bands about the reference motion's mean (``optim.comfort_bands_about_mean``: a band
"reference mean ± X"): the residual on hand-built motions against the band worked out by hand
(rotations in degrees, a translation in m, a band cut to the coordinate's range), the band
following its reference, ``gradcheck`` of the block, the Gauss–Newton system against autograd and
central differences, the default leaving residuals and config hash unchanged, and the key's
validation."""
from __future__ import annotations

import math
import os

import pytest
import torch

from torchmsk.errors import ConfigError
from torchmsk.optim.converter import MotionConverter
from torchmsk.optim.feasibility import Feasibility
from torchmsk.optim.trajectory import BSplineTrajectory
from torchmsk.pipeline.config import config_hash, default_settings, parse_config

from conftest import check_gauss_newton_system

DEG = math.pi / 180.0


@pytest.fixture(scope="module")
def walk(data_root):
    from torchmsk import pipeline
    os.environ["TORCHMSK_DATA"] = str(data_root)
    return pipeline.load_problem({"motion": {"start": 0.9, "end": 1.1}})


def _converter(problem, **settings):
    feas = Feasibility(problem.model, problem.muscles, problem.contact, actuators=problem.actuators)
    return MotionConverter(feas, default_settings(progress=False, **settings))


def _comfort(conv, q, q_ref, walk):
    model = conv.feasibility.model
    n = len(q)
    return conv.kinematic_blocks(model.kinematics(q), q, q, q_ref, walk.phases[:n], walk.footprints[:n])[-1]


def _free(model) -> list[str]:
    return [c.name for c in model.spec.coordinates
            if not c.locked and c.name not in {cp.dependent for cp in model.spec.couplers}]


def test_band_about_the_reference_mean_by_hand(walk):
    """Reference lumbar extension −10°, −20°, −30° on three frames (mean −20°), X = 15°: the band
    is [−35°, −5°], so −40° and 0° exceed it by 5°, −20° not at all. pelvis_ty (a translation,
    m) with reference heights 0.90, 0.95, 1.00 m (mean 0.95) and X = 0.02 m: 1.00 m exceeds by
    0.03 m. knee_angle_r with reference mean 5° and X = 20°: [−15°, 25°] cut to the range's upper
    end (10°), so 12° exceeds it by 2° and −20° by 5°. Every other free coordinate: the 0.8 band of
    its range, held inside it here (q = its centre)."""
    model, w = walk.model, 30.0
    conv = _converter(walk, comfort_weight=w, comfort_bands_about_mean={
        "lumbar_extension": 15, "pelvis_ty": 0.02, "knee_angle_r": 20})
    idx, free = model.coordinate_index, _free(model)
    centre = 0.5 * (model.range_lo + model.range_hi)
    q_ref = centre.expand(3, -1).clone()
    q_ref[:, idx["lumbar_extension"]] = torch.tensor([-10.0, -20.0, -30.0], dtype=torch.float64) * DEG
    q_ref[:, idx["pelvis_ty"]] = torch.tensor([0.90, 0.95, 1.00], dtype=torch.float64)
    q_ref[:, idx["knee_angle_r"]] = 5.0 * DEG
    q = centre.expand(3, -1).clone()
    for k in range(model.n_q):                       # translations have no band by default: anywhere
        if model.spec.coordinates[k].motion_type != "rotational":
            q[:, k] = 0.3
    q[:, idx["lumbar_extension"]] = torch.tensor([-40.0, 0.0, -20.0], dtype=torch.float64) * DEG
    q[:, idx["pelvis_ty"]] = torch.tensor([1.00, 0.95, 0.94], dtype=torch.float64)
    q[:, idx["knee_angle_r"]] = torch.tensor([12.0, -20.0, 0.0], dtype=torch.float64) * DEG
    block = _comfort(conv, q, q_ref, walk)
    expected = torch.zeros(3, len(free), dtype=torch.float64)
    expected[:2, free.index("lumbar_extension")] = math.sqrt(w) * 5.0 * DEG
    expected[0, free.index("pelvis_ty")] = math.sqrt(w) * 0.03
    knee_hi = float(model.range_hi[idx["knee_angle_r"]])              # 10° (0.17453 rad in the file)
    assert knee_hi == pytest.approx(10.0 * DEG, abs=1e-5)
    expected[0, free.index("knee_angle_r")] = math.sqrt(w) * (12.0 * DEG - knee_hi)
    expected[1, free.index("knee_angle_r")] = math.sqrt(w) * 5.0 * DEG
    assert block.shape == (3, len(free))
    assert torch.allclose(block, expected, rtol=1e-12, atol=1e-12)


def test_band_follows_its_reference(walk):
    """The band moves with the reference: the same q against a reference shifted by +10° in
    lumbar extension (a new tensor) exceeds the shifted band where it did not exceed the first."""
    model = walk.model
    k = model.coordinate_index["lumbar_extension"]
    conv = _converter(walk, comfort_weight=1.0, comfort_bands_about_mean={"lumbar_extension": 5})
    q = walk.q[:4].clone()
    first = _comfort(conv, q, walk.q[:4], walk)
    col = _free(model).index("lumbar_extension")
    assert float(first[:, col].abs().max()) == 0.0        # the captured walk sways < 5° about its mean
    shifted = walk.q[:4].clone()
    shifted[:, k] += 10 * DEG
    mean = float(shifted[:, k].mean())
    lo = mean - 5 * DEG
    second = _comfort(conv, q, shifted, walk)
    assert torch.allclose(second[:, col], torch.relu(lo - q[:, k]), rtol=1e-12, atol=1e-15)
    assert float(second[:, col].min()) > 0


def test_gradcheck(walk):
    model = walk.model
    conv = _converter(walk, comfort_weight=2.0, comfort_bands_about_mean={"lumbar_extension": 1, "hip_flexion_r": 2})
    q_ref = walk.q[:3]
    q = (walk.q[:3] + 0.05).clone().requires_grad_()
    assert float(_comfort(conv, q.detach(), q_ref, walk).abs().sum()) > 0
    assert torch.autograd.gradcheck(lambda q: _comfort(conv, q, q_ref, walk), (q,))


def test_gauss_newton_system_with_the_band(walk):
    conv = _converter(walk, comfort_weight=50.0, comfort_bands_about_mean={"lumbar_extension": 0.5,
                                                                           "hip_flexion_l": 1.0})
    check_gauss_newton_system(conv, walk.times, walk.q, walk.phases, walk.footprints)


def test_default_leaves_residuals_and_hash_unchanged(walk):
    base = parse_config({})
    assert base.optim.settings.comfort_bands_about_mean == {}
    assert config_hash(parse_config({"optim": {"comfort_bands_about_mean": {}}})) == config_hash(base)
    assert config_hash(parse_config({"optim": {"comfort_bands_about_mean": {"lumbar_extension": 10}}})) \
        != config_hash(base)
    traj = BSplineTrajectory.fit(walk.times, walk.q, knot_spacing=0.05)
    with torch.no_grad():
        q, qd, qdd = (t + 0.01 for t in traj())
        args = (q, qd, qdd, walk.q, walk.phases, walk.footprints, qdd)
        off = _converter(walk).residuals(*args)[0]
        assert torch.equal(off, _converter(walk, comfort_bands_about_mean={"lumbar_extension": 3}).residuals(*args)[0])
        on = _converter(walk, comfort_weight=4.0).residuals(*args)[0]
        assert torch.equal(on, _converter(walk, comfort_weight=4.0, comfort_bands_about_mean={}).residuals(*args)[0])


@pytest.mark.parametrize("optim, match", [
    ({"comfort_bands_about_mean": {"lumbar_extension": 0}}, r"optim.comfort_bands_about_mean.lumbar_extension=0: "
                                                            r"must be a finite half-width > 0"),
    ({"comfort_bands_about_mean": {"lumbar_extension": -3}}, r"lumbar_extension=-3: must be a finite half-width"),
    ({"comfort_bands_about_mean": {"lumbar_extension": float("inf")}}, r"must be a finite half-width > 0"),
    ({"comfort_bands_about_mean": {"lumbar_extension": True}}, r"lumbar_extension=True: must be a finite"),
    ({"comfort_bands_about_mean": {"lumbar_extension": [-5, 5]}}, r"lumbar_extension=\[-5, 5\]: must be a finite"),
    ({"comfort_bands_about_mean": [1, 2]}, r"optim.comfort_bands_about_mean=\[1, 2\]: must be a mapping"),
    ({"comfort_bands": {"lumbar_extension": [-30, 0]}, "comfort_bands_about_mean": {"lumbar_extension": 10}},
     r"optim.comfort_bands_about_mean.lumbar_extension: lumbar_extension also has an explicit band "
     r"\(optim.comfort_bands.lumbar_extension\); give one"),
    ({"effect": {"comfort_bands_about_mean": {"lumbar_extension": -1}}},
     r"optim.effect.comfort_bands_about_mean.lumbar_extension=-1"),
])
def test_config_validated(optim, match):
    with pytest.raises(ConfigError, match=match):
        parse_config({"optim": optim})


def test_names_checked_against_the_model(walk):
    with pytest.raises(ConfigError, match="optim.comfort_bands_about_mean.lumbar_x: the model has no such coordinate"):
        _converter(walk, comfort_weight=1.0, comfort_bands_about_mean={"lumbar_x": 10})
