"""JointsToModel: joints made by the model's own FK from the subject01 walk → recovered coordinates
(hip/knee/ankle within 2° RMS) and FK joints within 1 cm RMS; Y/Z-up; coordinate limits; the
implicit gradient against gradcheck's finite differences of the IK and a directional finite
difference on real frames; PhysiologicalLoss.from_joints / from_humanml3d; bad input."""
from __future__ import annotations

import math

import pytest
import torch

import torchmsk
from torchmsk.adapters.humanml3d import joints_to_features
from torchmsk.adapters.joints import JointsToModel, model_joints
from torchmsk.errors import ConfigError, MotionError

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"


@pytest.fixture(scope="module")
def walk(data_root):
    model = torchmsk.load_model(data_root / PIPE / "OutputReference/subject01_simbody.osim")
    motion = torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot")
    q = torchmsk.motion_coordinates(torchmsk.resample_motion(motion, 20), model)
    return model, q, model_joints(model, q)


def test_recovers_the_walk(walk):
    """Joints made by the model's FK: the hip (3 angles), knee and ankle angles of both legs within 2°
    RMS of the captured coordinates together; each within 1°, but for the hip rotation, which the
    joints see only through the foot while the knee is straight (JointsToModel's prior; < 6°); the
    fitted model's joints within 1 cm RMS of the input."""
    model, q, j = walk
    qr = JointsToModel(model)(j)
    names = model.coordinate_names
    idx = [names.index(f"{c}_{s}") for s in "rl" for c in ("hip_flexion", "hip_adduction", "hip_rotation",
                                                           "knee_angle", "ankle_angle")]
    err = torch.rad2deg(qr[:, idx] - q[:, idx])
    assert err.pow(2).mean().sqrt() < 2.0
    per = err.pow(2).mean(0).sqrt()
    for k, i in enumerate(idx):
        assert per[k] < (6.0 if "hip_rotation" in names[i] else 1.0), (names[i], per[k])
    fit = (model_joints(model, qr) - j).norm(dim=-1).pow(2).mean().sqrt().item()
    assert fit < 0.01


def test_z_up_and_detection(walk):
    """The same joints given Z-up ((x, y, z) → (x, −z, y)) with up='z' give the same coordinates;
    Z-up joints declared Y-up are refused with a message naming the axis."""
    model, q, j = walk
    jz = torch.stack([j[..., 0], -j[..., 2], j[..., 1]], -1)
    a = JointsToModel(model)(j[:10])
    b = JointsToModel(model, up="z")(jz[:10])
    assert (a - b).abs().max() < 1e-8
    with pytest.raises(MotionError, match=r"up='y'.*\+Z"):
        JointsToModel(model)(jz[:10])


def test_knee_sign_and_limits(walk):
    """A knee bent backwards (joints by FK with the right knee hyperextended 35°, past its 10° range
    limit) cannot be reached: the knee stops at the limit, and holds there in the gradient."""
    model, q, j = walk
    k = model.coordinate_names.index("knee_angle_r")
    qb = q[20:23].clone()
    qb[:, k] = math.radians(35.0)
    x = model_joints(model, qb).requires_grad_()
    qh = JointsToModel(model)(x)
    assert torch.allclose(qh[:, k].detach(), model.range_hi[k].expand(3))
    g, = torch.autograd.grad(qh[:, k].sum(), x)
    assert g.abs().max() == 0
    # within the range the knee is free: its gradient is not zero
    qf = JointsToModel(model)(model_joints(model, q[20:23]).requires_grad_())
    assert qf[:, k].max() < model.range_hi[k] - 0.05


def test_gradcheck_joints_to_model(walk):
    """Implicit-function gradient vs gradcheck's finite differences of the IK (float64, 3 frames of
    joints off the model's own by a few mm, so that the exact Hessian's second-order term counts)."""
    model, q, j = walk
    g = torch.Generator().manual_seed(0)
    x = (j[30:33] + 0.005 * torch.randn(j[30:33].shape, generator=g, dtype=j.dtype)).requires_grad_()
    ik = JointsToModel(model, iterations=200, tol=1e-13)
    assert torch.autograd.gradcheck(ik, (x,), eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)


def test_implicit_gradient_vs_directional_finite_difference(walk):
    """uᵀ (dq/dx) v by the backward against (q(x + εv) − q(x − εv)) / 2ε on real frames with 1 cm noise."""
    model, q, j = walk
    g = torch.Generator().manual_seed(1)
    x = j[40:45] + 0.01 * torch.randn(j[40:45].shape, generator=g, dtype=j.dtype)
    v = torch.randn(x.shape, generator=g, dtype=x.dtype)
    u = torch.randn(x.shape[:-2] + (model.n_q,), generator=g, dtype=x.dtype)
    ik = JointsToModel(model, iterations=200, tol=1e-13)
    xg = x.clone().requires_grad_()
    analytic = (torch.autograd.grad((ik(xg) * u).sum(), xg)[0] * v).sum()
    eps = 1e-6
    fd = ((ik(x + eps * v) - ik(x - eps * v)) * u).sum() / (2 * eps)
    assert math.isclose(analytic.item(), fd.item(), rel_tol=1e-5)


def test_from_joints_and_humanml3d(walk):
    """PhysiologicalLoss.from_joints: per-sample losses (B,) and parts; from_humanml3d on the same
    motion's HumanML3D features gives the same value as from_joints on the recovered joints; a
    directional gradcheck (float64, fixed contact labels) through IK + loss."""
    model, q, j = walk
    batch = torch.stack([j[0:12], j[10:22]])
    loss = torchmsk.PhysiologicalLoss.from_joints(model, skeleton="smpl22", fps=20)
    value, parts = loss(batch, return_parts=True)
    assert value.shape == (2,) and parts.tau_ext.shape == (2, 12) and torch.isfinite(value).all()
    feats = joints_to_features(batch)
    from torchmsk.adapters.humanml3d import features_to_joints
    h = torchmsk.PhysiologicalLoss.from_humanml3d(model)
    assert torch.allclose(h(feats), loss(features_to_joints(feats)), rtol=1e-9)
    mean, std = feats.mean((0, 1)), feats.std((0, 1)) + 0.1           # a model's normalised output
    hn = torchmsk.PhysiologicalLoss.from_humanml3d(model, mean=mean, std=std)
    assert torch.allclose(hn((feats - mean) / std), h(feats), rtol=1e-9)
    with pytest.raises(ConfigError, match="both mean and std"):
        torchmsk.PhysiologicalLoss.from_humanml3d(model, mean=mean)
    x0 = batch[:1, :4]
    with torch.no_grad():
        contact = loss(x0, return_parts=True)[1].contact
    basis = torch.randn((3,) + x0.shape, generator=torch.Generator().manual_seed(2), dtype=x0.dtype) * 0.01
    z = torch.zeros(3, dtype=x0.dtype, requires_grad=True)
    tight = torchmsk.PhysiologicalLoss.from_joints(model, fps=20, iterations=200, tol=1e-13)
    f = lambda z: tight(x0 + torch.einsum("k,k...->...", z, basis), contact=contact)
    assert torch.autograd.gradcheck(f, (z,), eps=1e-6, atol=1e-6, rtol=1e-3)


def test_bad_input(walk):
    model, q, j = walk
    ik = JointsToModel(model)
    with pytest.raises(MotionError, match=r"\(\.\.\., T, 22, 3\)"):
        ik(j[..., :2])
    with pytest.raises(MotionError, match="at least 3"):
        ik(j[:2])
    bad = j[:5].clone()
    bad[1, 4, 0] = float("nan")
    with pytest.raises(MotionError, match="NaN"):
        ik(bad)
    with pytest.raises(ConfigError, match="unknown skeleton 'smpl24'"):
        JointsToModel(model, skeleton="smpl24")
    with pytest.raises(ConfigError, match="up must be"):
        JointsToModel(model, up="x")
    with pytest.raises(MotionError, match="263"):
        torchmsk.PhysiologicalLoss.from_humanml3d(model)(torch.zeros(1, 10, 262, dtype=torch.float64))


def test_rajagopal_full_body(data_root):
    """Rajagopal2016 (arms: shoulders, elbows, wrists on humerus, ulna, hand): joints of its own FK
    along a made-up motion (hip, knee, arm, elbow, trunk, a 143° turn) → coordinates within 0.5°."""
    m = torchmsk.load_model(data_root / "opensim-models/Models/Rajagopal/Rajagopal2016.osim")
    names = m.coordinate_names
    t = torch.linspace(0, 1, 8, dtype=m.dtype)
    q = m.default_pose().expand(8, -1).clone()
    moves = {"hip_flexion_r": 0.5, "knee_angle_r": 0.8, "arm_flex_r": 0.4, "elbow_flex_r": 0.9,
             "lumbar_extension": -0.2, "pelvis_rotation": 2.5}
    for c, a in moves.items():
        q[:, names.index(c)] = a * t + 0.05
    q = m.enforce_couplers(q)
    qr = JointsToModel(m)(model_joints(m, q))
    for c in moves:
        i = names.index(c)
        assert (qr[:, i] - q[:, i]).abs().max() < math.radians(0.5), c


def test_float32_matches_float64(walk, data_root):
    """The same joints through from_joints in float32 (model.float()) and float64: losses within 1 %,
    finite gradients."""
    model, q, j = walk
    batch = torch.stack([j[0:20], j[30:50]])
    v64 = torchmsk.PhysiologicalLoss.from_joints(model, fps=20)(batch)
    m32 = torchmsk.load_model(data_root / PIPE / "OutputReference/subject01_simbody.osim").float()
    x = batch.float().requires_grad_()
    v32 = torchmsk.PhysiologicalLoss.from_joints(m32, fps=20)(x)
    v32.sum().backward()
    assert v32.dtype == torch.float32 and torch.isfinite(x.grad).all()
    assert torch.allclose(v32.double(), v64, rtol=1e-2)


def test_gauss_newton_hessian_close_at_small_residual(walk):
    """hessian='gauss-newton' drops the residual-curvature term: on the model's own FK joints (fitted
    to under 1 mm; the priors leave a small residual) its gradient stays within 5 % of the exact
    one (3.4 %); on joints 2 cm off it is far off (88 %)."""
    model, q, j = walk
    u = torch.randn(3, model.n_q, generator=torch.Generator().manual_seed(3), dtype=j.dtype)

    def gap(x):
        g = {}
        for hessian in ("gauss-newton", "exact"):
            xg = x.clone().requires_grad_()
            (JointsToModel(model, hessian=hessian)(xg) * u).sum().backward()
            g[hessian] = xg.grad
        return ((g["gauss-newton"] - g["exact"]).norm() / g["exact"].norm()).item()
    x0 = j[10:13]
    clean = gap(x0)
    noisy = gap(x0 + 0.02 * torch.randn(x0.shape, generator=torch.Generator().manual_seed(4), dtype=j.dtype))
    assert clean < 0.05 and noisy > 3 * clean, (clean, noisy)


def test_fit_mixed_lengths_equals_forward(walk):
    """JointsToModel.fit on motions of different lengths (3, 17, 40 frames: all their frames in one
    IK batch) gives each motion's coordinates from forward on it alone."""
    model, q, j = walk
    motions = [j[5:8], j[20:37], j[40:80]]
    ik = JointsToModel(model)
    for m, qf in zip(motions, ik.fit(motions)):
        assert qf.shape == (len(m), model.n_q)
        assert (qf - ik(m)).abs().max() < 1e-12


def test_warm_start_reaches_the_cold_minimum(walk):
    """Frames warm-started from their interpolated neighbours (stride 8) end at the minimum each
    frame reaches from the default pose (stride 1), on joints with 1 cm noise."""
    model, q, j = walk
    x = j[:60] + 0.01 * torch.randn(j[:60].shape, generator=torch.Generator().manual_seed(5), dtype=j.dtype)
    warm = JointsToModel(model, iterations=200, tol=1e-12, stride=8)(x)
    cold = JointsToModel(model, iterations=200, tol=1e-12, stride=1)(x)
    assert (warm - cold).abs().max() < 1e-8


def test_heading_stays_continuous_past_180(walk):
    """A body turning through 180° (pelvis_rotation 150° → 250° over the frames): the recovered
    heading is continuous (no 360° jump, so the loss's finite differences stay sane) and equals
    the coordinates the joints were made from."""
    model, q, j = walk
    k = model.coordinate_names.index("pelvis_rotation")
    qt = q[:40].clone()
    qt[:, k] = torch.linspace(math.radians(150), math.radians(250), 40, dtype=q.dtype)
    qr = JointsToModel(model)(model_joints(model, qt))
    assert torch.diff(qr[:, k]).abs().max() < math.radians(5)
    assert (qr[:, k] - qt[:, k]).abs().max() < math.radians(0.5)


def test_scale_to_bone_lengths(walk, data_root):
    """scale='bones' on joints made by the FK of the model scaled by OpenSim's rules
    (torchmsk.optim.scale.scale_model: a factor per segment, 0.9-1.2; the virtual markers scale
    with their bodies, as OpenSim's markers do): the segment factors recovered within 1 %; the
    hip/knee/ankle coordinates within 2° RMS (the fixed body misses them by ~6°); the scaled map
    reproduces the scaled model's joints exactly at the true factors; gradcheck through it (the
    factors' dependence on the joints included)."""
    from torchmsk.adapters.joints import SEGMENTS, JointMap, _combine
    from torchmsk.optim.scale import scale_model
    model, q, _ = walk
    truth = {"pelvis": 1.1, "thigh_r": 0.9, "shank_r": 1.05, "foot_r": 1.2, "thigh_l": 0.93,
             "shank_l": 1.07, "foot_l": 0.95, "trunk": 1.15}
    bodies = {b: truth[s] for s, (_, _, bs) in SEGMENTS.items() if s in truth for b in bs if b in model.body_names}
    scaled = scale_model(model, {b: (v, v, v) for b, v in bodies.items()})
    ik = JointsToModel(model, scale="bones")
    assert sorted(ik.segments) == sorted(truth)
    jm = ik.jmap
    grow = torch.tensor([bodies.get(model.body_names[int(b)], 1.0) for b in jm.body], dtype=q.dtype)
    j = model_joints(scaled, q, jmap=JointMap(jm.body, jm.local * grow[:, None], jm.weight))
    s = ik.scale_factors(j)
    expected = torch.tensor([truth[k] for k in ik.segments], dtype=q.dtype)
    assert ((s - expected).abs() / expected).max() < 0.01, s
    C = ik._weights_map(expected.expand(len(q), -1))
    _, xb, _ = model.point_kinematics(q, ik._body, ik._local)
    assert (_combine(C, xb) - j).abs().max() < 1e-10
    names = model.coordinate_names
    idx = [names.index(f"{c}_{sd}") for sd in "rl" for c in ("hip_flexion", "hip_adduction", "hip_rotation",
                                                            "knee_angle", "ankle_angle")]
    rms = lambda qr: torch.rad2deg(qr[:, idx] - q[:, idx]).pow(2).mean().sqrt()
    assert rms(ik(j)) < 2.0 and rms(JointsToModel(model)(j)) > 4.0
    x = (j[30:33] + 0.005 * torch.randn(j[30:33].shape, generator=torch.Generator().manual_seed(6),
                                        dtype=j.dtype)).requires_grad_()
    tight = JointsToModel(model, iterations=200, tol=1e-13, scale="bones")
    assert torch.autograd.gradcheck(tight, (x,), eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)
    with pytest.raises(ConfigError, match="scale must be"):
        JointsToModel(model, scale="height")


def test_pcg_against_a_direct_solve():
    """The backward's batched preconditioned CG (_pcg) against torch.linalg.solve on random SPD
    systems (preconditioned by their diagonals); a row with an indefinite matrix is reported as
    not met (the backward then solves it with the dense Hessian)."""
    from torchmsk.adapters.joints import _pcg
    g = torch.Generator().manual_seed(7)
    n = 12
    B = torch.randn(5, n, n, generator=g, dtype=torch.float64)
    A = B @ B.mT + 0.1 * torch.eye(n, dtype=torch.float64)
    A[4] = torch.diag(torch.linspace(-1.0, 1.0, n, dtype=torch.float64))        # indefinite
    b = torch.randn(5, n, generator=g, dtype=torch.float64)
    d = torch.diagonal(A, dim1=-2, dim2=-1).abs().clamp_min(0.1)
    L = torch.linalg.cholesky(torch.diag_embed(d))
    for start in (torch.zeros_like(b), torch.randn(b.shape, generator=g, dtype=b.dtype), None):   # None: zero,
        u, met = _pcg(lambda v: (A @ v[..., None])[..., 0], b, L, start, 1e-12, 4 * n)    # no first product
        assert met[:4].all() and not met[4]
        assert torch.allclose(u[:4], torch.linalg.solve(A[:4], b[:4]), rtol=1e-8, atol=1e-10)
