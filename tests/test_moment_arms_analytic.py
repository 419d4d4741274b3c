"""Moment arms from the closed-form path gradient and the joints' spatial motion
(:meth:`torchmsk.model.paths.MusclePaths.length_gradients`) against independent sources: reverse-mode
autograd of the path lengths (one backward pass per muscle), finite differences (gradcheck), and
finite differences of body-fixed points for the joints' motion the moment arms are projected on."""
from __future__ import annotations

import pytest
import torch

import torchmsk
from torchmsk.errors import ModelError

MODELS = {
    "gait2392": "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim",
    "rajagopal2016": "opensim-models/Models/Rajagopal/Rajagopal2016.osim",   # 2-wrap gastrocnemii
    "arm26": "opensim-models/Models/Arm26/arm26.osim",
}
POSES = {"gait2392": 32, "rajagopal2016": 4, "arm26": 8}


def _poses(model, n: int, seed: int = 0) -> torch.Tensor:
    """Random poses within the coordinates' ranges, couplers enforced."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, model.n_q, generator=g, dtype=torch.float64)
    return model.enforce_couplers(model.range_lo + (model.range_hi - model.range_lo) * u)


def _autograd_moment_arms(model, q: torch.Tensor) -> torch.Tensor:
    """-dl/dq ``(N, M, n_q)`` by reverse-mode autograd of ``model.muscle_lengths`` (which enforces
    the couplers, so the dependent coordinates' columns are 0 and the chain rule folds them)."""
    x = q.clone().requires_grad_(True)
    l = model.muscle_lengths(x)
    rows = [torch.autograd.grad(l[:, m].sum(), x, retain_graph=True)[0] for m in range(l.shape[-1])]
    return -torch.stack(rows, 1)


@pytest.fixture(scope="module", params=list(MODELS))
def model(request, data_root):
    return request.param, torchmsk.load_model(data_root / MODELS[request.param])


def test_moment_arms_equal_autograd_of_lengths(model):
    """At random poses within the ranges (conditional points on and off, wraps on and off), to
    round-off in float64."""
    name, m = model
    q = _poses(m, POSES[name])
    l, r = m.moment_arms(q)
    assert torch.equal(l, m.muscle_lengths(q))
    ref = _autograd_moment_arms(m, q)
    assert ref.abs().max() > 0.03                  # moment arms of a few cm: not a vacuous check
    assert (r - ref).abs().max() < 1e-13, name
    if name == "rajagopal2016":                    # its couplers (walker knee) fold in
        dep = m.coupler_dependent
        assert len(dep) and r[..., dep].abs().max() == 0


def test_moment_arms_from_given_kinematics(model):
    """The caller's kinematics (folded body Jacobians, unfolded, or the joints' motion alone) give
    the same moment arms as computing them inside; kinematics without them is refused."""
    name, m = model
    q = _poses(m, 5, seed=1)
    l0, r0 = m.moment_arms(q)
    for kwargs in ({"jacobians": True}, {"jacobians": True, "fold": False}, {"jacobians": "joints"}):
        l, r = m.moment_arms(q, kin=m.kinematics(q, **kwargs))
        assert torch.equal(l, l0) and torch.equal(r, r0), kwargs
    with pytest.raises(ModelError, match="jacobians"):
        m.moment_arms(q, kin=m.kinematics(q))
    with pytest.raises(ModelError, match="coordinates"):
        m.moment_arms(q[:2], kin=m.kinematics(q, jacobians="joints"))
    with pytest.raises(ValueError, match="jacobians"):
        m.kinematics(q, jacobians="bodies")


def test_joint_motion_is_the_derivative_of_body_points(model):
    """Σ over the joints above a body of (joint_v + joint_w × x) is the derivative of a point x
    fixed on that body with respect to every coordinate (central differences, couplers off so the
    partial derivatives are per coordinate), and the body Jacobians are those sums."""
    name, m = model
    q = _poses(m, 3, seed=2)
    kin = m.kinematics(q, jacobians=True, couplers=False, fold=False)
    g = torch.Generator().manual_seed(3)
    local = 0.2 * torch.rand(len(m.body_names), 3, generator=g, dtype=torch.float64) - 0.1
    body = torch.arange(len(m.body_names))
    x = m.points_in_ground(kin.R, kin.p, body, local)                            # (N, nb, 3)
    ours = m.along_paths(kin.joint_v, 2) + torch.cross(m.along_paths(kin.joint_w, 2),
                                                       x[..., None].expand(-1, -1, -1, m.n_q), dim=-2)
    h = 1e-6
    fd = torch.empty_like(ours)
    for k in range(m.n_q):
        e = torch.zeros(m.n_q, dtype=q.dtype)
        e[k] = h
        kp, km = m.kinematics(q + e, couplers=False), m.kinematics(q - e, couplers=False)
        fd[..., k] = (m.points_in_ground(kp.R, kp.p, body, local)
                      - m.points_in_ground(km.R, km.p, body, local)) / (2 * h)
    assert (ours - fd).abs().max() < 1e-8, name
    assert torch.allclose(m.along_paths(kin.joint_w, 2), kin.Jw, rtol=0, atol=1e-14)
    J = m.point_jacobians(kin, body, x)
    assert torch.allclose(ours, J, rtol=0, atol=1e-13)


@pytest.mark.parametrize("name", ["gait2392", "arm26"])
def test_lengths_and_moment_arms_gradcheck(data_root, name):
    """gradcheck (finite differences) of the lengths and moment arms of straight paths (fixed,
    moving and conditional points) with respect to q: the closed form is differentiable once more
    by one reverse pass. (Second derivatives through OpenSim's wrap algorithm are autograd's of
    the wrapping code, as before; its sampled arcs and iterations are not smooth everywhere.)"""
    m = torchmsk.load_model(data_root / MODELS[name])
    q = _poses(m, 2, seed=4)
    straight = sorted(set(range(len(m.muscle_names))) - set(m.paths.wrap_muscles.tolist()))
    muscles = torch.tensor(straight[::max(1, len(straight) // 6)])

    def f(x):
        l, r = m.moment_arms(x, create_graph=True)
        return l[..., muscles], r[..., muscles, :]

    assert torch.autograd.gradcheck(f, (q.clone().requires_grad_(True),), atol=1e-6)


def test_straight_gradient_is_the_unit_vectors():
    """A path of 4 points with the second one off (inactive conditional): the gradient with
    respect to each active point is the difference of the unit vectors of its two segments, by
    hand, and the inactive point gets none."""
    from torchmsk.model.paths import MusclePaths
    x = torch.tensor([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0], [3.0, 4.0, 0.0], [3.0, 4.0, 2.0]],
                     dtype=torch.float64)[..., None]                         # (4 points, 3, B = 1)
    active = torch.tensor([True, False, True, True])[:, None]
    paths = MusclePaths.__new__(MusclePaths)
    torch.nn.Module.__init__(paths)
    paths.n_muscles = 1
    paths.register_buffer("point_muscle", torch.zeros(4, dtype=torch.long))
    paths.register_buffer("_before", torch.tensor([[-1, -1], [0, -1], [1, 0], [2, -1]]))
    paths.register_buffer("cond_rows", torch.tensor([1]))
    l, g = paths.straight_gradients(x, active)
    assert torch.allclose(l, torch.tensor([[5.0 + 2.0]], dtype=torch.float64))
    u1, u2 = torch.tensor([0.6, 0.8, 0.0]), torch.tensor([0.0, 0.0, 1.0])
    expected = torch.stack([-u1, torch.zeros(3), u1 - u2, u2]).to(torch.float64)
    assert torch.allclose(g[..., 0], expected, atol=1e-15)


def test_exact_muscle_kinematics_is_the_moment_arms_selected(data_root):
    """The exact paths' muscle_kinematics (the interface the polynomial paths share): the lengths,
    -r·q̇ and the moment-arm rows of the chosen coordinates."""
    m = torchmsk.load_model(data_root / MODELS["gait2392"])
    q = _poses(m, 4, seed=5)
    qd = torch.randn(q.shape, generator=torch.Generator().manual_seed(6), dtype=q.dtype)
    cols = torch.tensor([6, 9, 10, 11])
    l, v, A = m.muscle_kinematics(q, qd, cols, kin=m.kinematics(q, jacobians="joints"))
    l0, r0 = m.moment_arms(q)
    assert torch.equal(l, l0)
    assert torch.allclose(v, -torch.einsum("tmq,tq->tm", r0, qd), rtol=0, atol=1e-15)
    assert torch.equal(A, r0[..., cols].transpose(-1, -2))
