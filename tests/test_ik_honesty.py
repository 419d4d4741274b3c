"""Inverse kinematics that says what it could not do: undetermined frames, unseen markers, local
minima.

Independent sources: the coordinates that generated noiseless markers through the model's own
forward kinematics (``model.markers(q)``) at random poses inside the model's ranges; the shared
subject01 trial (intact frames) and OpenSim 4.6's IK of it (``tests/data/ik``); closed forms — a
single marker on a body behind a ball joint cannot fix its rotation about the line through the
joint centre (its 3x3 Jacobian ``[ω]× r`` has rank 2), and cubic Hermite interpolation with
finite-difference slopes reproduces a motion linear in time exactly.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import torchmsk
from torchmsk.errors import ConfigError, MotionError
from torchmsk.io.ik_setup import read_ik_setup
from torchmsk.io.trc import read_trc, write_trc
from torchmsk.optim.ik import run_ik, solve_ik

S01 = "opensim-models/Pipelines/Gait2392_Simbody"
MODELS = {"subject01": f"{S01}/OutputReference/subject01_simbody.osim",
          "rajagopal": "opensim-models/Models/Rajagopal/Rajagopal2016.osim",
          "arm26": "opensim-models/Models/Arm26/arm26.osim"}
REF = Path(__file__).parent / "data" / "ik"


@pytest.fixture(scope="module")
def models(data_root):
    return {k: torchmsk.load_model(data_root / f) for k, f in MODELS.items()}


def _random_poses(model, n: int, seed: int) -> torch.Tensor:
    """Free coordinates uniform in the model's ranges. gait2392's hips allow ±120° of adduction:
    beyond ±60° the range also holds the Euler dual (flexion ± 180°, 180° − adduction,
    rotation ± 180°) of the same femur orientation, which no IK can tell apart, so adduction is
    drawn within ±60° there."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = model.range_lo.clone(), model.range_hi.clone()
    for name in ("hip_adduction_r", "hip_adduction_l"):
        i = model.coordinate_index.get(name)
        if i is not None and float(hi[i]) > math.radians(90):
            lo[i], hi[i] = max(float(lo[i]), -math.pi / 3), min(float(hi[i]), math.pi / 3)
    q = lo + torch.rand(n, model.n_q, generator=g, dtype=model.dtype) * (hi - lo)
    q = torch.where(model.locked | model.dependent, model.default_pose(), q)
    return model.enforce_couplers(q)


def _moved_by_markers(model) -> list[int]:
    """Free coordinates that move some marker: ancestry of the markers' bodies (tree, no numbers)."""
    joints = {j for b in model.marker_body.tolist() for j in range(len(model.spec.joints))
              if model.ancestry[b, j] > 0}
    names = {a.coordinate for j in joints for a in model.spec.joints[j].axes if a.coordinate}
    return [i for i, n in enumerate(model.coordinate_names)
            if n in names and not (model.locked[i] or model.dependent[i])]


@pytest.mark.parametrize("name", ["subject01", "rajagopal", "arm26"])
def test_noiseless_random_poses_recovered_or_flagged(models, name):
    """Markers from the model's forward kinematics at 100 random in-range poses: the default
    solve recovers every observed coordinate to 0.01° on at least 99 % of the frames, and no frame
    further off is reported as solved. (The frames are unrelated poses: neighbours help nothing,
    the coarse global solve does the work.)"""
    model = models[name]
    q = _random_poses(model, 100, seed=11)
    x = model.markers(q).detach()
    res = solve_ik(model, x, model.marker_body, model.marker_local,
                   marker_names=model.marker_names)
    seen = _moved_by_markers(model)
    assert sorted(res.unobserved) == sorted(
        n for i, n in enumerate(model.coordinate_names)
        if i not in seen and not (model.locked[i] or model.dependent[i]))
    err = np.rad2deg((res.q - q)[:, seen].abs().amax(-1).numpy())
    good = err <= 0.01
    assert good.mean() >= 0.99, (name, err[~good], res.status[~good])
    assert (res.status[~good] != "solved").all() and not bool(res.converged[~good].any())


def test_without_the_global_solve_local_minima_are_flagged_not_solved(models):
    """The honesty does not hang on the restarts: without the coarse global solve some random
    Rajagopal poses end in local minima (arms, as the issue found), and every one of them is
    reported — none is ``solved``."""
    model = models["rajagopal"]
    q = _random_poses(model, 60, seed=5)
    res = solve_ik(model, model.markers(q).detach(), model.marker_body, model.marker_local,
                   global_starts=0)
    err = np.rad2deg((res.q - q)[:, _moved_by_markers(model)].abs().amax(-1).numpy())
    off = err > 0.01
    assert off.any()                                     # the restarts have something to do
    assert (res.status[off] != "solved").all()


def test_rank_rule_against_numpy():
    """The rank rule (Jacobi-scaled smallest eigenvalue <= 1e-10, by a Cholesky test) against
    numpy's eigvalsh of the same scaled matrices: random Gram matrices J^T J of 5 coordinates with
    column scales from 1e-3 to 1e3, some with J's last column a combination of the others (exactly
    singular) or nearly so."""
    from torchmsk.optim.ik.determinacy import RANK_TOLERANCE, rank_deficient
    rng = np.random.default_rng(0)
    J = rng.normal(size=(40, 9, 5)) * np.logspace(-3, 3, 5)
    J[:10, :, 4] = J[:10, :, :4] @ rng.normal(size=4)                     # exactly dependent
    J[10:20, :, 4] = J[10:20, :, :4] @ rng.normal(size=4) + 1e-7 * rng.normal(size=(10, 9))
    H = np.einsum("bki,bkj->bij", J, J)
    d = np.sqrt(np.einsum("bii->bi", H))
    ev = np.linalg.eigvalsh(H / d[:, :, None] / d[:, None, :])[:, 0]
    ours = rank_deficient(torch.as_tensor(H), torch.ones(5, dtype=torch.bool)).numpy()
    np.testing.assert_array_equal(ours, ev <= RANK_TOLERANCE)
    assert ours[:10].all() and not ours[20:].any()


def test_single_frames_get_the_global_solve(models):
    """A frame alone has no typical error to stand out from, so a trial shorter than 8 frames
    gets the coarse global solve on every frame: 6 random Rajagopal poses solved one at a time
    come back to 0.01°."""
    model = models["rajagopal"]
    q = _random_poses(model, 6, seed=21)
    seen = _moved_by_markers(model)
    for i in range(len(q)):
        res = solve_ik(model, model.markers(q[i:i + 1]).detach(), model.marker_body,
                       model.marker_local)
        assert list(res.status) == ["solved"]
        assert np.rad2deg(float((res.q - q[i:i + 1])[:, seen].abs().max())) < 0.01, i


def test_one_marker_behind_a_ball_joint_is_undetermined(models):
    """Closed form: with only the sternum seen on subject01's torso (three lumbar rotations), the
    torso's spin about the lumbar-sternum line is free — the frame is undetermined (q NaN, not
    solved) although every coordinate moves some visible marker; the other frames are recovered."""
    model = models["subject01"]
    q = _random_poses(model, 6, seed=3)
    x = model.markers(q).detach()
    hide = [model.marker_names.index(n) for n in ("R.Acromium", "L.Acromium", "Top.Head")]
    x[2, hide] = math.nan
    with pytest.warns(UserWarning, match="mtp_angle_r"):
        res = solve_ik(model, x, model.marker_body, model.marker_local)
    assert list(res.status) == ["solved"] * 2 + ["undetermined"] + ["solved"] * 3
    assert torch.isnan(res.q[2]).all() and not bool(res.converged[2])
    seen = _moved_by_markers(model)
    keep = [0, 1, 3, 4, 5]
    assert float((res.q - q)[keep][:, seen].abs().max()) < math.radians(0.01)


@pytest.fixture(scope="module")
def s01_setup(data_root):
    return read_ik_setup(data_root / S01 / "subject01_Setup_IK.xml")


def _osim46_rms() -> np.ndarray:
    rows = list(csv.DictReader(open(REF / "subject01_walk1_ik_osim46.csv")))
    return np.array([float(r["marker_error_RMS"]) for r in rows])


def test_all_nan_block_in_the_shared_trial_is_reported(models, s01_setup, tmp_path):
    """The shared subject01 TRC with frames 40-49 of the IK window blanked (written and read
    back as a TRC with empty fields): those frames are undetermined — q NaN, marker error NaN,
    not converged — and the summary's mean marker RMS is over the other 111 frames: within 1 % of
    OpenSim 4.6's on the same frames; the intact frames keep the intact trial's solution (each
    solve is within 0.06° of the exact minimiser at the default tolerance, see ``solve_ik``)."""
    model = models["subject01"]
    data = read_trc(s01_setup.marker_file).window(*s01_setup.time_range)
    intact = run_ik(model, data, s01_setup.marker_weights, s01_setup.coordinate_tasks)
    data.xyz = data.xyz.copy()
    data.xyz[40:50] = np.nan
    write_trc(tmp_path / "gap.trc", data)
    gap = read_trc(tmp_path / "gap.trc")
    res = run_ik(model, gap, s01_setup.marker_weights, s01_setup.coordinate_tasks)
    block = np.zeros(len(res.status), bool)
    block[40:50] = True
    assert (res.status[block] == "undetermined").all() and (res.status[~block] == "solved").all()
    assert torch.isnan(res.q[40:50]).all() and torch.isnan(res.rms[40:50]).all()
    assert not bool(res.converged[40:50].any()) and bool(res.converged[~block].all())
    s = res.summary()
    assert s["undetermined"] == 10 and s["solved"] == 111
    osim = _osim46_rms()[~block].mean()
    assert abs(s["rms_mean"] / osim - 1) < 0.01
    dq = (res.q[~block] - intact.q[~block]).abs().max()
    assert float(dq) < math.radians(0.12)    # each within 0.06° of the exact minimiser (tolerance)
    with pytest.raises(MotionError, match=r"frames 40-49 \(t=1\.16"):
        run_ik(model, gap, s01_setup.marker_weights, s01_setup.coordinate_tasks,
               undetermined="error")


def test_a_weighted_marker_never_seen_warns(models, s01_setup):
    """R.ASIS (IK weight 10) blanked in every frame: a warning names it; the pose is still
    determined by the other pelvis markers."""
    model = models["subject01"]
    data = read_trc(s01_setup.marker_file).window(0.5, 0.6)
    data.xyz = data.xyz.copy()
    data.xyz[:, data.names.index("R.ASIS")] = np.nan
    with pytest.warns(UserWarning, match=r"never seen.*R\.ASIS"):
        res = run_ik(model, data, s01_setup.marker_weights, s01_setup.coordinate_tasks)
    assert (res.status == "solved").all()
    assert torch.isnan(res.errors[:, res.marker_names.index("R.ASIS")]).all()


def test_interpolate_fills_short_gaps_exactly_for_linear_motion(models):
    """arm26 moving linearly in time (inside its ranges); markers blank in frames 8-11: with
    ``interpolate`` the gap is filled (status ``interpolated``, not converged) and equals the
    true motion (Hermite with finite-difference slopes is exact for linear motion); with
    ``max_gap=3`` the 4-frame gap stays undetermined; ``error`` refuses naming the frames."""
    model = models["arm26"]
    t = torch.linspace(0, 1, 20, dtype=model.dtype)[:, None]
    q = torch.tensor([0.2, 0.3], dtype=model.dtype) + t * torch.tensor([1.0, 1.2], dtype=model.dtype)
    x = model.markers(q).detach()
    x[8:12] = math.nan
    res = solve_ik(model, x, model.marker_body, model.marker_local, undetermined="interpolate")
    assert list(res.status[8:12]) == ["interpolated"] * 4
    assert (np.delete(res.status, range(8, 12)) == "solved").all()
    assert not bool(res.converged[8:12].any())
    assert torch.allclose(res.q, q, atol=1e-8)
    short = solve_ik(model, x, model.marker_body, model.marker_local, undetermined="interpolate",
                     max_gap=3)
    assert list(short.status[8:12]) == ["undetermined"] * 4 and torch.isnan(short.q[8:12]).all()
    with pytest.raises(MotionError, match="frames 8-11"):
        solve_ik(model, x, model.marker_body, model.marker_local, undetermined="error")
    with pytest.raises(ConfigError, match="undetermined"):
        solve_ik(model, x, model.marker_body, model.marker_local, undetermined="guess")


def test_noiseless_bvh_round_trip_is_exact(models, tmp_path):
    """arm26 (joints without coordinate-driven translations, so a BVH represents it exactly): 20
    random in-range poses written as a BVH (cm, ZXY) and read back come back within 0.01 deg."""
    from torchmsk.io.bvh import read_bvh, write_bvh
    from torchmsk.optim.ik import model_to_bvh, run_bvh_ik
    model = models["arm26"]
    q = _random_poses(model, 20, seed=2)
    bvh, bvh_map = model_to_bvh(model, q, 0.01, order="ZXY", unit=0.01)
    write_bvh(tmp_path / "arm.bvh", bvh)
    res = run_bvh_ik(model, read_bvh(tmp_path / "arm.bvh"), bvh_map)
    assert (res.status == "solved").all()
    assert np.rad2deg(float((res.q - q).abs().max())) < 0.01


def test_cli_reports_and_leaves_out_undetermined_frames(data_root, s01_setup, tmp_path, capsys):
    """`torchmsk ik` on the shared trial (0.5-0.7 s) with frames 3-5 blanked: the .mot has the
    other 10 frames, the status table all 13 with 3 undetermined (0 markers seen, NaN error), the
    summary names them; --undetermined error refuses naming the frames."""
    import argparse

    from torchmsk.cli import ik as cli
    data = read_trc(s01_setup.marker_file).window(0.5, 0.7)
    data.xyz = data.xyz.copy()
    data.xyz[3:6] = np.nan
    write_trc(tmp_path / "gap.trc", data)
    ns = dict(model=str(data_root / MODELS["subject01"]), skip=[], markers=str(tmp_path / "gap.trc"),
              bvh=None, setup=str(data_root / S01 / "subject01_Setup_IK.xml"), map=None,
              out=str(tmp_path / "gap.mot"), time_range="0.5,0.7", units=None, up=None,
              bounds=None, smoothness=0.0, iterations=40, errors=None, device=None,
              scale_set=None, marker_set=None, undetermined="skip", max_gap=10, status=None)
    assert cli.run(argparse.Namespace(**ns)) == 0
    out = capsys.readouterr().out
    assert "wrote 10 of 13 frames" in out and "10 solved, 3 undetermined" in out
    assert "left out (undetermined): frames 3-5 (t=0.55-0.583 s)" in out
    mot = torchmsk.read_motion(tmp_path / "gap.mot")
    assert len(mot.time) == 10 and not np.isin(np.round(data.time[3:6], 3), np.round(mot.time, 3)).any()
    rows = [r.split("\t") for r in (tmp_path / "gap.status.tsv").read_text().splitlines()[1:]]
    assert [r[1] for r in rows] == ["solved"] * 3 + ["undetermined"] * 3 + ["solved"] * 7
    assert rows[3][2] == "0" and rows[3][3] == "nan"
    ns.update(undetermined="error")
    with pytest.raises(MotionError, match="frames 3-5"):
        cli.run(argparse.Namespace(**ns))


def test_equivalent_coordinates_are_the_same_pose(models):
    """Angles moved by whole turns and by the Euler dual of subject01's three-axis joints (pelvis,
    hips, lumbar: R_a(α) R_b(β) R_c(γ) = R_a(α+π) R_b(π−β) R_c(γ+π) for orthogonal axes) give the
    same markers through the model's forward kinematics (1e-12 m), and every angle that has an
    equivalent inside its range lands inside it (knees — spline-driven translations — untouched)."""
    from torchmsk.optim.ik.determinacy import euler_duals, nearest_equivalent, periodic
    model = models["subject01"]
    which = periodic(model)
    assert not bool(which[model.coordinate_index["knee_angle_r"]])
    duals = {tuple(model.coordinate_names[i] for i in d) for d in euler_duals(model, which)}
    assert ("hip_flexion_r", "hip_adduction_r", "hip_rotation_r") in duals and len(duals) == 4
    q = _random_poses(model, 50, seed=4)
    turns = torch.randint(-2, 3, q.shape, generator=torch.Generator().manual_seed(1)).to(q)
    far = torch.where(which, q + 2 * math.pi * turns, q)
    for a, b, c in euler_duals(model, which)[:2]:            # pelvis and right hip as the dual
        far[:25, a], far[:25, b], far[:25, c] = far[:25, a] + math.pi, math.pi - far[:25, b], far[:25, c] + math.pi
    back = nearest_equivalent(model, far, which)
    assert float((model.markers(back) - model.markers(q)).abs().max()) < 1e-12
    assert torch.allclose(back, q, atol=1e-12)             # q was in range: the one in-range equivalent
