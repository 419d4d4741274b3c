"""Inverse kinematics: synthetic recovery, OpenSim semantics, OpenSim 4.6 on real trials, BVH.

Independent sources: coordinates that generated the markers (synthetic recovery, BVH round trip),
analytic cases (a bound, a fixed coordinate, a coupler), OpenSim 4.6's InverseKinematicsTool on the
same model, markers and setup (``tests/data/ik/*_osim46.csv``, ``scripts/make_ik_reference.py``),
OpenSim 4.6's own scaled Rajagopal model (``rajagopal_scaled_geometry.json``), and the IK files
shipped with opensim-models (``subject01_walk1_ik.mot``, ``subject02_running_ik.mot``).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import torchmsk
from torchmsk.errors import ModelError
from torchmsk.io.bvh import read_bvh, write_bvh
from torchmsk.io.ik_setup import read_ik_setup, read_marker_set, read_scale_set
from torchmsk.io.trc import read_trc
from torchmsk.optim.ik import model_marker_points, model_to_bvh, run_bvh_ik, run_ik, solve_ik
from torchmsk.optim.scale import scale_model

REF = Path(__file__).parent / "data" / "ik"
S01 = "opensim-models/Pipelines/Gait2392_Simbody"
LEGS = ["hip_flexion", "hip_adduction", "hip_rotation", "knee_angle", "ankle_angle"]


def _csv(name):
    rows = list(csv.DictReader(open(REF / name)))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def _rotational(model) -> set[str]:
    """Coordinates that drive a rotation axis of their joint: the ones OpenSim writes in degrees
    (decided from the joint axes, not from torchmsk's motion-type rule)."""
    return {a.coordinate for j in model.spec.joints for a in j.axes[:3] if a.coordinate}


def _osim_q(model, table, coupled=()):
    """Model-order coordinates from an OpenSim .mot table (degrees for rotational coordinates,
    except the coupled ones OpenSim leaves in model units)."""
    rot = _rotational(model) - set(coupled)
    q = np.zeros((len(table["time"]), model.n_q))
    for i, c in enumerate(model.spec.coordinates):
        v = table[c.name]
        q[:, i] = np.deg2rad(v) if c.name in rot else v
    return q


def _rms_deg(a, b):
    return np.rad2deg(np.sqrt(((a - b) ** 2).mean(0)))


@pytest.fixture(scope="module")
def s01(data_root):
    return torchmsk.load_model(data_root / S01 / "OutputReference/subject01_simbody.osim")


@pytest.fixture(scope="module")
def s01_ik(data_root, s01):
    setup = read_ik_setup(data_root / S01 / "subject01_Setup_IK.xml")
    data = read_trc(setup.marker_file)
    return run_ik(s01, data, setup.marker_weights, setup.coordinate_tasks,
                  time_range=setup.time_range)


# ---- synthetic -----------------------------------------------------------------------------------
def _synthetic(model, n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = model.default_pose() + 0.3 * (torch.rand(n, model.n_q, generator=g, dtype=model.dtype) - 0.5)
    q = model.enforce_couplers(q)
    return q, model.markers(q).detach()


def test_recovers_known_coordinates_with_missing_markers(s01):
    """Known q: markers generated at q (some unseen per frame, NaN) give q back; the mtp angles,
    which no subject01 marker sees (none is on the toes), stay at their default."""
    q, x = _synthetic(s01)
    x[0, [0, 8, 13, 37]] = math.nan          # each body keeps enough markers to be determined
    x[3, [7, 24, 29]] = math.nan
    body, local = s01.marker_body, s01.marker_local
    with pytest.warns(UserWarning, match=r"observes \['mtp_angle_r', 'mtp_angle_l'\]"):
        res = solve_ik(s01, x, body, local)
    assert res.unobserved == ["mtp_angle_r", "mtp_angle_l"] and (res.status == "solved").all()
    blind = [s01.coordinate_index["mtp_angle_r"], s01.coordinate_index["mtp_angle_l"]]
    seen = [i for i in range(s01.n_q) if i not in blind]
    assert torch.allclose(res.q[:, seen], q[:, seen], atol=1e-6)
    assert torch.equal(res.q[:, blind], s01.default_pose()[blind].expand(len(q), -1))
    assert float(res.rms.max()) < 1e-7 and bool(res.converged.all())
    assert torch.isnan(res.errors[0, [0, 8, 13, 37]]).all()


def test_bounds_fixed_and_couplers(data_root):
    """Analytic: a knee target past the range stops at the bound; a fixed coordinate keeps q0;
    Rajagopal's coupled knee_angle_beta follows knee_angle (CoordinateCouplerConstraint)."""
    m = torchmsk.load_model(data_root / "opensim-models/Models/Rajagopal/Rajagopal2016.osim")
    q = m.default_pose().clone()
    k = m.coordinate_index["knee_angle_r"]
    q[k] = m.range_hi[k] + 0.3                 # past the clamped range
    h = m.coordinate_index["hip_flexion_l"]
    q[h] = 0.4
    q = m.enforce_couplers(q)[None]
    x = m.markers(q).detach()
    q0 = m.default_pose().clone()
    q0[h] = 0.1
    res = solve_ik(m, x, m.marker_body, m.marker_local, q0=q0, fixed=["hip_flexion_l"])
    assert float(res.q[0, k]) == pytest.approx(float(m.range_hi[k]), abs=1e-9)
    assert float(res.q[0, h]) == pytest.approx(0.1, abs=1e-12)
    assert torch.allclose(m.enforce_couplers(res.q), res.q, atol=1e-12)


def test_unknown_marker_is_named(s01, data_root):
    """A weighted marker the model lacks is an error that names it."""
    data = read_trc(data_root / S01 / "subject01_walk1.trc").window(0.5, 0.55)
    with pytest.raises(ModelError, match="Not.A.Marker"):
        run_ik(s01, data, {"R.ASIS": 1.0, "Not.A.Marker": 1.0})
    with pytest.raises(ModelError, match="Nope"):
        model_marker_points(s01, ["Nope"])


# ---- OpenSim 4.6 on the real trials -----------------------------------------------------------------
def test_subject01_matches_opensim46(s01, s01_ik):
    """OpenSim 4.6 IK, same model/markers/setup: every coordinate within 0.1 deg RMS (0.1 mm for
    translations) over 0.5-2.5 s, the marker RMS within 1%."""
    ref = _csv("subject01_walk1_ik_osim46.csv")
    assert np.allclose(ref["time"], s01_ik.time, atol=1e-6)
    q, qo = s01_ik.q.numpy(), _osim_q(s01, ref)
    for i, c in enumerate(s01.spec.coordinates):
        d = np.sqrt(((q[:, i] - qo[:, i]) ** 2).mean())
        assert (np.rad2deg(d) < 0.1) if c.name in _rotational(s01) else (d < 1e-4), c.name
    ours, theirs = float(s01_ik.rms.mean()), ref["marker_error_RMS"].mean()
    assert abs(ours / theirs - 1) < 0.01


def test_subject01_versus_shipped_file(s01, s01_ik, data_root):
    """The shipped subject01_walk1_ik.mot: hip flexion, knee within 1 deg RMS per leg; where it
    differs more (hip rotation / adduction, ankle, subtalar held at 5 and 15 deg — an older model's
    defaults), OpenSim 4.6 itself differs from it by the same amount (within 0.1 deg)."""
    shipped = torchmsk.read_motion(data_root / S01 / "subject01_walk1_ik.mot")
    idx = shipped.nearest_frames(s01_ik.time)
    qs = torchmsk.motion_coordinates(shipped, s01).numpy()[idx]
    qo = _osim_q(s01, _csv("subject01_walk1_ik_osim46.csv"))
    q = s01_ik.q.numpy()
    for side in "rl":
        for name in LEGS:
            i = s01.coordinate_index[f"{name}_{side}"]
            ours, osim = _rms_deg(q[:, i], qs[:, i]), _rms_deg(qo[:, i], qs[:, i])
            assert abs(ours - osim) < 0.1, name
            if name in ("hip_flexion", "knee_angle"):
                assert ours < 1.0, f"{name}_{side}"


@pytest.fixture(scope="module")
def rajagopal(data_root):
    pipe = data_root / "opensim-models/Pipelines/Rajagopal"
    gen = torchmsk.load_model(data_root / "opensim-models/Models/Rajagopal/Rajagopal2016.osim")
    markers = read_marker_set(pipe / "Scale/subject_scaled_walk_markerset.xml", gen.body_names)
    return scale_model(gen, read_scale_set(pipe / "Scale/scaleSet_applied_walk.xml"), markers=markers)


def test_rajagopal_scaling_matches_opensim(rajagopal):
    """OpenSim's Model::scale with the pipeline's ScaleSet: body masses and mass centres, and all
    107 markers (the 41 placed ones and the generic ones OpenSim scaled, on every body) in ground
    at the default pose — which the scaled joint offsets and translation functions place — agree
    to 1e-9."""
    geo = json.load(open(REF / "rajagopal_scaled_geometry.json"))
    x = rajagopal.markers(rajagopal.default_pose()).detach().numpy()
    assert len(geo["markers"]) == len(rajagopal.marker_names)
    for name, p in geo["markers"].items():
        np.testing.assert_allclose(x[rajagopal.marker_names.index(name)], p, atol=1e-9)
    for b in rajagopal.spec.bodies:
        assert b.mass == pytest.approx(geo["bodies"][b.name]["mass"], rel=1e-12)
        np.testing.assert_allclose(b.mass_center, geo["bodies"][b.name]["mass_center"], atol=1e-12)



def _rajagopal_check(rajagopal, data_root, stride):
    pipe = data_root / "opensim-models/Pipelines/Rajagopal"
    setup = read_ik_setup(pipe / "IK/ik_setup_walk.xml")
    data = read_trc(setup.marker_file).window(*setup.time_range)
    data.time, data.xyz = data.time[::stride], data.xyz[::stride]
    res = run_ik(rajagopal, data, setup.marker_weights, setup.coordinate_tasks)
    ref = _csv("rajagopal_walk_ik_osim46.csv")
    rows = np.searchsorted(ref["time"], res.time - 1e-9)
    qo = _osim_q(rajagopal, ref, coupled=("knee_angle_r_beta", "knee_angle_l_beta"))[rows]
    q = res.q.numpy()
    for side in "rl":
        for name in LEGS:
            i = rajagopal.coordinate_index[f"{name}_{side}"]
            assert _rms_deg(q[:, i], qo[:, i]) < 2.0, f"{name}_{side}"
    ours, theirs = float(res.rms.mean()), ref["marker_error_RMS"][rows].mean()
    assert ours <= 1.1 * theirs
    return ours, theirs


def test_rajagopal_walk_against_opensim46(rajagopal, data_root):
    """OpenSim 4.6 IK on the scaled Rajagopal model (every 6th frame here; the slow test runs all
    238): leg coordinates within 2 deg RMS, marker RMS at most 10% above OpenSim's."""
    _rajagopal_check(rajagopal, data_root, 6)


@pytest.mark.slow
def test_rajagopal_walk_full_trial(rajagopal, data_root):
    """As above, all 238 frames."""
    _rajagopal_check(rajagopal, data_root, 1)


def test_hamner_run_from_the_shared_ik_reconstruction(data_root):
    """The shared subject02_running_ik.mot: markers reconstructed on the Hamner model at its
    coordinates (noiseless), with the Hamner setup's weights, give every free coordinate back
    within 0.01 deg (1e-5 m for the pelvis translations)."""
    pipe = data_root / "opensim-models/Pipelines/Hamner"
    m = torchmsk.load_model(data_root / "opensim-models/Models/Hamner/FullBodyModel_Hamner2010_v2_0.osim")
    shipped = torchmsk.read_motion(pipe / "outputReference/ResultsIK/subject02_running_ik.mot")
    q = torchmsk.motion_coordinates(shipped, m, missing="default", unknown="ignore")[100:400:10]
    setup = read_ik_setup(pipe / "Setup_IK.xml")
    names = [n for n in setup.marker_weights if n in m.marker_names]
    body, local = model_marker_points(m, names)
    x = m.points_in_ground(*m.body_poses(q), body, local).detach()
    w = torch.tensor([setup.marker_weights[n] for n in names], dtype=m.dtype)
    res = solve_ik(m, x, body, local, w)
    assert (res.status == "solved").all()
    for i in torch.nonzero(~(m.locked | m.dependent))[:, 0].tolist():
        d = float((res.q[:, i] - q[:, i]).abs().max())
        name = m.coordinate_names[i]
        assert (d < 1e-5) if name in ("pelvis_tx", "pelvis_ty", "pelvis_tz") else \
            (np.rad2deg(d) < 0.01), name


# ---- BVH --------------------------------------------------------------------------------------------
def test_bvh_round_trip(tmp_path, data_root):
    """Known q (the shipped subject01 walk): written as a BVH of gait2392's bodies (cm, YXZ
    rotation order), read back, units found from the segments, IK recovers every rotational
    coordinate within 1 deg. Not noiseless: BVH offsets are constant, so the knee's translations
    (functions of its angle) put the tibia's BVH joint up to ~4 mm off; the noiseless BVH round
    trip (arm26, 0.01 deg) is in test_ik_honesty.py."""
    m = torchmsk.load_model(data_root / "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim")
    q = torchmsk.motion_coordinates(torchmsk.read_motion(data_root / S01 / "subject01_walk1_ik.mot"), m)[::15]
    bvh, bvh_map = model_to_bvh(m, q, 0.25, order="YXZ", unit=0.01)
    write_bvh(tmp_path / "walk.bvh", bvh)
    res = run_bvh_ik(m, read_bvh(tmp_path / "walk.bvh"), bvh_map)
    rot = [m.coordinate_index[n] for n in _rotational(m)]
    assert np.rad2deg(float((res.q - q)[:, rot].abs().max())) < 1.0


def test_bvh_map_coordinate_tasks_set_what_no_marker_sees(tmp_path, data_root):
    """A map whose toes entries are removed leaves the mtp angles unobserved: the map's
    coordinate task (10 deg, in degrees in the file) then sets them exactly, the observed
    coordinates are still recovered (round trip, within 1 deg), and a task naming no
    coordinate of the model is an error naming it."""
    from torchmsk.io.bvh import read_bvh_map
    m = torchmsk.load_model(data_root / "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim")
    q = torchmsk.motion_coordinates(torchmsk.read_motion(data_root / S01 / "subject01_walk1_ik.mot"), m)[::30]
    bvh, bvh_map = model_to_bvh(m, q, 0.5, order="YXZ", unit=0.01)
    bvh_map.entries = [e for e in bvh_map.entries if not e.body.startswith("toes")]
    bvh_map.segments = [s for s in bvh_map.segments if not any(j.startswith("toes") for j in s)]
    (tmp_path / "map.yaml").write_text("markers:\n  pelvis: {body: pelvis}\ncoordinates:\n"
                                       "  mtp_angle_r: {value: 10, weight: 1.0e-3}\n"
                                       "  mtp_angle_l: {value: -5, weight: 1.0e-3}\n")
    parsed = read_bvh_map(tmp_path / "map.yaml")
    assert parsed.coordinates == {"mtp_angle_r": (10.0, 1e-3), "mtp_angle_l": (-5.0, 1e-3)}
    bvh_map.coordinates = parsed.coordinates
    res = run_bvh_ik(m, bvh, bvh_map)
    mtp_r, mtp_l = m.coordinate_index["mtp_angle_r"], m.coordinate_index["mtp_angle_l"]
    assert np.allclose(np.rad2deg(res.q[:, mtp_r].numpy()), 10.0, atol=1e-3)
    assert np.allclose(np.rad2deg(res.q[:, mtp_l].numpy()), -5.0, atol=1e-3)
    rot = [m.coordinate_index[n] for n in _rotational(m) if not n.startswith("mtp")]
    assert np.rad2deg(float((res.q - q)[:, rot].abs().max())) < 1.0
    bvh_map.coordinates = {"mtp_angle_x": (0.0, 1.0)}
    with pytest.raises(ModelError, match="mtp_angle_x"):
        run_bvh_ik(m, bvh, bvh_map)


def test_scale_to_bvh_recovers_known_segment_lengths(tmp_path, data_root):
    """A BVH written from a scaled gait2392 (femur 0.9, tibia 1.1, pelvis 1.05): scale_to_bvh of
    the generic model finds those factors from the joint centres, and IK on the scaled model
    recovers the coordinates within 1 deg."""
    from torchmsk.optim.ik import scale_to_bvh
    m = torchmsk.load_model(data_root / "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim")
    truth = {"femur_r": 0.9, "femur_l": 0.9, "tibia_r": 1.1, "tibia_l": 1.1, "pelvis": 1.05}
    subject = scale_model(m, {b: (f, f, f) for b, f in truth.items()})
    q = torchmsk.motion_coordinates(torchmsk.read_motion(data_root / S01 / "subject01_walk1_ik.mot"), m)[::15]
    bvh, bvh_map = model_to_bvh(subject, q, 0.25, order="YXZ", unit=0.01)
    write_bvh(tmp_path / "walk.bvh", bvh)
    bvh_map.scale = {"femur_r": ("femur_r", "tibia_r"), "femur_l": ("femur_l", "tibia_l"),
                     "tibia_r": ("tibia_r", "talus_r"), "tibia_l": ("tibia_l", "talus_l"),
                     "pelvis": ("femur_r", "femur_l")}
    bvh = read_bvh(tmp_path / "walk.bvh")
    # the map's model points are the subject's: put them back on the generic bodies
    generic_map = bvh_map.scaled({b: (1 / f,) * 3 for b, f in truth.items()})
    scaled, scaled_map, factors = scale_to_bvh(m, bvh, generic_map)
    for b, f in truth.items():
        assert factors[b] == pytest.approx((f, f, f), rel=1e-6), b
    assert scaled_map.units == pytest.approx(0.01)
    res = run_bvh_ik(scaled, bvh, scaled_map)
    rot = [m.coordinate_index[n] for n in _rotational(m)]
    assert np.rad2deg(float((res.q - q)[:, rot].abs().max())) < 1.0
    with pytest.raises(ModelError, match="lacks"):
        generic_map.scale = {"no_such_body": ("femur_r", "tibia_r")}
        scale_to_bvh(m, bvh, generic_map)


def test_cli_markers_and_bvh(tmp_path, data_root, s01, s01_ik):
    """The CLI: `torchmsk ik --setup` over 0.5-0.7 s gives the library's numbers (the s01 run);
    `--bvh --map` writes a .mot that read_motion maps onto the model."""
    from torchmsk.cli import ik as cli
    out = tmp_path / "walk.mot"
    ns = dict(model=str(data_root / S01 / "OutputReference/subject01_simbody.osim"), skip=[],
              markers=None, bvh=None, setup=str(data_root / S01 / "subject01_Setup_IK.xml"),
              map=None, out=str(out), time_range="0.5,0.7", units=None, up=None, bounds=None,
              smoothness=0.0, iterations=40, errors=str(tmp_path / "err.sto"), device=None,
              scale_set=None, marker_set=None, undetermined="skip", max_gap=10, status=None)
    assert cli.run(argparse.Namespace(**ns)) == 0
    rows = (tmp_path / "walk.status.tsv").read_text().splitlines()
    assert rows[0].split("\t") == ["time", "status", "markers_seen", "marker_error_RMS",
                                    "marker_error_max"]
    assert len(rows) == 1 + 13 and all(r.split("\t")[1:3] == ["solved", "31"] for r in rows[1:])
    q = torchmsk.motion_coordinates(torchmsk.read_motion(out), s01)
    setup = read_ik_setup(data_root / S01 / "subject01_Setup_IK.xml")
    lib = run_ik(s01, read_trc(setup.marker_file), setup.marker_weights, setup.coordinate_tasks,
                 time_range=(0.5, 0.7))
    assert torch.allclose(q, lib.q, atol=1e-6)                     # the .mot keeps 1e-8 rad
    # and the same frames of the whole trial's solve, to within the convergence tolerance
    assert float((q - s01_ik.q[:len(q)]).abs().max()) < np.deg2rad(0.05)
    m = torchmsk.load_model(data_root / "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim")
    bvh = read_bvh(data_root / "cmu-mocap/cmu_10_01_soccer_kick_poserskel.bvh")
    bvh.motion = bvh.motion[400:430:10]
    write_bvh(tmp_path / "k.bvh", bvh)
    ns.update(model=m.spec.file, setup=None, bvh=str(tmp_path / "k.bvh"),
              map="cmu_poser_to_gait2392", out=str(tmp_path / "k.mot"), time_range=None,
              errors=None)
    assert cli.run(argparse.Namespace(**ns)) == 0
    assert torchmsk.motion_coordinates(torchmsk.read_motion(tmp_path / "k.mot"), m).shape == (3, m.n_q)


def test_kick_foot_speed_matches_the_bvh(data_root):
    """The BVH's own kinematics: on CMU 11_01 (kick, frames 300-450 at 120 Hz), the peak speed of
    gait2392's right toes after IK is the BVH's rFoot End Site peak speed within 10%, at the same
    time within 2 frames; the kicking hip flexes 50-100 deg."""
    from torchmsk.io.bvh import bvh_points, read_bvh_map
    m = torchmsk.load_model(data_root / "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim")
    bvh = read_bvh(data_root / "cmu-mocap/cmu_11_01_soccer_kick_poserskel.bvh")
    bvh.motion = bvh.motion[300:450]
    res = run_bvh_ik(m, bvh, read_bvh_map("cmu_poser_to_gait2392"))
    dt = bvh.frame_time
    toe_bvh = bvh_points(bvh, [("rFoot/End", None)])[:, 0] * 0.01          # cm -> m
    v_bvh = np.linalg.norm(np.gradient(toe_bvh, dt, axis=0), axis=-1)
    p = m.body_poses(res.q)[1][:, m.body_index["toes_r"]].detach().numpy()
    v = np.linalg.norm(np.gradient(p, dt, axis=0), axis=-1)
    assert v.max() == pytest.approx(v_bvh.max(), rel=0.1)
    assert abs(int(v.argmax()) - int(v_bvh.argmax())) <= 2
    hip = np.rad2deg(res.q[:, m.coordinate_index["hip_flexion_r"]].numpy())
    assert 50 < hip.max() < 100


def test_scaling_from_a_static_trial(data_root):
    """OpenSim's ScaleTool (ModelScaler: measurements on subject01_static.trc 1-2 s, then the
    setup's manual scales; mass distribution preserved at 72.6 kg): the same scale factors per body
    (1e-5, OpenSim writes 6 digits) and body masses (1e-4 relative)."""
    from torchmsk.io.ik_setup import read_measurements
    from torchmsk.optim.scale import measurement_scale_factors, replace_markers, scale_spec
    pipe = data_root / S01
    ref = json.load(open(REF / "gait2392_subject01_scale.json"))
    gen = torchmsk.load_model(data_root / "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim")
    markers = read_marker_set(pipe / "gait2392_Scale_MarkerSet.xml", gen.body_names)
    model = torchmsk.Model(replace_markers(gen.spec, markers, keep_others=False))
    setup = pipe / "subject01_Setup_Scale.xml"
    factors = measurement_scale_factors(model, read_trc(pipe / "subject01_static.trc"),
                                        read_measurements(setup), time_range=(1.0, 2.0))
    factors.update(read_scale_set(setup))              # scaling_order: measurements manualScale
    for body in gen.spec.bodies:
        np.testing.assert_allclose(factors.get(body.name, (1, 1, 1)), ref["scales"][body.name],
                                   atol=1e-5, err_msg=body.name)
    spec = scale_spec(gen.spec, factors, preserve_mass_distribution=True, mass=ref["mass"])
    for body in spec.bodies:
        assert body.mass == pytest.approx(ref["masses"][body.name], rel=1e-4), body.name


def test_smoothness_against_scipy(s01):
    """A second solver: with the temporal smoothness term, the batched block-Jacobi LM reaches
    the minimiser of the joint objective over all frames that scipy's least_squares finds."""
    from scipy.optimize import least_squares
    q, x = _synthetic(s01, n=4, seed=3)
    g = torch.Generator().manual_seed(4)
    x = x + 0.01 * torch.randn(x.shape, generator=g, dtype=x.dtype)     # noisy markers
    lam = 0.05
    free = [i for i in range(s01.n_q) if "mtp" not in s01.coordinate_names[i]]
    res = solve_ik(s01, x, s01.marker_body, s01.marker_local, smoothness=lam, max_iterations=200,
                   tolerance=1e-14)
    M = len(s01.marker_names)

    def residuals(z):
        qq = s01.default_pose().expand(4, -1).clone()
        qq[:, free] = torch.as_tensor(z.reshape(4, len(free)))
        e = (s01.markers(qq) - x).detach().numpy() / math.sqrt(M)
        d = np.diff(qq.numpy(), axis=0) * math.sqrt(lam)
        return np.concatenate([e.ravel(), d.ravel()])

    z0 = res.q[:, free].numpy().ravel() + 0.01
    ref = least_squares(residuals, z0, xtol=1e-14, ftol=1e-14, gtol=1e-14)
    np.testing.assert_allclose(res.q[:, free].numpy().ravel(), ref.x, atol=2e-5)
