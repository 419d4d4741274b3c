"""Plausibility metrics on hand-built motions with known values (a sliding foot, a floating body, a
penetrating foot, an accelerating body whose ZMP leaves the feet), GMD's running mean against
scipy's uniform_filter1d, captured < noised on the real subject01 walk (joints and model motions),
and the loss at its defaults on the real walk (τ_ext RMS ≤ 10 N·m)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.ndimage import uniform_filter1d

import torchmsk
from torchmsk.adapters.joints import model_joints
from torchmsk.adapters.skeletons import SMPL22
from torchmsk.errors import MotionError
from torchmsk.metrics.plausibility import (center_of_mass, floating, joint_metrics, model_metrics,
                                           penetration, pfc, skate, skating_ratio, zmp_outside)

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"
FPS = 20.0


def standing(T: int) -> torch.Tensor:
    """(T, 22, 3) a body standing still facing +Z, mirror-symmetric about x = 0: ankles 8 cm and
    toe joints 3 cm above the floor y = 0, toes 14 cm ahead of the ankles."""
    p = torch.zeros(22, 3, dtype=torch.float64)
    y = {0: 0.95, 3: 1.05, 6: 1.18, 9: 1.23, 12: 1.45, 15: 1.55, 13: 1.35, 16: 1.38, 18: 1.10, 20: 0.85,
         1: 0.88, 4: 0.48, 7: 0.08, 10: 0.03}
    x = {1: 0.09, 4: 0.09, 7: 0.09, 10: 0.09, 13: 0.08, 16: 0.18, 18: 0.20, 20: 0.21}
    for k, name in enumerate(SMPL22.names):
        left = k if name.startswith("left_") or name not in [n.replace("right_", "") for n in SMPL22.names] else None
        src = k if k in y else SMPL22.index(name.replace("right_", "left_"))
        sign = -1.0 if name.startswith("right_") else 1.0
        p[k] = torch.tensor([sign * x.get(src, 0.0), y[src], 0.14 if src == 10 else 0.0], dtype=torch.float64)
    return p.expand(T, 22, 3).clone()


def test_sliding_foot():
    """The left toe joint slides 5 cm per frame (1 m/s at 20 fps) on 8 frame pairs: Skate averages
    the displacement over the feet in contact (left 50 mm, right 0) = 25 mm on those pairs; GMD's
    ratio counts every sliding pair (its 5-pair running mean is ≥ 3/5 m/s at the ends)."""
    T = 30
    j = standing(T)
    step = torch.zeros(T, dtype=torch.float64)
    step[11:19] = 0.05                                  # pairs 10..17 move
    j[:, 10, 2] += torch.cumsum(step, 0)
    assert math.isclose(skate(j).item(), 25.0 * 8 / (T - 1), rel_tol=1e-12)
    assert math.isclose(skating_ratio(j, FPS).item(), 8 / (T - 1), rel_tol=1e-12)
    assert skate(standing(T)).item() == 0 and skating_ratio(standing(T), FPS).item() == 0
    # slower than 0.5 m/s is not skating; above 5 cm is not contact
    slow = standing(T)
    slow[:, 10, 2] += torch.cumsum(step * 0.4, 0)
    assert skating_ratio(slow, FPS).item() == 0
    high = j.clone()
    high[:, 10, 1] = 0.06
    assert skating_ratio(high, FPS).item() == 0 and skate(high).item() == 0


def test_floating_and_penetrating():
    """A body 10 cm up floats by its lowest joint's height (toe joints, 3 cm + 10 cm = 130 mm); a foot
    3 cm below the floor on 5 of 20 frames penetrates 30 mm on those (mean 7.5 mm)."""
    j = standing(20)
    up = j + j.new_tensor([0.0, 0.1, 0.0])
    assert math.isclose(floating(up).item(), 130.0, rel_tol=1e-12) and penetration(up).item() == 0
    down = j.clone()
    down[5:10, 10, 1] = -0.03
    assert math.isclose(penetration(down).item(), 30.0 * 5 / 20, rel_tol=1e-12)
    # the other frames float on the right toe (30 mm); the penetrating frames float on the same
    assert math.isclose(floating(down).item(), 30.0, rel_tol=1e-12)
    # toes 4 mm below: within the tolerance no penetration; Float is the lowest point *above* the
    # ground (UHC's definition): the ankles, 80 − 34 = 46 mm
    near = j - j.new_tensor([0.0, 0.034, 0.0])
    assert penetration(near).item() == 0 and math.isclose(floating(near).item(), 46.0, rel_tol=1e-9)


def test_pfc_closed_form():
    """EDGE's PFC: the root accelerating uniformly (normalised acceleration 1 on every frame), the left
    foot moving 2 cm and the right 3 cm per frame: PFC = 1e4 · 0.02 · 0.03 = 6; a root moving at a
    constant velocity (no acceleration) scores 0."""
    T = 25
    j = standing(T)
    t = torch.arange(T, dtype=torch.float64)
    j[:, 0, 2] += 0.5 * 0.01 * t ** 2                      # root: constant acceleration
    j[:, [7, 10], 0] += 0.02 * t[:, None]
    j[:, [8, 11], 0] += 0.03 * t[:, None]
    assert math.isclose(pfc(j, FPS).item(), 6.0, rel_tol=1e-9)
    still = standing(T)
    still[:, 0, 2] += 0.05 * t
    assert pfc(still, FPS).item() == 0


def test_zmp_outside_accelerating_body():
    """A rigid body translating with constant horizontal acceleration A along +Z: the cart-table ZMP
    is the COM's ground point shifted by −h·A/g; standing still it lies between the feet (0 %), with
    A = 8 m/s² it is behind the heels by (heel line − ZMP)."""
    T = 20
    assert zmp_outside(standing(T), FPS)[0].item() == 0
    A = 8.0
    t = torch.arange(T, dtype=torch.float64) / FPS
    j = standing(T)
    j[..., 2] += (0.5 * A * t ** 2)[:, None]
    share, dist = zmp_outside(j, FPS)
    c = center_of_mass(standing(1))[0]
    zmp_rel = c[2] - c[1] * A / 9.81                      # relative to the moving body
    heel = 0.0 - 0.35 * 0.14                               # 35 % of the ankle-toe length behind the ankle
    assert share.item() == 100.0
    assert math.isclose(dist.item(), 1000 * (heel - zmp_rel.item()), rel_tol=1e-9)


def test_center_of_mass_symmetric_and_translation():
    j = standing(3)
    c = center_of_mass(j)
    assert abs(c[0, 0]) < 1e-12 and 0.8 < c[0, 1] < 1.1
    assert torch.allclose(center_of_mass(j + j.new_tensor([1.0, 2.0, 3.0])), c + c.new_tensor([1.0, 2.0, 3.0]))


def test_skating_ratio_running_mean_matches_scipy():
    """GMD's definition written with scipy (uniform_filter1d, mode='constant'), on random feet."""
    g = torch.Generator().manual_seed(1)
    j = standing(40).repeat(3, 1, 1, 1)
    j[..., [10, 11], :] += 0.04 * torch.randn(3, 40, 2, 3, generator=g, dtype=torch.float64)
    j[..., [10, 11], 1] = j[..., [10, 11], 1].abs()
    for window in (5, 4):
        ours = skating_ratio(j, FPS, window=window).numpy()
        feet = j[..., [10, 11], :].numpy()
        v = np.linalg.norm(feet[:, 1:, :, :][..., [0, 2]] - feet[:, :-1, :, :][..., [0, 2]], axis=-1) * FPS
        avg = uniform_filter1d(v, size=window, axis=1, mode="constant", origin=0)
        h = feet[..., 1]
        on = (h[:, :-1] < 0.05) & (h[:, 1:] < 0.05)
        ref = (on & (v > 0.5) & (avg > 0.5)).any(-1).mean(-1)
        assert np.allclose(ours, ref) and ref.max() > 0


def test_bad_input():
    with pytest.raises(MotionError, match="J>=22"):
        joint_metrics(torch.zeros(10, 21, 3))
    with pytest.raises(MotionError, match="at least 3"):
        joint_metrics(standing(2))
    bad = standing(5)
    bad[2, 3, 0] = float("nan")
    with pytest.raises(MotionError, match="NaN"):
        joint_metrics(bad)


@pytest.fixture(scope="module")
def walk(data_root):
    model = torchmsk.load_model(data_root / PIPE / "OutputReference/subject01_simbody.osim")
    motion = torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot")
    q = torchmsk.motion_coordinates(torchmsk.lowpass_motion(torchmsk.resample_motion(motion, 60), 6), model)
    return model, q


def test_captured_better_than_noised_joints(walk):
    """Real walk (model joint centres, 20 fps, seen from the treadmill's belt — 1.15 m/s backwards,
    i.e. overground; the floor at each motion's typical lowest joint) vs the same + 2 cm Gaussian
    noise: every joint metric worse."""
    model, q = walk
    j = model_joints(model, q[::3])
    t = torch.arange(len(j), dtype=j.dtype) / FPS
    j = (j - (t[:, None] * j.new_tensor([-1.15, 0.0, 0.0]))[:, None, :])[None]
    noisy = j + 0.02 * torch.randn(j.shape, generator=torch.Generator().manual_seed(0), dtype=j.dtype)
    a, b = joint_metrics(j, FPS, ground="auto"), joint_metrics(noisy, FPS, ground="auto")
    for k in a:
        assert a[k].item() < b[k].item(), k


def test_real_walk_at_loss_defaults_and_model_metrics(walk):
    """At the loss's defaults (model curves, rigid tendon, no passive force) the captured walk — 6 Hz,
    its own scaled model, six 60-frame windows — needs τ_ext ≤ 10 N·m RMS (norm over the actuated
    coordinates; OpenSim 4.6's SO, same muscle model and measured GRFs, solves 120 of 121 frames),
    and scores better than its noised copy on every model metric."""
    model, q = walk
    loss = torchmsk.PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto")
    batch = torchmsk.windows(q, 60, stride=30)
    assert batch.shape[0] == 6
    with torch.no_grad():
        _, parts = loss(batch, fps=60, return_parts=True)
        tau_rms = parts.tau_ext.mean().sqrt().item() * loss.mass
        assert 1.0 < tau_rms <= 10.0
        noisy = batch + 0.01 * torch.randn(batch.shape, generator=torch.Generator().manual_seed(0), dtype=batch.dtype)
        _, parts_n = loss(noisy, fps=60, return_parts=True)
    a, b = model_metrics(parts, loss.mass), model_metrics(parts_n, loss.mass)
    for k in ("tau_ext_rms_Nm_kg", "infeasible_share", "effort", "balance_rms_Nm_kg"):
        assert (a[k].mean() < b[k].mean()).item(), k
    assert ((a["effort"] > 0) & (a["effort"] < 1)).all()
