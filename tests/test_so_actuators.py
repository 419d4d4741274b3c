"""Point, torque and coordinate actuators wherever actuators are read (issue #17).

- the generalized-force columns against finite differences of body poses (virtual work of a
  force at a material point / a torque on a body pair), on moving poses, with body-fixed and
  global directions and points, and through Rajagopal2016's knee coupler;
- ``torchmsk so --actuators gait2392_SO_weak_Residual_Actuators.xml`` (the shared pipeline's own
  residual file, no reserves) against OpenSim 4.6's StaticOptimization run with the same file
  (``tests/data/opensim/so_weak_residuals_walk1.*``, ``scripts/make_so_actuators_reference.py``);
- reading actuator files (defaults, disabled actuators, OpenSim 3 and 4 flags) and bad input.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import torchmsk
from torchmsk.dynamics.actuators import (Actuator, check_actuators, generalized_columns,
                                         read_actuators)
from torchmsk.errors import ConfigError, ModelError

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"
RESIDUALS = PIPE + "gait2392_SO_weak_Residual_Actuators.xml"
GAIT = PIPE + "OutputReference/subject01_simbody.osim"
RAJAGOPAL = "opensim-models/Models/Rajagopal/Rajagopal2016.osim"
REF = Path(__file__).parent / "data" / "opensim" / "so_weak_residuals_walk1"


def _pose(model, n, seed):
    g = torch.Generator().manual_seed(seed)
    return model.enforce_couplers(model.default_pose() + 0.4 * torch.randn(n, model.n_q, generator=g,
                                                                            dtype=torch.float64))


def _vee(S):
    """Axial vector of a skew matrix (..., 3, 3)."""
    return torch.stack([S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0], S[..., 1, 0] - S[..., 0, 1]], -1) / 2


def _virtual_work_fd(model, q, a, h=1e-6):
    """Column of actuator ``a`` by central differences of the body poses only (no Jacobians): the
    work rate of its force at the material point it acts on, or of its torque on bodyA minus bodyB,
    per unit speed of each independent coordinate (couplers enforced by the kinematics)."""
    kin0 = model.kinematics(q)
    col = torch.zeros(q.shape[:-1] + (model.n_q,), dtype=q.dtype)
    i = model.body_index[a.body] if a.body else 0
    R0, p0 = kin0.R[..., i, :, :], kin0.p[..., i, :]
    d = torch.tensor(a.direction, dtype=q.dtype)
    d = d / d.norm()
    vec = d.expand(p0.shape) if a.force_is_global else (R0 @ d)
    if a.type == "PointActuator":
        x = torch.tensor(a.point, dtype=q.dtype)
        station = (R0.transpose(-1, -2) @ (x - p0)[..., None])[..., 0] if a.point_is_global else x.expand(p0.shape)
    for k in range(model.n_q):
        if bool(model.dependent[k]):
            continue
        e = torch.zeros(model.n_q, dtype=q.dtype)
        e[k] = h
        kp, km = model.kinematics(q + e), model.kinematics(q - e)
        if a.type == "CoordinateActuator":
            c = model.coordinate_index[a.coordinate]
            col[..., k] = (kp.q[..., c] - km.q[..., c]) / (2 * h)
        elif a.type == "PointActuator":
            xp = (kp.R[..., i, :, :] @ station[..., None])[..., 0] + kp.p[..., i, :]
            xm = (km.R[..., i, :, :] @ station[..., None])[..., 0] + km.p[..., i, :]
            col[..., k] = ((xp - xm) / (2 * h) * vec).sum(-1)
        else:
            w = 0
            for b, sign in ((i, 1.0), (model.body_index[a.body_b or "ground"], -1.0)):
                Rd = (kp.R[..., b, :, :] - km.R[..., b, :, :]) / (2 * h)
                w = w + sign * _vee(Rd @ kin0.R[..., b, :, :].transpose(-1, -2))
            col[..., k] = (w * vec).sum(-1)
    return col * a.optimal_force


def _check_columns(model, actuators, q):
    cols = generalized_columns(model, actuators, model.kinematics(q, jacobians=True))
    assert cols.shape == q.shape[:-1] + (model.n_q, len(actuators))
    for j, a in enumerate(actuators):
        ref = _virtual_work_fd(model, q, a)
        assert torch.allclose(cols[..., j], ref, atol=1e-6 * a.optimal_force), (a.name, cols[..., j], ref)
        assert bool((cols[..., j][..., model.dependent] == 0).all())
        assert float(ref.abs().max()) > 1e-3 * a.optimal_force    # the check is not vacuous
    return cols


def test_columns_match_finite_differences_gait2392(data_root):
    """Every flavour of point and torque actuator on a moving pose of the scaled gait2392 model."""
    model = torchmsk.load_model(data_root / GAIT)
    q = _pose(model, 3, seed=2)
    acts = [
        Actuator("p_local", "PointActuator", 2.0, body="tibia_r", point=(0.02, -0.2, 0.01),
                 direction=(1.0, 2.0, -0.5)),                                  # both in the body
        Actuator("p_global_dir", "PointActuator", 1.0, body="femur_l", point=(0.0, -0.1, 0.03),
                 direction=(0.0, -1.0, 0.0), force_is_global=True),
        Actuator("p_global_point", "PointActuator", 1.0, body="calcn_r", point=(0.3, 0.1, 0.2),
                 point_is_global=True, direction=(0.3, 0.0, 1.0)),
        Actuator("t_global", "TorqueActuator", 3.0, body="pelvis", direction=(0.0, 0.0, -1.0),
                 force_is_global=True),                                        # no bodyB
        Actuator("t_pair", "TorqueActuator", 1.0, body="tibia_r", body_b="femur_r",
                 direction=(0.2, -0.4, 1.0)),                                  # axis in tibia_r
        Actuator("t_ground", "TorqueActuator", 1.0, body="torso", body_b="ground",
                 direction=(1.0, 0.0, 0.0), force_is_global=True),
        Actuator("c_knee", "CoordinateActuator", 5.0, coordinate="knee_angle_l"),
    ]
    cols = _check_columns(model, acts, q)
    # a torque between femur_r and tibia_r works on the right knee only (not on the pelvis or hip)
    pair = cols[..., acts.index(acts[4])]
    inside = [model.coordinate_index[c] for c in ("knee_angle_r",)]
    others = [k for k in range(model.n_q) if k not in inside]
    assert float(pair[..., others].abs().max()) < 1e-12 and float(pair[..., inside].abs().min()) > 1e-3


def test_columns_match_finite_differences_through_couplers(data_root):
    """Rajagopal2016: the knee's beta coordinate follows knee_angle through a coupler; actuators on
    the patella, on the coupled coordinate and across the knee fold onto knee_angle."""
    model = torchmsk.load_model(data_root / RAJAGOPAL)
    q = _pose(model, 2, seed=3)
    acts = [
        Actuator("p_patella", "PointActuator", 1.0, body="patella_r", point=(0.01, 0.02, 0.0),
                 direction=(0.0, 1.0, 0.0)),
        Actuator("c_beta", "CoordinateActuator", 1.0, coordinate="knee_angle_r_beta"),
        Actuator("t_knee", "TorqueActuator", 1.0, body="tibia_l", body_b="femur_l",
                 direction=(0.0, 0.0, 1.0), force_is_global=False),
    ]
    _check_columns(model, acts, q)


def _reference():
    with open(REF.with_suffix(".csv")) as f:
        rows = list(csv.reader(f))
    meta = json.loads(REF.with_suffix(".json").read_text())
    return rows[0], np.array(rows[1:], dtype=float), meta


def _compare(time, muscles, act, actuators, force):
    labels, ref, meta = _reference()
    assert np.abs(np.asarray(time) - ref[:, 0]).max() < 1e-5
    col = {n: i for i, n in enumerate(labels)}
    theirs = ref[:, [col[m] for m in muscles]]
    d_act = float(np.abs(act - theirs).mean())
    mean_ours = np.abs(force).mean(0)
    mean_theirs = np.abs(ref[:, [col[a] for a in actuators]]).mean(0)
    return d_act, mean_ours, mean_theirs, meta


def test_so_with_the_pipeline_residual_file_matches_opensim(data_root):
    """Python API, 0.5–2.5 s (121 frames): mean |Δa| <= 0.03 over 92 muscles (measured 3.2e-4)
    and each residual's mean |force| within 30 % of OpenSim's (measured < 0.01 %); every frame
    solved (OpenSim's IPOPT fails at 0.983 s, where its last iterate still agrees)."""
    from torchmsk.dynamics.tool import prepare_motion, run_inverse_dynamics
    from torchmsk.io.external_loads import read_external_loads
    from torchmsk.optim.static_opt import static_optimization
    model = torchmsk.load_model(data_root / GAIT)
    prepared = prepare_motion(model, torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot"),
                              lowpass_hz=6.0, time_range=(0.5, 2.5))
    idr = run_inverse_dynamics(model, prepared,
                               external_loads=read_external_loads(data_root / PIPE / "subject01_walk1_grf.xml"))
    actuators = read_actuators(data_root / RESIDUALS)
    assert [a.type for a in actuators] == ["PointActuator"] * 3 + ["TorqueActuator"] * 3
    so = static_optimization(model, prepared, idr.tau, actuators=actuators)
    assert bool(so.converged.all()) and float(so.residual.abs().max()) < 1e-6
    d_act, ours, theirs, meta = _compare(prepared.time, so.muscle_names, so.activation.numpy(),
                                         so.actuator_names, so.actuator_force.numpy())
    assert meta["frames"] == len(prepared.time) == 121 and len(meta["failed_frame_times"]) <= 1
    assert d_act <= 0.03
    assert d_act <= 2e-3                                        # far tighter in practice
    assert theirs.min() > 4.0                                   # the residuals carry real load
    assert np.all(np.abs(ours / theirs - 1) <= 0.30)
    assert np.all(np.abs(ours / theirs - 1) <= 0.01)            # far tighter in practice


def test_so_cli_applies_the_residual_file(data_root, tmp_path, monkeypatch, capsys):
    """``torchmsk so --actuators`` with the pipeline's residual file: says what it applied, solves
    every frame, and its outputs agree with OpenSim's."""
    from torchmsk.cli.main import main
    from torchmsk.io.storage import read_storage
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    rc = main(["so", "--model", GAIT, "--motion", PIPE + "subject01_walk1_ik.mot",
               "--external-loads", PIPE + "subject01_walk1_grf.xml", "--lowpass", "6",
               "--time-range", "0.5,2.5", "--actuators", RESIDUALS, "--out-dir", str(tmp_path),
               "--name", "walk"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "actuators applied: 6 (3 PointActuator, 3 TorqueActuator)" in out
    assert "did not converge" not in out
    act = read_storage(tmp_path / "walk_StaticOptimization_activation.sto")
    force = read_storage(tmp_path / "walk_StaticOptimization_force.sto")
    names = ["FX", "FY", "FZ", "MX", "MY", "MZ"]
    assert act.labels[-6:] == names and not any(n.startswith("reserve_") for n in act.labels)
    muscles = act.labels[:-6]
    d_act, ours, theirs, _ = _compare(act.time, muscles, np.stack([act.column(m) for m in muscles], 1),
                                      names, np.stack([force.column(n) for n in names], 1))
    assert d_act <= 0.03 and np.all(np.abs(ours / theirs - 1) <= 0.30)


def _write(path, body):
    path.write_text(f'<?xml version="1.0"?>\n<OpenSimDocument Version="40000">\n<ForceSet name="f">\n'
                    f'{body}\n</ForceSet>\n</OpenSimDocument>\n')
    return path


def test_so_cli_refuses_an_actuator_on_a_missing_body(data_root, tmp_path, monkeypatch, capsys):
    from torchmsk.cli.main import main
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    bad = _write(tmp_path / "bad.xml", '<objects><PointActuator name="FX"><body>pelvis</body></PointActuator>'
                 '<TorqueActuator name="MX"><bodyA>pelvis</bodyA><bodyB>chassis</bodyB></TorqueActuator>'
                 '</objects>')
    rc = main(["so", "--model", GAIT, "--motion", PIPE + "subject01_walk1_ik.mot", "--actuators", str(bad),
               "--out-dir", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 1 and "bad.xml" in err and "'MX'" in err and "'chassis'" in err
    assert not (tmp_path / "out").exists()                      # refused before any work


def test_check_actuators_names_the_file_and_actuator(data_root, tmp_path):
    model = torchmsk.load_model(data_root / GAIT)
    f = _write(tmp_path / "reserves.xml", '<objects>\n<CoordinateActuator name="reserve_elbow">'
               '<coordinate>elbow_flex_r</coordinate></CoordinateActuator>\n</objects>')
    with pytest.raises(ConfigError, match=r"reserves\.xml:5.*'reserve_elbow'.*'elbow_flex_r'"):
        check_actuators(model, read_actuators(f))
    with pytest.raises(ConfigError, match="repeated"):
        check_actuators(model, read_actuators(data_root / RESIDUALS) * 2)


def test_read_actuators_defaults_flags_and_errors(tmp_path):
    """OpenSim's rules: a file's <defaults> fill omitted properties, then OpenSim's own defaults
    (PointActuator direction +x, body-fixed; TorqueActuator axis +z, global); disabled actuators
    (OpenSim 3 isDisabled, OpenSim 4 appliesForce) are skipped."""
    f = _write(tmp_path / "a.xml", """<defaults><PointActuator name="default"><optimal_force>1000</optimal_force>
<force_is_global>true</force_is_global></PointActuator></defaults>
<objects>
<PointActuator name="FX"><body>pelvis</body><point>0.1 0 0</point></PointActuator>
<PointActuator name="FY"><body>pelvis</body><force_is_global>false</force_is_global></PointActuator>
<TorqueActuator name="MZ"><bodyA>pelvis</bodyA><min_control>-infinity</min_control><max_control>5</max_control></TorqueActuator>
<CoordinateActuator name="off3"><isDisabled>true</isDisabled><coordinate>x</coordinate></CoordinateActuator>
<CoordinateActuator name="off4"><appliesForce>false</appliesForce><coordinate>x</coordinate></CoordinateActuator>
<ActivationCoordinateActuator name="r"><coordinate>knee</coordinate><optimal_force>50</optimal_force></ActivationCoordinateActuator>
</objects>""")
    fx, fy, mz, r = read_actuators(f)
    assert (fx.optimal_force, fx.force_is_global, fx.point, fx.direction) == (1000.0, True, (0.1, 0.0, 0.0), (1.0, 0.0, 0.0))
    assert (fy.optimal_force, fy.force_is_global, fy.point_is_global) == (1000.0, False, False)
    assert (mz.direction, mz.force_is_global, mz.body_b, mz.min_control, mz.max_control) == \
        ((0.0, 0.0, 1.0), True, "", -math.inf, 5.0)
    assert (r.type, r.coordinate, r.optimal_force) == ("CoordinateActuator", "knee", 50.0)
    assert "a.xml:" in fx.where
    for body, message in [
        ('<objects><PointActuator name="p"><body>pelvis</body><direction>0 0 0</direction></PointActuator></objects>', "zero direction"),
        ('<objects><TorqueActuator name="t"><axis>1 0</axis><bodyA>pelvis</bodyA></TorqueActuator></objects>', "3 finite numbers"),
        ('<objects><PointActuator name="p"><body>b</body><point>0 nan 0</point></PointActuator></objects>', "3 finite numbers"),
        ('<objects><CoordinateActuator name="c"><coordinate>q</coordinate><max_control>NaN</max_control>'
         '</CoordinateActuator></objects>', "is NaN"),
        ('<objects><CoordinateActuator name="c"><coordinate>q</coordinate><optimal_force>x</optimal_force>'
         '</CoordinateActuator></objects>', "must be a number"),
        ('<objects><CoordinateActuator name="c"><coordinate>q</coordinate><min_control>2</min_control>'
         '<max_control>1</max_control></CoordinateActuator></objects>', "min_control"),
        ('<objects><PointActuator name="p"><point>0 0 0</point></PointActuator></objects>', "names no <body>"),
        ('<objects><Thelen2003Muscle name="m"/></objects>', "unsupported element <Thelen2003Muscle>"),
        ('<objects><TorqueActuator name="t"><bodyA>a</bodyA><torque_is_global>yes</torque_is_global></TorqueActuator></objects>', "true or false"),
    ]:
        with pytest.raises(ModelError, match=message):
            read_actuators(_write(tmp_path / "bad.xml", body))


def test_model_own_point_and_torque_actuators(data_root, tmp_path):
    """Actuators in the model's own ForceSet (OpenSim 4 format) read as in an actuator file: a
    body-fixed PointActuator and a TorqueActuator between two bodies, columns against finite
    differences."""
    from torchmsk.dynamics.actuators import from_model
    text = (data_root / GAIT).read_text()
    own = """<PointActuator name="push"><body>torso</body><point>0.1 0.3 0</point><direction>1 0 0</direction>
<optimal_force>10</optimal_force></PointActuator>
<TorqueActuator name="twist"><bodyA>tibia_l</bodyA><bodyB>femur_l</bodyB><axis>0 0 1</axis>
<torque_is_global>false</torque_is_global><optimal_force>2</optimal_force></TorqueActuator>"""
    head, sep, tail = text.partition('<ForceSet name="forceset">')
    path = tmp_path / "with_actuators.osim"
    path.write_text(head + sep + tail.replace("<objects>", "<objects>" + own, 1))
    model = torchmsk.load_model(path)
    acts = from_model(model)
    assert [(a.name, a.type, a.optimal_force) for a in acts] == [("push", "PointActuator", 10.0),
                                                                 ("twist", "TorqueActuator", 2.0)]
    assert acts[0].where.startswith(str(path)) and not acts[0].force_is_global
    _check_columns(model, acts, _pose(model, 2, seed=5))
