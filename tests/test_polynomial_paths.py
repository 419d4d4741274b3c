"""Polynomial muscle paths: against OpenSim 4.6's lengths and moment arms at the walk's poses
(shared reference), against torchmsk's exact paths on fresh samples (the recorded errors are
honest), moment arms as the polynomial's own derivative (finite differences, gradcheck), and the
loss they speed up."""
from __future__ import annotations

import csv
from collections import defaultdict

import pytest
import torch

import torchmsk
from torchmsk.model.polynomial_paths import PolynomialPaths, _exponents, _fit_group, _monomials

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"


@pytest.fixture(scope="module")
def fitted(data_root):
    model = torchmsk.load_model(data_root / PIPE / "OutputReference/subject01_simbody.osim")
    walk = torchmsk.motion_coordinates(torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot"),
                                       model)
    return model, walk, PolynomialPaths.fit(model, around=walk)


def test_matches_opensim_at_the_walks_poses(fitted, shared_reference):
    model, _, paths = fitted
    folder = shared_reference / "muscles"
    with open(folder / "poses.csv", newline="") as f:
        poses = {r["pose"]: r for r in csv.DictReader(f) if r["model"] == "subject01_simbody"}
    with open(folder / "muscle_lengths_moment_arms.csv", newline="") as f:
        lengths = {(r["pose"], r["muscle"]): float(r["mt_length"]) for r in csv.DictReader(f)
                   if r["model"] == "subject01_simbody"}
    arms = defaultdict(dict)
    with open(folder / "moment_arms_all_coords.csv", newline="") as f:
        for r in csv.DictReader(f):
            if r["model"] == "subject01_simbody":
                arms[r["pose"]][(r["muscle"], r["coordinate"])] = float(r["moment_arm"])
    checked = 0
    for pose, row in poses.items():
        if not pose.startswith("ik_") or pose not in arms:
            continue
        q = torch.tensor([float(row[c]) for c in model.coordinate_names], dtype=torch.float64)
        l, r = paths(q)
        ref_l = torch.tensor([lengths[(pose, m)] for m in model.muscle_names], dtype=torch.float64)
        assert (l - ref_l).abs().max() < 1e-3, pose                       # 1 mm
        pairs = list(arms[pose])
        ours = torch.stack([r[model.muscle_names.index(m), model.coordinate_index[c]] for m, c in pairs])
        ref = torch.tensor([arms[pose][p] for p in pairs], dtype=torch.float64)
        assert (ours - ref).abs().max() < 4e-3, pose                      # 4 mm at worst
        assert (ours - ref).pow(2).mean().sqrt() < 3e-4, pose             # 0.3 mm RMS
        checked += 1
    assert checked >= 2


def test_recorded_errors_hold_on_fresh_samples(fitted):
    """The errors the fit reports (held-out samples) describe fresh samples drawn the same way too
    (near the walk's frames, each coordinate moved by up to 0.35 rad or m): their RMS is within
    1.5x of the recorded one for every muscle."""
    model, walk, paths = fitted
    gen = torch.Generator().manual_seed(123)
    pick = torch.randint(len(walk), (2000,), generator=gen)
    step = (2 * torch.rand(2000, model.n_q, generator=gen, dtype=torch.float64) - 1) * 0.35
    q = model.enforce_couplers(torch.minimum(torch.maximum(walk[pick] + step, model.range_lo), model.range_hi))
    l0, r0 = model.moment_arms(q)
    l, r = paths(q)
    for m, name in enumerate(model.muscle_names):
        e = paths.errors[name]
        assert (l[:, m] - l0[:, m]).pow(2).mean().sqrt() <= 1.5 * e["length_rms"] + 1e-6, name
        cols = [model.coordinate_index[c] for c in e["coordinates"]]
        err = (r[:, m, cols] - r0[:, m, cols]).pow(2).mean().sqrt()
        assert err <= 1.5 * e["moment_arm_rms"] + 1e-6, name
        others = [k for k in range(model.n_q) if k not in cols]
        assert r0[:, m, others].abs().max() < 1e-4 and r[:, m, others].abs().max() == 0, name
    worst = paths.worst
    assert worst["length_rms"] < 5e-4 and worst["moment_arm_rms"] < 2e-3


def test_moment_arms_are_the_polynomials_derivative(fitted):
    model, walk, paths = fitted
    q = walk[::20].clone().requires_grad_()
    l, r = paths(q)
    (g,) = torch.autograd.grad(l[:, 5].sum(), q)
    assert torch.allclose(-g, r[:, 5], atol=1e-12)
    small = PolynomialPaths(["a", "b"], 3, [{
        "coordinates": torch.tensor([0, 2]), "muscles": torch.tensor([1, 0]),
        "exponents": _exponents(2, 3), "coefficients": torch.randn(10, 2, dtype=torch.float64),
        "center": torch.tensor([0.1, -0.2], dtype=torch.float64),
        "half": torch.tensor([0.5, 2.0], dtype=torch.float64),
        "length_bounds": torch.tensor([[-1e9, -1e9], [1e9, 1e9]], dtype=torch.float64)}], {})
    x = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)    # inside and outside the box
    assert torch.autograd.gradcheck(lambda v: small(v), (x,))
    assert torch.autograd.gradgradcheck(lambda v: small(v)[1], (x,))
    # beyond the box (coordinate 0 above 0.1 + 0.5) the length continues linearly: C¹ at the edge
    edge = torch.tensor([0.6, 0.0, 0.3], dtype=torch.float64)
    out = torch.tensor([0.6 + 0.2, 0.0, 0.3], dtype=torch.float64)
    (l_e, r_e), (l_o, r_o) = small(edge), small(out)
    assert torch.allclose(r_e, r_o)
    assert torch.allclose(l_o, l_e - 0.2 * r_e[:, 0])
    # far out, lengths are held within the sampled span (widened by half): finite, no moment arm
    far = walk[:5] + 50.0
    l_far, r_far = paths(model.enforce_couplers(far))
    assert torch.isfinite(l_far).all() and (l_far > 0).all() and torch.isfinite(r_far).all()


def test_monomials_by_hand():
    u = torch.tensor([[2.0, 3.0]], dtype=torch.float64)
    E = _exponents(2, 2)                            # 1, x, y, x², xy, y² in some order
    assert sorted(map(tuple, E.tolist())) == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (2, 0)]
    phi, dphi = _monomials(u, E)
    for p, (a, b) in enumerate(E.tolist()):
        assert phi[0, p] == 2.0 ** a * 3.0 ** b
        assert dphi[0, 0, p] == (a * 2.0 ** (a - 1) * 3.0 ** b if a else 0.0)
        assert dphi[0, 1, p] == (b * 2.0 ** a * 3.0 ** (b - 1) if b else 0.0)


def test_loss_with_polynomial_paths_is_close_to_exact(fitted):
    model, walk, paths = fitted
    windows = torch.stack([walk[i:i + 30] for i in (0, 40, 80)])
    exact = torchmsk.PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto")
    fast = torchmsk.PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto", paths=paths)
    a, b = exact(windows, fps=60.0), fast(windows, fps=60.0)
    assert torch.allclose(a, b, rtol=0.05)
    with pytest.raises(torchmsk.ConfigError, match="paths"):
        torchmsk.PhysiologicalLoss(model, paths="polynomial")


def test_fit_recovers_a_polynomial_path_exactly():
    """Lengths that are a quadratic of two coordinates (analytic moment arms −∂l/∂q) are fitted
    to round-off at degree 2, and a muscle spanning no coordinate gets its constant length."""
    gen = torch.Generator().manual_seed(0)
    q = 2 * torch.rand(2, 400, 3, generator=gen, dtype=torch.float64) - 1      # fit / test samples

    def exact(x):
        a, c = x[:, 0], x[:, 2]
        l = torch.stack([0.3 + 0.1 * a - 0.05 * a * c + 0.02 * c ** 2, torch.full_like(a, 0.25)], -1)
        r = torch.zeros(len(x), 2, 3, dtype=torch.float64)
        r[:, 0, 0], r[:, 0, 2] = -(0.1 - 0.05 * c), -(-0.05 * a + 0.04 * c)
        return l, r

    (l0, r0), (l1, r1) = exact(q[0]), exact(q[1])
    lo, hi = -torch.ones(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64)
    grp, err, degree = _fit_group(q[0], l0, r0, q[1], l1, r1, [0, 2], [0], lo, hi, 2, 8, 5e-4, 1e-3, ["a"])
    assert degree == 2 and err[0]["length_max"] < 1e-12 and err[0]["moment_arm_max"] < 1e-12
    grp, err, degree = _fit_group(q[0], l0, r0, q[1], l1, r1, [], [1], lo, hi, 2, 8, 5e-4, 1e-3, ["b"])
    assert degree == 0 and err[0]["length_max"] < 1e-12 and err[0]["moment_arm_rms"] == 0.0
    paths = PolynomialPaths(["b"], 3, [grp], {})
    l, r = paths(q[1])
    assert torch.allclose(l[:, 0], torch.full((400,), 0.25, dtype=torch.float64)) and (r == 0).all()


def test_muscle_kinematics_is_the_dense_moment_arms_selected(fitted):
    """Against autograd: speeds = ∂l/∂q q̇ (a forward-mode JVP of the lengths), rows = the dense
    moment arms' columns for the chosen coordinates."""
    _, walk, paths = fitted
    q = walk[::20]
    qd = torch.randn(q.shape, dtype=q.dtype, generator=torch.Generator().manual_seed(0))
    cols = torch.tensor([9, 6, 7, 3, 15])
    l, v, A = paths.muscle_kinematics(q, qd, cols)
    l_ref, r = paths(q)
    _, jvp = torch.func.jvp(lambda x: paths(x)[0], (q,), (qd,))
    assert torch.allclose(l, l_ref)
    assert torch.allclose(v, jvp, atol=1e-12)
    assert torch.allclose(A, r[..., cols].transpose(-1, -2))


def test_box_excess_by_hand():
    """A path fitted on the box [-1, 1] × [0, 4] of coordinates 0 and 2: inside it reads 0; outside,
    the largest overshoot in half-widths (worked out by hand)."""
    gen = torch.Generator().manual_seed(1)
    lo = torch.tensor([-1.0, -5.0, 0.0], dtype=torch.float64)
    hi = torch.tensor([1.0, 5.0, 4.0], dtype=torch.float64)
    q = lo + (hi - lo) * torch.rand(2, 300, 3, generator=gen, dtype=torch.float64)
    l = (0.3 + 0.1 * q[..., 0] + 0.01 * q[..., 2])[..., None]
    r = torch.zeros(2, 300, 1, 3, dtype=torch.float64)
    r[..., 0, 0], r[..., 0, 2] = -0.1, -0.01
    grp, _, _ = _fit_group(q[0], l[0], r[0], q[1], l[1], r[1], [0, 2], [0], lo, hi, 1, 2, 5e-4, 1e-3, ["m"])
    paths = PolynomialPaths(["m"], 3, [grp], {})
    probe = torch.tensor([[0.5, 99.0, 2.0],      # inside (coordinate 1 is not fitted)
                          [1.5, 0.0, 2.0],       # 0.5 beyond x0's half-width 1
                          [0.0, 0.0, -3.0],      # 3 beyond x2's box [0, 4], half-width 2 -> 1.5
                          [-2.0, 0.0, 5.0]],     # 1.0 and 0.5: the larger
                         dtype=torch.float64)
    assert torch.allclose(paths.box_excess(probe), torch.tensor([0.0, 0.5, 1.5, 1.0], dtype=torch.float64))
    assert paths.box_excess(probe.reshape(2, 2, 3)).shape == (2, 2)
