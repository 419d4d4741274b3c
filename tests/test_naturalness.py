"""torchmsk.metrics.naturalness on gait2392 motions built by hand, each with an answer known in closed
form: a constant torso tilt from the pelvis and lumbar coordinates (and under a turned gravity), a
trunk rocking sinusoidally (RMS sway β/√2), peaks and limits set directly, a synthetic gait with a
known contact schedule (stance fractions, cadence) and legs swung by the hips (step length from
the rotation of the hip-to-heel vector), a kick whose toe circles the hip (peak speed ω ρ); the
captured subject01 walk for the gait identity speed = step length × cadence; check_bands on
hand-made metrics."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from torchmsk.errors import ConfigError, MotionError
from torchmsk.metrics.naturalness import BANDS, check_bands, naturalness

GAIT2392 = "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim"
D = math.pi / 180


@pytest.fixture(scope="module")
def model(data_root):
    from torchmsk.model.model import load_model
    return load_model(data_root / GAIT2392)


def _motion(model, T, **coords):
    """(T, n_q) at the default pose (zeros) with the given coordinates (scalars or (T,) arrays, rad)."""
    q = torch.zeros(T, model.n_q, dtype=torch.float64)
    for name, v in coords.items():
        q[:, model.coordinate_index[name]] = torch.as_tensor(v, dtype=torch.float64)
    return q


def _value(m, name):
    assert m[name].get("absent") is None, m[name]
    return m[name]["value"]


def test_constant_torso_tilt_gives_the_lean(model):
    # gait2392's pelvis_tilt and lumbar_extension both turn about z: the torso is Rz(a + b) and its
    # y axis leans forward (toward the pelvis's x) by -(a + b)
    a, b = 5 * D, -25 * D
    t = np.linspace(0, 1, 11)
    m = naturalness(model, t, _motion(model, 11, pelvis_tilt=a, lumbar_extension=b))
    assert _value(m, "torso_forward_lean_mean_deg") == pytest.approx(20.0, abs=1e-9)
    assert _value(m, "torso_forward_lean_max_deg") == pytest.approx(20.0, abs=1e-9)
    assert _value(m, "torso_tilt_max_deg") == pytest.approx(20.0, abs=1e-9)
    assert _value(m, "trunk_pitch_coordinates_mean_deg") == pytest.approx(20.0, abs=1e-12)
    assert _value(m, "pelvis_anterior_tilt_mean_deg") == pytest.approx(-5.0, abs=1e-12)
    assert _value(m, "lumbar_extension_mean_deg") == pytest.approx(-25.0, abs=1e-12)
    assert _value(m, "trunk_sway_deg") == pytest.approx(0.0, abs=1e-6)
    # a heading (pelvis_rotation about y) does not change the lean along the heading
    m = naturalness(model, t, _motion(model, 11, pelvis_rotation=60 * D, lumbar_extension=-30 * D))
    assert _value(m, "torso_forward_lean_mean_deg") == pytest.approx(30.0, abs=1e-9)
    # an upright torso under gravity turned 30° backward (walking up a 30° slope) leans 30° forward
    g = 9.81 * np.array([math.sin(30 * D), -math.cos(30 * D), 0.0])
    m = naturalness(model, t, _motion(model, 11), gravity=g)
    assert _value(m, "torso_forward_lean_mean_deg") == pytest.approx(30.0, abs=1e-9)
    assert _value(m, "torso_tilt_max_deg") == pytest.approx(30.0, abs=1e-9)
    # float32 model and motion: the same numbers to float32 round-off
    m32 = copy.deepcopy(model).float()
    m = naturalness(m32, t, _motion(model, 11, pelvis_tilt=a, lumbar_extension=b).float())
    assert _value(m, "torso_forward_lean_mean_deg") == pytest.approx(20.0, abs=1e-4)


def test_trunk_sway_of_a_rocking_torso(model):
    beta, N = 8 * D, 40
    t = np.arange(N) / N
    lumbar = beta * np.sin(2 * math.pi * t)               # one whole period: mean orientation upright
    m = naturalness(model, t, _motion(model, N, lumbar_extension=lumbar))
    assert _value(m, "trunk_sway_deg") == pytest.approx(8 / math.sqrt(2), rel=1e-9)
    assert _value(m, "lumbar_extension_range_deg") == pytest.approx(
        (lumbar.max() - lumbar.min()) / D, rel=1e-12)


def test_lumbar_against_the_reference(model):
    t = np.linspace(0, 1, 21)
    lumbar = np.linspace(-40, -10, 21) * D
    ref = _motion(model, 21, lumbar_extension=np.full(21, -18 * D) + np.linspace(-2, 2, 21) * D)
    m = naturalness(model, t, _motion(model, 21, lumbar_extension=lumbar), reference_q=ref)
    assert _value(m, "lumbar_extension_reference_mean_deg") == pytest.approx(-18.0, abs=1e-9)
    assert _value(m, "lumbar_extension_from_reference_mean_max_deg") == pytest.approx(22.0, abs=1e-9)
    # frame by frame: |(-40 + 30 s) - (-18 - 2 + 4 s)| is largest at s = 0: 20
    assert _value(m, "lumbar_extension_vs_reference_max_deg") == pytest.approx(20.0, abs=1e-9)
    assert _value(m, "torso_forward_lean_vs_reference_max_deg") == pytest.approx(20.0, abs=1e-9)
    # a reference of another length: its mean still counts, no frame-by-frame comparison
    m = naturalness(model, t, _motion(model, 21, lumbar_extension=lumbar), reference_q=ref[:7])
    assert m["lumbar_extension_vs_reference_max_deg"]["value"] is None
    assert "7 frames" in m["lumbar_extension_vs_reference_max_deg"]["absent"]


def test_peak_angles_and_limits(model):
    T = 20
    t = np.linspace(0, 1, T)
    knee = np.zeros(T)
    knee[:3] = -120 * D                                   # gait2392's knee range is -120..10°: on the limit
    knee[3:] = np.linspace(-60, -5, T - 3) * D
    q = _motion(model, T, knee_angle_r=knee, hip_flexion_l=np.linspace(-10, 95, T) * D,
                ankle_angle_r=np.linspace(-30, 12, T) * D)
    m = naturalness(model, t, q)
    assert _value(m, "knee_flexion_r_peak_deg") == pytest.approx(120.0, abs=1e-9)
    assert _value(m, "hip_flexion_l_peak_deg") == pytest.approx(95.0, abs=1e-9)
    assert _value(m, "ankle_dorsiflexion_r_peak_deg") == pytest.approx(12.0, abs=1e-9)
    assert _value(m, "ankle_plantarflexion_r_peak_deg") == pytest.approx(30.0, abs=1e-9)
    assert _value(m, "at_limit_fraction_max") == pytest.approx(3 / 20, abs=1e-12)
    assert m["at_limit_fraction_max"]["coordinate"] == "knee_angle_r"
    assert set(m["at_limit_fraction_max"]["by_coordinate"]) == {"knee_angle_r"}
    # effort: mean of a² over frames and muscles
    a = torch.full((T, 92), 0.3, dtype=torch.float64)
    a[:, 0] = 0.9
    m = naturalness(model, t, q, activations=a)
    assert _value(m, "effort_mean_a2") == pytest.approx((91 * 0.09 + 0.81) / 92, rel=1e-12)


def _hip_to(model, body):
    """Zero-pose vector (3,) from the right hip joint centre (femur_r origin) to a body's origin."""
    kin = model.kinematics(model.default_pose() * 0)
    return (kin.p[model.body_index[body]] - kin.p[model.body_index["femur_r"]]).numpy()


def test_synthetic_gait_stance_cadence_step_length_speed(model):
    """Cycle 1 s at 100 Hz; right strikes at 0.10, 1.10, 2.10 s with stance 0.62 s, left at 0.60,
    1.60 s with stance 0.58 s; hips swing ±α so that at each strike the striking leg is flexed α and
    the other extended α: heel separation along x = 2 |r_y| sin α (r the hip-to-heel vector at the
    zero pose, rotated about z; r_x cancels)."""
    fs, alpha, v = 100, 20 * D, 1.3
    t = np.arange(0, 2.5, 1 / fs)
    T = len(t)
    right = np.zeros(T, bool)
    left = np.zeros(T, bool)
    for s in (0.10, 1.10, 2.10):
        right[round(s * fs):round((s + 0.62) * fs)] = True
    for s in (0.60, 1.60):
        left[round(s * fs):round((s + 0.58) * fs)] = True
    left[:round(0.18 * fs)] = True                       # a stance already under way at the start
    hip_r = alpha * np.cos(2 * math.pi * (t - 0.10))
    q = _motion(model, T, hip_flexion_r=hip_r, hip_flexion_l=-hip_r, pelvis_tx=v * t)
    contact = torch.as_tensor(np.stack([right, right, left], -1))
    foot = torch.tensor([0, 0, 1])
    m = naturalness(model, t, q, contact=contact, contact_foot=foot, ground_velocity=[0.0, 0.0, 0.0])
    assert _value(m, "stance_r_pct") == pytest.approx(62.0, abs=1e-9)
    assert m["stance_r_pct"]["cycles"] == 2
    assert _value(m, "stance_l_pct") == pytest.approx(58.0, abs=1e-9)
    assert _value(m, "stance_asymmetry_pp") == pytest.approx(4.0, abs=1e-9)
    assert _value(m, "cadence_steps_per_min") == pytest.approx(120.0, rel=1e-9)
    r_y = _hip_to(model, "calcn_r")[1]
    assert _value(m, "step_length_m") == pytest.approx(2 * abs(r_y) * math.sin(alpha), rel=1e-9)
    assert _value(m, "walking_speed_m_s") == pytest.approx(v, rel=1e-9)
    # the same walk on a treadmill: the pelvis stays, the belt moves back at v
    q_tm = _motion(model, T, hip_flexion_r=hip_r, hip_flexion_l=-hip_r)
    m = naturalness(model, t, q_tm, contact=contact, contact_foot=foot, ground_velocity=[-v, 0.0, 0.0])
    assert _value(m, "walking_speed_m_s") == pytest.approx(v, rel=1e-9)
    assert _value(m, "step_length_m") == pytest.approx(2 * abs(r_y) * math.sin(alpha), rel=1e-9)
    # knee flexion in swing only: the right knee bends 50° while its foot is off the ground
    knee = np.where(right, -5 * D, -50 * D)
    m = naturalness(model, t, _motion(model, T, knee_angle_r=knee), contact=contact, contact_foot=foot)
    assert _value(m, "knee_flexion_r_swing_peak_deg") == pytest.approx(50.0, abs=1e-9)
    # without a schedule the gait measures are absent, saying why
    m = naturalness(model, t, q)
    assert m["cadence_steps_per_min"]["value"] is None and "contact" in m["cadence_steps_per_min"]["absent"]


def test_captured_walk_speed_is_step_length_times_cadence(model, data_root):
    """On the captured subject01 treadmill walk (ground velocity estimated from the stance feet)
    the measures obey speed = step length × step frequency, which no single one of them enforces."""
    from torchmsk.dynamics.contact import GroundContact
    from torchmsk.io.motion import read_motion
    from torchmsk.model.coordinates import motion_coordinates
    mot = read_motion(data_root / "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1_ik.mot")
    keep = (mot.time >= 0.5) & (mot.time <= 3.5)
    t = mot.time[keep]
    q = motion_coordinates(mot, model)[torch.as_tensor(keep)]
    c = GroundContact(model)
    x = c.positions(model.kinematics(q))
    c.fit_plane_height(x)
    phases = c.phases_from_motion(x, t)
    m = naturalness(model, t, q, contact=phases, contact_foot=c.foot, kind="walk")
    speed, step, cadence = (_value(m, k) for k in ("walking_speed_m_s", "step_length_m", "cadence_steps_per_min"))
    assert speed == pytest.approx(step * cadence / 60, rel=0.1)
    assert 50 < _value(m, "stance_r_pct") < 75 and 50 < _value(m, "stance_l_pct") < 75   # a walk, not a run
    assert m["walking_speed_m_s"]["ground_velocity_estimated"] is True


def test_kick_peak_toe_speed_and_knees_at_contact(model):
    """The right hip swings θ(t) = A sin(π (t - t0) / P) with the rest fixed: the right toe circles
    the hip joint's z axis at radius ρ (its distance from the axis), fastest at t0 with speed
    ρ A π / P; the left knee (support) is held at 40°, the right (kicking) at 20° of flexion."""
    fs, A, P, t0 = 1000, 60 * D, 0.6, 0.5
    t = np.arange(0, 1.0 + 1e-9, 1 / fs)
    theta = A * np.sin(math.pi * (t - t0) / P)
    q = _motion(model, len(t), hip_flexion_r=theta, knee_angle_l=-40 * D, knee_angle_r=-20 * D)
    m = naturalness(model, t, q, kind="kick", ground_height=-1.0)
    # hip-to-toe vector with the right knee at 20° (the knee is fixed, so compute it at that pose)
    kin = model.kinematics(_motion(model, 1, knee_angle_r=-20 * D)[0])
    r = (kin.p[model.body_index["toes_r"]] - kin.p[model.body_index["femur_r"]]).numpy()
    rho = math.hypot(r[0], r[1])
    assert m["kicking_side"]["value"] == "right"
    assert _value(m, "kick_foot_peak_speed_m_s") == pytest.approx(rho * A * math.pi / P, rel=1e-5)
    assert _value(m, "ball_contact_time_s") == pytest.approx(t0, abs=1.5 / fs)
    assert _value(m, "support_knee_flexion_at_contact_deg") == pytest.approx(40.0, abs=1e-9)
    assert _value(m, "kicking_knee_flexion_at_contact_deg") == pytest.approx(20.0, abs=1e-9)
    assert m["support_knee_flexion_at_contact_deg"]["band"] == BANDS["kick"]["support_knee_flexion_at_contact_deg"][0]
    # the toe's height: the hip's height plus the rotated vector's y, highest at the largest angle
    hip_y = float(kin.p[model.body_index["femur_r"], 1])
    expected = hip_y + max(r[0] * math.sin(a) + r[1] * math.cos(a) for a in theta) + 1.0
    assert _value(m, "kick_height_m") == pytest.approx(expected, abs=1e-9)
    # joints other than the kicking leg's against a base with the left knee 10° straighter
    base = q.clone()
    base[:, model.coordinate_index["knee_angle_l"]] = -30 * D
    m = naturalness(model, t, q, kind="kick", reference_q=base)
    assert _value(m, "non_kicking_joints_rms_vs_reference_max_deg") == pytest.approx(10.0, abs=1e-9)
    assert m["non_kicking_joints_rms_vs_reference_max_deg"]["coordinate"] == "knee_angle_l"


def test_bad_input(model):
    t = np.linspace(0, 1, 5)
    with pytest.raises(MotionError, match="times has 4 entries"):
        naturalness(model, t[:4], _motion(model, 5))
    with pytest.raises(MotionError, match="last dim"):
        naturalness(model, t, torch.zeros(5, 3, dtype=torch.float64))
    with pytest.raises(MotionError, match="contact must be"):
        naturalness(model, t, _motion(model, 5), contact=torch.ones(5, 3, dtype=torch.bool),
                    contact_foot=torch.tensor([0, 1]))
    with pytest.raises(ConfigError, match="kind"):
        naturalness(model, t, _motion(model, 5), kind="run")


def _m(**values):
    return {k: {"value": v} for k, v in values.items()}


def test_check_bands_of_the_experiments():
    ok = _m(lumbar_extension_from_reference_mean_max_deg=19.0, torso_tilt_max_deg=44.0, hip_flexion_r_peak_deg=99.0,
            hip_flexion_l_peak_deg=80.0, at_limit_fraction_max=0.05)
    assert all(row[3] for row in check_bands(ok, "slope30"))
    bad = dict(ok, torso_tilt_max_deg={"value": 70.0})
    assert [row[0] for row in check_bands(bad, "slope30") if not row[3]] == ["torso_tilt_max_deg"]

    base = _m(stance_asymmetry_pp=-2.0, knee_flexion_r_swing_peak_deg=60.0)
    limp = _m(stance_asymmetry_pp=8.0, knee_flexion_r_swing_peak_deg=35.0, lumbar_extension_vs_reference_max_deg=6.0,
              torso_forward_lean_vs_reference_max_deg=4.0)
    rows = check_bands(limp, "limp", base=base)
    assert rows[0][1] == pytest.approx(6.0) and all(r[3] for r in rows)
    rows = check_bands(dict(limp, stance_asymmetry_pp={"value": 5.0}), "limp", base=base)
    assert not rows[0][3]                                    # 5 - 2 = 3 pp more: not enough
    with pytest.raises(ConfigError, match="base="):
        check_bands(limp, "limp")

    captured = _m(support_knee_flexion_at_contact_deg=42.0)
    spring = _m(support_knee_flexion_at_contact_deg=55.0, non_kicking_joints_rms_vs_reference_max_deg=3.0)
    rows = check_bands(spring, "spring_kick", captured=captured)
    assert [r[3] for r in rows] == [False, True, True]       # 13° from the capture
    crouched = _m(support_knee_flexion_at_contact_deg=75.0)   # a capture that does not allow <= 60°
    assert len(check_bands(_m(support_knee_flexion_at_contact_deg=70.0, non_kicking_joints_rms_vs_reference_max_deg=1.0),
                           "spring_kick", captured=crouched)) == 2
    reps = [_m(kick_height_m=0.26, kick_foot_peak_speed_m_s=12.0), _m(kick_height_m=0.19, kick_foot_peak_speed_m_s=11.0)]
    rows = check_bands(dict(reps[-1], **_m(support_knee_flexion_at_contact_deg=45.0)), "fatigue_kick",
                       captured=captured, repetitions=reps)
    assert all(r[3] for r in rows) and rows[-2][1] == pytest.approx(-0.07)
    with pytest.raises(ConfigError, match="unknown experiment"):
        check_bands(ok, "slope")
    with pytest.raises(ConfigError, match="has no measure"):
        check_bands({}, "slope30")
