"""Any OpenSim model in the feasibility measure, the loss and the converter (issue #17):
actuators for the coordinates no muscle crosses, contact points from the model's feet.

- the QP with coordinate, point and torque actuators against ``scipy.optimize.lsq_linear`` with the
  same columns (actuator columns by finite differences of body poses, tests/test_so_actuators.py)
  and bounds, on random problems (arm26, random poses, actuators, bounds) and on Rajagopal2016
  walk frames (OpenSim 4.6's IK of the shared trial), where an arm or lumbar row — no muscle on
  it — has the closed form τ_ext = clip(τ, ±bound) − τ;
- which coordinates no muscle crosses (Rajagopal2016: lumbar and arms; Hamner2010: arms;
  gait2392: none) against the models' moment arms at random poses;
- gait2392's loss is bit-identical with the default actuators and with none;
- contact points on the model's Delp foot mesh (any scale and placement) against the mesh's own
  vertices, and clear errors for a model without feet;
- ``PhysiologicalLoss`` on Rajagopal2016: gradcheck on a short window, captured < noisy;
- ``model.actuators`` / ``contact.points`` config, and a Rajagopal smoke conversion.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.optimize import lsq_linear
from test_so_actuators import _virtual_work_fd

import torchmsk
from torchmsk.dynamics.actuators import Actuator, from_model, read_actuators
from torchmsk.dynamics.contact import GroundContact, default_contact_points
from torchmsk.errors import ConfigError
from torchmsk.io.motion import Motion
from torchmsk.loss import PhysiologicalLoss, finite_differences
from torchmsk.muscle.hill import HillMuscles
from torchmsk.optim.feasibility import (ACTUATOR_CAP, Feasibility, actuated_coordinates, bounded_actuators,
                                        crossed_coordinates, select_actuators)

DATA = Path(__file__).parent / "data"
ARM26 = "opensim-models/Models/Arm26/arm26.osim"
GAIT = "opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim"
RAJAGOPAL = "opensim-models/Models/Rajagopal/Rajagopal2016.osim"
HAMNER = "opensim-models/Models/Hamner/FullBodyModel_Hamner2010_v2_0.osim"
PIPE = "opensim-models/Pipelines/Rajagopal/"
UNMUSCLED_RAJAGOPAL = ["lumbar_extension", "lumbar_bending", "lumbar_rotation", "arm_flex_r", "arm_add_r",
                       "arm_rot_r", "elbow_flex_r", "pro_sup_r", "arm_flex_l", "arm_add_l", "arm_rot_l",
                       "elbow_flex_l", "pro_sup_l"]


@pytest.fixture(scope="module")
def walk(data_root):
    """Rajagopal2016 scaled by the walk's ScaleSet, and OpenSim 4.6's IK of the walk on it."""
    from torchmsk.io.ik_setup import read_marker_set, read_scale_set
    from torchmsk.optim.scale import scale_model
    gen = torchmsk.load_model(data_root / RAJAGOPAL)
    markers = read_marker_set(data_root / PIPE / "Scale/subject_scaled_walk_markerset.xml", gen.body_names)
    factors = read_scale_set(data_root / PIPE / "Scale/scaleSet_applied_walk.xml")
    model = scale_model(gen, factors, markers=markers)
    with open(DATA / "ik" / "rajagopal_walk_ik_osim46.csv") as f:
        rows = list(csv.reader(f))
    labels, ik = rows[0], np.array(rows[1:], dtype=float)
    n = sum(not label.startswith("marker_error") for label in labels)
    motion = Motion(ik[:, 0], labels[1:n], ik[:, 1:n], True, name="walk", file="rajagopal_walk_ik_osim46.csv")
    return model, motion, factors


def _lsq(A, b, lo, hi):
    """scipy's bounded least squares per frame: (value ‖A x − b‖², residual A x − b)."""
    values, residuals = [], []
    for t in range(A.shape[0]):
        At, bt = A[t].numpy(), b[t].numpy()
        x = lsq_linear(At, bt, bounds=(lo[t].numpy(), hi[t].numpy()), method="bvls", tol=1e-14,
                       lsmr_tol="auto").x
        r = At @ x - bt
        values.append(r @ r)
        residuals.append(r)
    return np.array(values), np.array(residuals)


def _fd_columns(model, actuators, q, act):
    """Actuator columns by finite differences of body poses, per unit force, actuated rows only."""
    return torch.stack([_virtual_work_fd(model, q, dataclasses.replace(a, optimal_force=1.0))[..., act]
                        for a in actuators], -1)


def _force_bounds(actuators, cap):
    """min/max_control × optimal force, an infinite one at ±cap (the documented rule), by hand."""
    lo = [-cap if math.isinf(a.min_control) else a.min_control * a.optimal_force for a in actuators]
    hi = [cap if math.isinf(a.max_control) else a.max_control * a.optimal_force for a in actuators]
    return torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)


def _check_against_scipy(feas, model, q, qd, qdd, contact, actuators, cap):
    terms = feas(q, qd, qdd, contact, warm_start=False)
    act = actuated_coordinates(model)
    _, r = model.moment_arms(q)
    A = torch.cat([r[..., act].transpose(-1, -2), _fd_columns(model, actuators, q, act)], -1)
    lo_a, hi_a = _force_bounds(actuators, cap)
    T = q.shape[0]
    lo = torch.cat([terms.f_min, lo_a.expand(T, -1)], -1)
    hi = torch.cat([torch.maximum(terms.f_max, terms.f_min), hi_a.expand(T, -1)], -1)
    b = terms.tau.detach()[:, act]
    value, residual = _lsq(A.detach(), b, lo.detach(), hi.detach())
    ours = (terms.tau_ext.detach() ** 2).sum(-1).numpy()
    assert np.allclose(ours, value, rtol=1e-6, atol=1e-9), (ours, value)
    assert np.allclose(terms.tau_ext.detach().numpy(), residual, atol=1e-5 * (1 + np.abs(b.numpy()).max()))
    assert np.allclose(2 * terms.qp_value.detach().numpy(), value, rtol=1e-6, atol=1e-9)
    f = terms.actuator_force.detach()
    assert bool((f >= lo_a - 1e-9).all() and (f <= hi_a + 1e-9).all())
    return terms, value


def test_bounded_actuators_rule():
    """An infinite control is bounded so that its force is ±max_torque; finite ones stay."""
    acts = [Actuator("inf", "CoordinateActuator", 10.0, coordinate="c"),
            Actuator("half", "CoordinateActuator", 4.0, -2.0, math.inf, coordinate="c"),
            Actuator("finite", "CoordinateActuator", 1.0, -5000.0, 5000.0, coordinate="c")]
    out = bounded_actuators(acts, 300.0)
    assert [(a.min_control * a.optimal_force, a.max_control * a.optimal_force) for a in out] == [
        (-300.0, 300.0), (-8.0, 300.0), (-5000.0, 5000.0)]
    assert ACTUATOR_CAP == 1000.0
    with pytest.raises(ValueError, match="max_torque"):
        bounded_actuators(acts, math.inf)


def test_qp_with_actuators_matches_lsq_linear_random(data_root):
    """arm26 (held by its base: no ground model) on random poses, speeds and accelerations, with
    a PointActuator on the hand (body-fixed and global), a TorqueActuator between forearm and
    humerus and an unbounded CoordinateActuator on the shoulder (bounded at max_torque): the QP's
    value, τ_ext and the actuators' bounds against scipy's BVLS."""
    model = torchmsk.load_model(data_root / ARM26)
    muscles = HillMuscles(model.spec.muscles, family="degroote2016", tendon="rigid").to(torch.float64)
    g = torch.Generator().manual_seed(0)
    T = 6
    q = model.default_pose() + 0.5 * torch.rand(T, model.n_q, generator=g, dtype=torch.float64)
    qd = 2.0 * torch.randn(T, model.n_q, generator=g, dtype=torch.float64)
    qdd = 200.0 * torch.randn(T, model.n_q, generator=g, dtype=torch.float64)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        acts = [Actuator("push", "PointActuator", float(rng.uniform(1, 20)), -float(rng.uniform(0, 2)),
                         float(rng.uniform(0, 2)), body="r_ulna_radius_hand", point=tuple(rng.normal(0, 0.1, 3)),
                         direction=tuple(rng.normal(size=3)), force_is_global=bool(seed % 2)),
                Actuator("twist", "TorqueActuator", float(rng.uniform(1, 5)), -1.0, 1.0, body="r_ulna_radius_hand",
                         body_b="r_humerus", direction=tuple(rng.normal(size=3))),
                Actuator("shoulder", "CoordinateActuator", 10.0, coordinate="r_shoulder_elev")]
        cap = float(rng.uniform(1, 5))
        feas = Feasibility(model, muscles, None, actuators=acts, max_torque=cap).to(torch.float64)
        terms, value = _check_against_scipy(feas, model, q, qd, qdd, None, acts, cap)
        assert (value > 1.0).sum() >= 3                           # infeasible frames: the bounds bind
        f = terms.actuator_force.detach()
        assert bool(((f[:, 2].abs() - cap).abs() < 1e-6).any())  # the capped actuator at its bound somewhere


def test_actuator_columns_match_finite_differences(walk):
    """Feasibility's actuator columns (Rajagopal2016, through the knee coupler) against finite
    differences of the body poses, on the actuated rows."""
    model = walk[0]
    acts = [Actuator("p_patella", "PointActuator", 3.0, body="patella_r", point=(0.01, 0.02, 0.0),
                     direction=(0.0, 1.0, 0.0)),
            Actuator("t_hand", "TorqueActuator", 1.0, body="hand_l", body_b="torso", direction=(0.3, 1.0, 0.0)),
            Actuator("c_beta", "CoordinateActuator", 1.0, coordinate="knee_angle_r_beta"),
            Actuator("c_elbow", "CoordinateActuator", 2.0, coordinate="elbow_flex_r")]
    muscles = HillMuscles(model.spec.muscles, family="degroote2016", tendon="rigid").to(torch.float64)
    feas = Feasibility(model, muscles, None, actuators=acts)
    g = torch.Generator().manual_seed(4)
    q = model.enforce_couplers(model.default_pose() + 0.3 * torch.randn(2, model.n_q, generator=g,
                                                                        dtype=torch.float64))
    act = actuated_coordinates(model)
    cols = feas.actuator_columns(q)
    ref = _fd_columns(model, acts, q, act)
    assert cols.shape == (2, len(act), 4)
    assert torch.allclose(cols, ref, atol=1e-6), (cols - ref).abs().max()
    assert float(ref.abs().max(1).values.min()) > 1e-3           # every column does something


def test_coordinates_no_muscle_crosses(data_root):
    """The structural rule (joints between a muscle's path bodies) against the moment arms at
    random poses: a coordinate is crossed iff some moment arm exceeds 0.01 mm there
    (PolynomialPaths' SPAN_THRESHOLD). Rajagopal2016's lumbar and arms, Hamner2010's arms and no
    coordinate of gait2392 are unmuscled, as the models' papers describe them."""
    expect = {RAJAGOPAL: UNMUSCLED_RAJAGOPAL, HAMNER: UNMUSCLED_RAJAGOPAL[3:], GAIT: []}
    for path, unmuscled in expect.items():
        model = torchmsk.load_model(data_root / path)
        act = [model.coordinate_names[i] for i in actuated_coordinates(model)]
        crossed = crossed_coordinates(model)
        assert [c for c in act if c not in crossed] == unmuscled
        g = torch.Generator().manual_seed(1)
        lo, hi = model.range_lo.clamp(min=-2.0), model.range_hi.clamp(max=2.0)
        q = model.enforce_couplers(lo + (hi - lo) * torch.rand(3, model.n_q, generator=g, dtype=torch.float64))
        _, r = model.moment_arms(q)
        spans = r.abs().amax((0, 1)) > 1e-5
        assert [c for c in act if not bool(spans[model.coordinate_index[c]])] == unmuscled, path
        acts = select_actuators(model)
        if path == HAMNER:
            assert [a.coordinate for a in acts] == unmuscled
            assert all(a.min_control == -ACTUATOR_CAP and a.max_control == ACTUATOR_CAP for a in acts)
        elif path == RAJAGOPAL:                # its own actuators drive them all: none added
            assert [a.name for a in acts] == [a.name for a in from_model(model)]
        else:
            assert acts == []


def _gait_frames(data_root, n=8):
    model = torchmsk.load_model(data_root / GAIT)
    mot = torchmsk.read_motion(data_root / "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot")
    return (model, torchmsk.motion_coordinates(mot, model)[100:100 + n][None],
            1.0 / float(np.diff(mot.time).mean()))


def test_gait2392_loss_unchanged_by_the_default_actuators(data_root):
    """gait2392 has muscles on every actuated coordinate and no actuators: the default adds none
    and the loss is bit-identical to the one without actuators."""
    model, q, fps = _gait_frames(data_root)
    default, none = PhysiologicalLoss(model), PhysiologicalLoss(model, actuators=None)
    assert default.feasibility.actuators == []
    a, b = default(q, fps), none(q, fps)
    assert torch.equal(a, b) and float(a) > 0


def test_rajagopal_frames_arms_and_lumbar_by_their_actuators(walk, data_root):
    """Walk frames of the scaled Rajagopal2016 with the ground model: with the model's own arm and
    lumbar actuators (±∞ × 10, bounded at max_torque) the QP matches scipy's BVLS on the same
    columns and bounds; every unmuscled row has the closed form τ_ext = clip(τ, ±max_torque) − τ
    (zero at the default bound, the torque beyond it at a small one); without actuators those rows
    keep their whole torque."""
    model, motion, _ = walk
    q = model.enforce_couplers(torchmsk.motion_coordinates(motion, model)[60:66])
    qd, qdd = finite_differences(q, 0.01)
    muscles = HillMuscles(model.spec.muscles, family="degroote2016", tendon="rigid").to(torch.float64)
    contact = GroundContact(model)
    x = contact.positions(model.kinematics(q))
    contact.fit_plane_height(x)
    on = contact.plane.height(x) < 0.04
    acts = select_actuators(model)
    act = actuated_coordinates(model)
    rows = [act.index(model.coordinate_index[c]) for c in UNMUSCLED_RAJAGOPAL]
    for cap in (ACTUATOR_CAP, 2.0):
        feas = Feasibility(model, muscles, contact, actuators=acts, max_torque=cap)
        assert feas.idle_actuators == ["wrist_flex_r", "wrist_dev_r", "wrist_flex_l", "wrist_dev_l"]  # locked
        terms, _ = _check_against_scipy(feas, model, q, qd, qdd, on, feas.actuators, cap)
        tau = terms.tau.detach()[:, act][:, rows]
        assert torch.allclose(terms.tau_ext.detach()[:, rows], tau.clamp(-cap, cap) - tau, atol=1e-6)
    assert float(tau.abs().max()) > 2.5                           # the small bound binds
    bare = Feasibility(model, muscles, contact)(q, qd, qdd, on, warm_start=False)
    assert torch.allclose(bare.tau_ext.detach()[:, rows], -tau, atol=1e-6)


def _vertices(data_root, mesh):
    from torchmsk.io.vtp import read_vtp
    v = np.asarray(read_vtp(data_root / "opensim-models/Geometry" / mesh.file).points, float) * np.asarray(mesh.scale)
    return v @ np.asarray(mesh.frame.R).T + np.asarray(mesh.frame.p)


def test_contact_points_follow_the_model_foot_mesh(data_root):
    """Rajagopal2016's feet and a copy whose calcn_r / toes_l meshes are re-scaled (1.3, 0.9, 1.1)
    and moved: every sole point lies on the sole of its body's own foot mesh (placed as the model
    places it): inside the mesh's outline and within 7 mm (× scale) of the lowest vertex within
    15 mm of it (the meshes' vertices are ~1 cm apart)."""
    model = torchmsk.load_model(data_root / RAJAGOPAL)
    spec = model.spec
    s, p = np.array([1.3, 0.9, 1.1]), np.array([0.01, -0.02, 0.005])
    for b in ("calcn_r", "toes_l"):
        body = spec.body(b)
        body.meshes = [dataclasses.replace(body.meshes[0], scale=tuple(s),
                                           frame=dataclasses.replace(body.meshes[0].frame, p=p))]
    moved = torchmsk.Model(spec)
    original = default_contact_points(torchmsk.load_model(data_root / RAJAGOPAL))
    for m in (torchmsk.load_model(data_root / RAJAGOPAL), moved):
        pts = default_contact_points(m)
        assert len(pts) == 12 and [c.foot for c in pts] == ["right"] * 6 + ["left"] * 6
        for c in pts:
            k = float(s.max()) if m is moved and c.body in ("calcn_r", "toes_l") else 1.0
            v = _vertices(data_root, m.spec.body(c.body).meshes[0])
            x = np.asarray(c.location)
            assert (v[:, [0, 2]].min(0) < x[[0, 2]]).all() and (x[[0, 2]] < v[:, [0, 2]].max(0)).all()
            near = np.linalg.norm((v - x)[:, [0, 2]], axis=1) < 0.015 * k
            assert near.sum() >= 5 and abs(v[near, 1].min() - x[1]) < 7e-3 * k, (c.name, v[near, 1].min(), x)
    changed = [a.name for a, b in zip(original, default_contact_points(moved)) if a.location != b.location]
    assert changed == ["heel_medial_r", "heel_lateral_r", "meta1_r", "meta5_r", "hallux_l", "toe5_l"]


def test_a_model_without_feet_is_a_clear_error(data_root, tmp_path):
    """arm26 has no calcn/toes: GroundContact, the loss with ground=True and the pipeline name what
    to configure (contact.points / contact_points); contact.points on a missing body names the
    entry; configured points are used."""
    from torchmsk.dynamics.contact import ContactPoint
    from torchmsk.pipeline.config import parse_config
    from torchmsk.pipeline.problem import contact_points, load_problem
    arm = torchmsk.load_model(data_root / ARM26)
    with pytest.raises(ConfigError, match=r"contact\.points=.*contact_points="):
        GroundContact(arm)
    with pytest.raises(ConfigError, match="contact_points"):
        PhysiologicalLoss(arm, ground=True)
    assert PhysiologicalLoss(arm).contact is None           # auto: an arm held by its base
    cfg = parse_config({"model": {"file": str(data_root / ARM26)}, "motion": {"file": str(tmp_path / "none.mot")}})
    with pytest.raises(ConfigError, match=r"contact\.points"):
        load_problem(cfg)                                    # before the motion is read
    bad = parse_config({"contact": {"points": [{"body": "r_hand", "location": [0, 0, 0], "foot": "right"}]}})
    with pytest.raises(ConfigError, match=r"contact\.points\[0\]\.body='r_hand'"):
        contact_points(arm, bad.contact)
    with pytest.raises(ConfigError, match=r"contact\.points\[0\]\.foot"):
        parse_config({"contact": {"points": [{"body": "base", "location": [0, 0, 0], "foot": "middle"}]}})
    good = parse_config({"contact": {"points": [{"body": "r_ulna_radius_hand", "location": [0, -0.2, 0],
                                                 "foot": "right"}, {"body": "base", "location": [0.1, 0, 0],
                                                                    "foot": "left"}]}})
    pts = contact_points(arm, good.contact)
    assert pts == [ContactPoint("r_ulna_radius_hand_0", "r_ulna_radius_hand", (0.0, -0.2, 0.0), "right"),
                   ContactPoint("base_1", "base", (0.1, 0.0, 0.0), "left")]
    assert GroundContact(arm, points=pts).names == ["r_ulna_radius_hand_0", "base_1"]
    # a foot body without Delp's foot mesh: where its sole lies is unknown
    spec = torchmsk.load_model(data_root / RAJAGOPAL).spec
    mesh = spec.body("calcn_l").meshes[0]
    spec.body("calcn_l").meshes = []
    with pytest.raises(ConfigError, match=r"'calcn_l' carries no Delp foot mesh.*contact\.points="):
        default_contact_points(torchmsk.Model(spec))
    spec.body("calcn_l").meshes = [dataclasses.replace(mesh, file="geometry/Foot_L.stl")]
    assert len(default_contact_points(torchmsk.Model(spec))) == 12


def test_model_actuators_config(data_root, tmp_path):
    """model=rajagopal2016: its own actuators, bounded; model=hamner2010: unmuscled arms;
    model.actuators.files: the gait2392 pipeline's residual file read (its pelvis residuals drive
    no actuated coordinate: the balance term measures the root); bad values name their key."""
    from torchmsk.data import config_dir
    from torchmsk.pipeline.config import _load_yaml, config_hash, parse_config
    from torchmsk.pipeline.problem import actuator_report, load_actuators
    raj = parse_config({"model": _load_yaml(config_dir() / "model" / "rajagopal2016.yaml")})
    assert raj.model.file == RAJAGOPAL and raj.model.actuators.unmuscled == 1000.0
    model = torchmsk.load_model(data_root / RAJAGOPAL)
    acts = load_actuators(model, raj.model.actuators)
    assert [a.name for a in acts] == [a.name for a in from_model(model)]
    rep = actuator_report(acts)
    assert rep[0] == {"name": "lumbar_ext", "type": "CoordinateActuator", "coordinate": "lumbar_extension",
                      "min": -1000.0, "max": 1000.0}
    ham = parse_config({"model": _load_yaml(config_dir() / "model" / "hamner2010.yaml")})
    acts = load_actuators(torchmsk.load_model(data_root / HAMNER), ham.model.actuators)
    assert [a.coordinate for a in acts] == UNMUSCLED_RAJAGOPAL[3:]
    gait = torchmsk.load_model(data_root / GAIT)
    default = parse_config({})
    assert load_actuators(gait, default.model.actuators) == []
    files = parse_config({"model": {"actuators": {"files": [
        "opensim-models/Pipelines/Gait2392_Simbody/gait2392_SO_weak_Residual_Actuators.xml"]}}})
    acts = load_actuators(gait, files.model.actuators)
    assert [a.name for a in acts] == ["FX", "FY", "FZ", "MX", "MY", "MZ"]
    assert config_hash(files) != config_hash(default)
    muscles = HillMuscles(gait.spec.muscles, family="degroote2016", tendon="rigid").to(torch.float64)
    feas = Feasibility(gait, muscles, None, actuators=acts)
    q = gait.default_pose()[None] + 0.1
    assert float(feas.actuator_columns(q).abs().max()) < 1e-12  # the root's rows only
    with pytest.raises(ConfigError, match=r"model\.actuators\.unmuscled=-1"):
        parse_config({"model": {"actuators": {"unmuscled": -1}}})
    with pytest.raises(ConfigError, match=r"model\.actuators\.max_torque"):
        parse_config({"model": {"actuators": {"max_torque": 0}}})
    missing = parse_config({"model": {"actuators": {"files": [str(tmp_path / "nope.xml")]}}})
    with pytest.raises(ConfigError, match="nope.xml"):
        load_actuators(gait, missing.model.actuators)
    bad = tmp_path / "bad.xml"
    bad.write_text('<OpenSimDocument><ForceSet><objects><CoordinateActuator name="x"><coordinate>wrist'
                   '</coordinate></CoordinateActuator></objects></ForceSet></OpenSimDocument>')
    with pytest.raises(ConfigError, match="bad.xml.*'wrist'"):
        load_actuators(gait, parse_config({"model": {"actuators": {"files": [str(bad)]}}}).model.actuators)
    assert read_actuators(bad)[0].coordinate == "wrist"


def test_loss_options_for_actuators(walk):
    """PhysiologicalLoss(actuators=...): the default 'unmuscled' drives Rajagopal's arms and
    lumbar by its own actuators; None leaves them to the (absent) muscles; a list is used as given;
    bad values are ConfigErrors."""
    model = walk[0]
    assert PhysiologicalLoss(model, ground=False).feasibility.actuator_names == [
        a.name for a in from_model(model) if not a.name.startswith("wrist")]
    assert PhysiologicalLoss(model, ground=False, actuators=None).feasibility.actuators == []
    one = [Actuator("lumbar", "CoordinateActuator", 1.0, -50.0, 50.0, coordinate="lumbar_extension")]
    assert PhysiologicalLoss(model, ground=False, actuators=one).feasibility.actuator_names == ["lumbar"]
    with pytest.raises(ConfigError, match="'all'"):
        PhysiologicalLoss(model, ground=False, actuators="all")
    with pytest.raises(ConfigError, match="max_torque"):
        PhysiologicalLoss(model, ground=False, max_torque=-1.0)
    with pytest.raises(ConfigError, match="'nowhere'"):
        PhysiologicalLoss(model, ground=False, actuators=[Actuator("x", "CoordinateActuator", coordinate="nowhere")])


def test_loss_on_rajagopal_gradcheck_and_captured_below_noisy(walk):
    """PhysiologicalLoss(Rajagopal2016) (its default: own arm/lumbar actuators, the ground model):
    directional gradcheck (float64, 4 frames, regularization 1e-4) along three random directions
    of q; on 40 real walk frames (100 Hz) the captured motion scores below the same with 1° noise."""
    model, motion, _ = walk
    q_walk = model.enforce_couplers(torchmsk.motion_coordinates(motion, model))
    loss = PhysiologicalLoss(model, regularization=1e-4, ground_height="auto")
    q0 = q_walk[60:64][None].detach()
    g = torch.Generator().manual_seed(0)
    free = (~(model.locked | model.dependent)).to(torch.float64)
    U = torch.randn(3, 1, 4, model.n_q, generator=g, dtype=torch.float64) * 0.01 * free
    z = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    contact = loss(q0, 100.0, return_parts=True)[1].contact

    def f(z):
        return loss(q0 + (z[:, None, None, None] * U).sum(0), 100.0, contact=contact)

    assert torch.autograd.gradcheck(f, (z,), eps=1e-6, atol=1e-5, rtol=1e-4)
    plain = PhysiologicalLoss(model, ground_height="auto")
    captured = q_walk[40:80][None]
    noisy = captured + torch.deg2rad(torch.tensor(1.0, dtype=torch.float64)) * torch.randn(
        captured.shape, generator=g, dtype=torch.float64) * free
    a, b = plain(captured, 100.0), plain(model.enforce_couplers(noisy), 100.0)
    print(f"rajagopal loss: captured {float(a):.4g}, 1 deg noise {float(b):.4g}")
    assert float(a) < float(b), (float(a), float(b))


@pytest.mark.slow            # ~50 s: one LM iteration on Rajagopal2016 is ~45 s on one loaded core
def test_rajagopal_smoke_conversion(walk, data_root, tmp_path, monkeypatch):
    """model=rajagopal2016 on the walk (the scaled model written as .osim, OpenSim's IK as .mot),
    a 0.4 s window, 1 LM iteration: runs end to end, reports its arm and lumbar actuators and
    writes their torques to forces.sto."""
    from torchmsk import pipeline
    from torchmsk.data import config_dir
    from torchmsk.io.motion import write_motion
    from torchmsk.io.osim_writer import write_scaled_osim
    from torchmsk.io.storage import read_storage
    from torchmsk.pipeline.config import _load_yaml
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    model, motion, factors = walk
    osim = tmp_path / "rajagopal_walk.osim"
    write_scaled_osim(model.spec, osim, scales=factors, source=str(data_root / RAJAGOPAL))
    mot = tmp_path / "walk_ik.mot"
    write_motion(mot, model, motion.time, torchmsk.motion_coordinates(motion, model))
    cfg = {"model": {**_load_yaml(config_dir() / "model" / "rajagopal2016.yaml"), "file": str(osim)},
           "motion": {"file": str(mot), "start": 0.8, "end": 1.2, "lowpass": 6.0},
           "optim": {"lm_steps": 1, "progress": False, "checkpoint_every": 0}, "threads": 1}
    t0 = time.perf_counter()
    report = pipeline.run(cfg, tmp_path / "run")
    wall = time.perf_counter() - t0
    print(f"rajagopal smoke: {wall:.1f} s, J {report['J_initial']:.4g} -> {report['J_final']:.4g}, "
          f"tau_ext_rms {report['tau_ext_rms']:.3g}, balance_rms {report['balance_rms']:.3g}, "
          f"zmp inside {report['zmp_inside_fraction']:.3f}, iterations {report['iterations']}, "
          f"conversion {report['retarget']['wall_s']:.1f} s")
    names = [a["name"] for a in report["actuators"]]
    assert "shoulder_flex_r" in names and "lumbar_ext" in names
    saved = json.loads((tmp_path / "run" / "report.json").read_text())
    assert saved["actuators"] == report["actuators"]
    forces = read_storage(tmp_path / "run" / "forces.sto")
    assert "lumbar_ext" in forces.labels and "elbow_flex_l" in forces.labels
    lumbar = forces.data[:, forces.labels.index("lumbar_ext")]
    assert np.isfinite(lumbar).all() and np.abs(lumbar).max() > 1.0
    for name in ("motion_converted.mot", "activations.sto", "grf.mot", "residuals.sto", "history.csv"):
        assert (tmp_path / "run" / name).is_file()


def test_loss_on_hamner_running(data_root):
    """PhysiologicalLoss(Hamner2010) on the shared running IK (the generic model, 60 Hz, 1 s with
    flight phases): its arms torque-driven by the default unmuscled actuators; the captured run
    scores below the same with 1° noise, and finitely in flight."""
    model = torchmsk.load_model(data_root / HAMNER)
    mot = torchmsk.read_motion(data_root / "opensim-models/Pipelines/Hamner/outputReference/ResultsIK/"
                                           "subject02_running_ik.mot")
    fps = 1.0 / float(np.diff(mot.time).mean())
    q = torchmsk.motion_coordinates(mot, model)[120:180][None]
    loss = PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto")   # a treadmill
    assert loss.feasibility.actuator_names == [f"unmuscled_{c}" for c in UNMUSCLED_RAJAGOPAL[3:]]
    a, parts = loss(q, fps, return_parts=True)
    assert bool((~parts.support).any()) and bool(parts.support.any())      # flight and stance
    g = torch.Generator().manual_seed(2)
    free = (~(model.locked | model.dependent)).to(torch.float64)
    noisy = q + torch.deg2rad(torch.tensor(1.0, dtype=torch.float64)) * torch.randn(
        q.shape, generator=g, dtype=torch.float64) * free
    b = loss(noisy, fps)
    print(f"hamner loss: captured {float(a):.4g}, 1 deg noise {float(b):.4g}, flight frames "
          f"{int((~parts.support).sum())}/{parts.support.numel()}")
    assert torch.isfinite(a).all() and float(a) < float(b)
