"""Forward kinematics and body Jacobians.

Independent sources: OpenSim 4.6's muscle lengths at the shared poses pin the kinematics (see
test_muscle_paths.py); here the analytic Jacobians are checked against finite differences of the
body poses, and gradcheck runs through arm26 in float64.
"""
from __future__ import annotations

import pytest
import torch

import torchmsk

GAIT = "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim"
RAJAGOPAL = "opensim-models/Models/Rajagopal/Rajagopal2016.osim"
ARM = "opensim-models/Models/Arm26/arm26.osim"


def _random_pose(model, n, seed=0, scale=0.4):
    g = torch.Generator().manual_seed(seed)
    return model.default_pose() + scale * torch.randn(n, model.n_q, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("key", [GAIT, RAJAGOPAL, ARM])
def test_jacobians_match_finite_differences(data_root, key):
    model = torchmsk.load_model(data_root / key)
    q = _random_pose(model, 3)
    kin = model.kinematics(q, jacobians=True)
    h = 1e-6
    for i in range(model.n_q):
        dq = torch.zeros(model.n_q, dtype=torch.float64)
        dq[i] = h
        Rp, pp = model.body_poses(q + dq)
        Rm, pm = model.body_poses(q - dq)
        v = (pp - pm) / (2 * h)
        dR = (Rp - Rm) / (2 * h)
        W = dR @ kin.R.transpose(-1, -2)                  # [w]x
        w = torch.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], -1)
        if model.dependent[i]:
            continue                                       # folded into the independent column
        assert torch.allclose(v, kin.Jv[..., i], atol=1e-8), model.coordinate_names[i]
        assert torch.allclose(w, kin.Jw[..., i], atol=1e-8), model.coordinate_names[i]


@pytest.mark.parametrize("key", [GAIT, RAJAGOPAL, ARM])
def test_point_kinematics_match_finite_differences(data_root, key):
    """Model.point_kinematics (Jacobians straight from the joint axes) against central
    differences of the points' positions, on every model marker (couplers included)."""
    model = torchmsk.load_model(data_root / key)
    q = model.enforce_couplers(_random_pose(model, 3, seed=1))
    body, local = model.marker_body, model.marker_local
    q_out, x, J = model.point_kinematics(q, body, local)
    assert torch.allclose(x, model.markers(q), atol=1e-14)
    h = 1e-6
    for i in range(model.n_q):
        if model.dependent[i]:
            assert float(J[..., i].abs().max()) == 0.0     # folded into the independent column
            continue
        dq = torch.zeros(model.n_q, dtype=torch.float64)
        dq[i] = h
        v = (model.markers(q + dq) - model.markers(q - dq)) / (2 * h)
        assert torch.allclose(v, J[..., i], atol=1e-8), model.coordinate_names[i]


def test_ground_is_identity_and_rotations_orthonormal(data_root):
    model = torchmsk.load_model(data_root / GAIT)
    R, p = model.body_poses(_random_pose(model, 4))
    assert torch.equal(R[:, 0], torch.eye(3, dtype=R.dtype).expand(4, 3, 3)) and (p[:, 0] == 0).all()
    eye = torch.eye(3, dtype=R.dtype)
    assert torch.allclose(R @ R.transpose(-1, -2), eye.expand_as(R), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=R.dtype))


def test_couplers_follow_independent(data_root):
    model = torchmsk.load_model(data_root / RAJAGOPAL)
    q = _random_pose(model, 2)
    qc = model.enforce_couplers(q)
    i, j = model.coordinate_index["knee_angle_r"], model.coordinate_index["knee_angle_r_beta"]
    assert torch.allclose(qc[:, j], qc[:, i])             # LinearFunction(1, 0) coupler
    # the dependent value in q is ignored: poses depend on the independent coordinate only
    q2 = q.clone()
    q2[:, j] += 1.0
    assert torch.allclose(model.body_poses(q)[1], model.body_poses(q2)[1])


def test_gradcheck_arm26(data_root):
    model = torchmsk.load_model(data_root / ARM)
    q = torch.tensor([[0.4, 1.1], [1.2, 0.3]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: model.body_poses(x)[1], (q,))
    assert torch.autograd.gradcheck(lambda x: model.markers(x), (q,))
    assert torch.autograd.gradcheck(lambda x: model.center_of_mass(x), (q,))


def test_float32_and_batch_shapes(data_root):
    model = torchmsk.load_model(data_root / GAIT)
    q = _random_pose(model, 6).reshape(2, 3, -1)
    R64, p64 = model.body_poses(q)
    m32 = model.float()
    R32, p32 = m32.body_poses(q.float())
    assert R32.dtype == torch.float32 and p32.shape == (2, 3, len(model.body_names), 3)
    assert torch.allclose(p32.double(), p64, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
def test_cuda(data_root):
    model = torchmsk.load_model(data_root / GAIT, device="cuda")
    q = model.default_pose()[None]
    assert model.moment_arms(q)[1].device.type == "cuda"


def test_wrong_q_shape(data_root):
    model = torchmsk.load_model(data_root / GAIT)
    with pytest.raises(torchmsk.MotionError, match="23 coordinates"):
        model.body_poses(torch.zeros(5, 22, dtype=torch.float64))


@pytest.mark.parametrize("n", [4, 20_000])
def test_cross_and_matmul_helpers_match_torch(n):
    """kinematics.cross (both the small-operand and the component-wise branch, broadcasting
    ranks, dim=-2) and kinematics.matmul (constant operands) against torch's own."""
    from torchmsk.model.kinematics import cross, matmul, rotate
    g = torch.Generator().manual_seed(0)
    a = torch.randn(n, 1, 3, generator=g, dtype=torch.float64)
    b = torch.randn(5, 3, generator=g, dtype=torch.float64)
    ref = torch.linalg.cross(a, b.expand(n, 5, 3))
    assert torch.allclose(cross(a, b), ref, atol=1e-14)
    assert torch.allclose(cross(a.mT, b.mT, -2), ref.mT, atol=1e-14)
    R = torch.randn(n, 5, 3, 3, generator=g, dtype=torch.float64)
    C = torch.randn(5, 3, 3, generator=g, dtype=torch.float64)
    assert torch.allclose(matmul(R, C), R @ C, atol=1e-13)
    assert torch.allclose(matmul(C, R), C @ R, atol=1e-13)
    assert torch.allclose(rotate(C, a[..., 0, :][:, None, :].expand(n, 5, 3)),
                          (C @ a[..., 0, :][:, None, :, None])[..., 0], atol=1e-13)
