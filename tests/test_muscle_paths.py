"""Musculotendon lengths and moment arms against OpenSim 4.6 (shared reference:
../shared/reference/opensim-4.6/gait2392-subject01-walk1/muscles/), and moment arms against
finite differences of torchmsk's own lengths."""
from __future__ import annotations

import csv
from collections import defaultdict

import pytest
import torch

import torchmsk

MODELS = {
    "subject01_simbody": "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim",
    "gait2392_thelen2003muscle": "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim",
}
TOL = 1e-4  # 0.1 mm


def _read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def reference(shared_reference):
    folder = shared_reference / "muscles"
    poses = defaultdict(dict)
    for r in _read(folder / "poses.csv"):
        poses[r["model"]][r["pose"]] = r
    lengths = {(r["model"], r["pose"], r["muscle"]): float(r["mt_length"])
               for r in _read(folder / "muscle_lengths_moment_arms.csv")}
    arms = defaultdict(dict)
    for r in _read(folder / "moment_arms_all_coords.csv"):
        arms[(r["model"], r["pose"])][(r["muscle"], r["coordinate"])] = float(r["moment_arm"])
    return poses, lengths, arms


@pytest.mark.parametrize("name", list(MODELS))
def test_lengths_and_moment_arms_match_opensim(data_root, reference, name):
    poses, lengths, arms = reference
    model = torchmsk.load_model(data_root / MODELS[name])
    checked = 0
    for pose, row in poses[name].items():
        if (name, pose) not in arms:
            continue
        q = torch.tensor([float(row[c]) for c in model.coordinate_names], dtype=torch.float64)
        l, r = model.moment_arms(q)
        ref_l = torch.tensor([lengths[(name, pose, m)] for m in model.muscle_names], dtype=torch.float64)
        assert (l - ref_l).abs().max() < TOL, f"{name} {pose}: length"
        coords = sorted({c for _, c in arms[(name, pose)]})
        assert len(coords) == 17                           # all non-pelvis coordinates
        ref_r = torch.tensor([[arms[(name, pose)][(m, c)] for c in coords] for m in model.muscle_names],
                             dtype=torch.float64)
        ours = r[:, [model.coordinate_index[c] for c in coords]]
        assert (ours - ref_r).abs().max() < TOL, f"{name} {pose}: moment arms"
        checked += 1
    assert checked >= 3 and len(model.muscle_names) == 92


def test_moment_arms_are_minus_length_derivative(data_root):
    """r = -dl/dq against central differences of torchmsk's lengths, away from conditional-point
    switches (moving points, couplers and all)."""
    for key in ["opensim-models/Models/Rajagopal/Rajagopal2016.osim", MODELS["subject01_simbody"]]:
        model = torchmsk.load_model(data_root / key)
        g = torch.Generator().manual_seed(1)
        q = model.default_pose() + 0.3 * torch.randn(4, model.n_q, generator=g, dtype=torch.float64)
        _, r = model.moment_arms(q)
        h = 1e-6
        for i in range(model.n_q):
            if model.dependent[i]:
                assert (r[..., i] == 0).all()
                continue
            dq = torch.zeros(model.n_q, dtype=torch.float64)
            dq[i] = h
            fd = -(model.muscle_lengths(q + dq) - model.muscle_lengths(q - dq)) / (2 * h)
            assert torch.allclose(r[..., i], fd, atol=1e-7), model.coordinate_names[i]


def test_conditional_points_switch_at_opensim_range(data_root):
    """A ConditionalPathPoint is active on [r0 - 1e-5, r1 + 1e-5] of its coordinate (OpenSim's
    ConditionalPathPoint::isActive): the path length jumps only at that boundary."""
    model = torchmsk.load_model(data_root / MODELS["subject01_simbody"])
    m = model.spec.muscles[model.muscle_names.index("rect_fem_r")]
    cond = [p for p in m.path if p.kind == "conditional"][0]
    k = model.coordinate_index[cond.coordinate]
    q = model.default_pose().repeat(2, 1)
    q[0, k] = cond.range[1] + 0.9e-5
    q[1, k] = cond.range[1] + 1.1e-5
    kin = model.kinematics(q)
    _, active = model.paths.points(kin.q, kin.R, kin.p)
    row = model.muscle_names.index("rect_fem_r")
    assert active[0, row, 1] and not active[1, row, 1]


def test_moment_arms_differentiable(data_root):
    """create_graph=True: gradients of moment arms w.r.t. q exist and match finite differences."""
    model = torchmsk.load_model(data_root / "opensim-models/Models/Arm26/arm26.osim")
    q = torch.tensor([0.5, 1.2], dtype=torch.float64, requires_grad=True)
    # arm26 wraps are checked in test_wrap*; use the unwrapped BICshort (index 4) here
    f = lambda x: model.moment_arms(x, create_graph=True)[1][..., 4, :]
    assert torch.autograd.gradcheck(f, (q,))
