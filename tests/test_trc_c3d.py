"""Marker files (.trc, .c3d), units and axes, and OpenSim IK setup files.

Independent sources: hand-written files with known numbers (analytic), the shipped OpenSim files'
own text (their header counts and the weights written in the setups), round trips through ezc3d
(a C3D library of its own), and constructed axis changes whose truth is known.
"""
from __future__ import annotations

import builtins

import numpy as np
import pytest

from torchmsk.errors import ConfigError, ModelError, MotionError
from torchmsk.io.ik_setup import (read_ik_setup, read_ik_tasks, read_marker_set, read_measurements,
                                  read_scale_set)
from torchmsk.io.trc import MarkerData, detect_up_axis, read_markers, read_trc, to_y_up, write_trc

TRC = ("PathFileType\t4\t(X/Y/Z)\tx.trc\n"
       "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames\n"
       "100.0\t\t100.0\t\t3\t\t2\t\t{units}\t100.0\t1\t3\n"
       "Frame#\tTime\tA\t\t\tB\t\t\n"
       "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n"
       "\n"
       "1\t0.00\t1.0\t2.0\t3.0\t4.0\t5.0\t6.0\n"
       "2\t0.01\t1.5\t2.5\t3.5\t\t\t\n"
       "3\t0.02\t2.0\t3.0\t4.0\t7.0\t8.0\t9.0\t\n")


def test_trc_hand_written_doubled_tabs_and_missing(tmp_path):
    """Analytic: a file with doubled header tabs (as Rajagopal's), a blank line, a missing marker
    (empty fields) and a trailing tab reads as the numbers written, in metres."""
    p = tmp_path / "x.trc"
    p.write_text(TRC.format(units="mm"))
    d = read_trc(p)
    assert d.names == ["A", "B"] and d.xyz.shape == (3, 2, 3) and d.rate == 100.0
    np.testing.assert_allclose(d.xyz[0], [[0.001, 0.002, 0.003], [0.004, 0.005, 0.006]])
    assert np.isnan(d.xyz[1, 1]).all() and np.isfinite(d.xyz[1, 0]).all()
    np.testing.assert_allclose(d.time, [0.0, 0.01, 0.02])


def test_trc_units(tmp_path):
    """Analytic: cm scale by 0.01; unknown units fail naming them; an override wins."""
    p = tmp_path / "x.trc"
    p.write_text(TRC.format(units="cm"))
    assert read_trc(p).xyz[0, 0, 0] == pytest.approx(0.01)
    p.write_text(TRC.format(units="furlong"))
    with pytest.raises(MotionError, match="furlong"):
        read_trc(p)
    assert read_trc(p, units="m").xyz[0, 0, 0] == pytest.approx(1.0)


def test_trc_round_trip(tmp_path):
    """Round trip: write_trc then read_trc gives the numbers back (NaN where missing)."""
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(4, 3, 3))
    xyz[2, 1] = np.nan
    d = MarkerData(np.arange(4) / 60.0, ["a", "b", "c"], xyz, 60.0)
    write_trc(tmp_path / "r.trc", d)
    e = read_trc(tmp_path / "r.trc")
    np.testing.assert_allclose(e.xyz, xyz, atol=1e-6)
    assert e.names == d.names and e.rate == 60.0


def test_shipped_trc_files(data_root):
    """The shipped files: frame and marker counts as their headers say (Rajagopal's doubled-tab
    header included); OpenSim's lab frame is Y up, which the detector finds."""
    pipe = data_root / "opensim-models/Pipelines"
    d = read_trc(pipe / "Rajagopal/ExpData/motion_capture_walk.trc")
    assert d.xyz.shape == (238, 41, 3) and d.units == "mm"
    s = read_trc(pipe / "Gait2392_Simbody/subject01_walk1.trc")
    assert s.xyz.shape == (151, 41, 3) and s.rate == 60.0
    assert detect_up_axis(s.xyz) == "y"
    # first value of the first marker as written in the file (line 7), in mm
    first = (pipe / "Gait2392_Simbody/subject01_walk1.trc").read_text().splitlines()[6].split()
    assert s.xyz[0, 0, 0] == pytest.approx(float(first[2]) / 1000)


@pytest.mark.parametrize("up", ["z", "-z", "x", "-y"])
def test_axes_detection_and_rotation(data_root, up):
    """Constructed: Y-up lab data rotated into a frame whose vertical is ``up`` is detected as
    such, and to_y_up brings it back exactly (a proper rotation, right-handed)."""
    y_up = read_trc(data_root / "opensim-models/Pipelines/Gait2392_Simbody/subject01_walk1.trc").xyz
    B = to_y_up(np.eye(3), up)                     # rows: images of the file's axes
    assert np.linalg.det(B) == pytest.approx(1.0)
    other = y_up @ np.linalg.inv(B)
    assert detect_up_axis(other) == up
    np.testing.assert_allclose(to_y_up(other, up), y_up, atol=1e-12)


def test_c3d_round_trip(tmp_path):
    """ezc3d: markers written Z up in mm read back Y up in metres; lost markers come back NaN."""
    pytest.importorskip("ezc3d")
    from torchmsk.io.c3d import read_c3d, write_c3d
    rng = np.random.default_rng(2)
    xyz = rng.normal(size=(6, 3, 3))
    xyz[3, 2] = np.nan
    d = MarkerData(np.arange(6) / 100.0, ["a", "b", "c"], xyz, 100.0)
    write_c3d(tmp_path / "x.c3d", d, units="mm", up="z")
    e = read_c3d(tmp_path / "x.c3d", up="z")
    assert e.names == ["a", "b", "c"] and e.rate == 100.0
    np.testing.assert_allclose(e.xyz, xyz, atol=1e-6)


def test_read_markers_by_extension(tmp_path):
    """read_markers: a .trc as read_trc reads it (Y up by default, detected with up='auto', an
    axis as given), a .c3d through read_c3d (detected by default), anything else refused."""
    pytest.importorskip("ezc3d")
    from torchmsk.io.c3d import write_c3d
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(5, 2, 3))
    xyz[..., 2] += 5.0                                      # vertical: file Z, clearly
    d = MarkerData(np.arange(5) / 100.0, ["a", "b"], xyz, 100.0)
    write_trc(tmp_path / "x.trc", d)
    np.testing.assert_array_equal(read_markers(tmp_path / "x.trc").xyz, read_trc(tmp_path / "x.trc").xyz)
    for up in ("auto", "z"):
        np.testing.assert_array_equal(read_markers(tmp_path / "x.trc", up=up).xyz,
                                      read_trc(tmp_path / "x.trc", up=None if up == "auto" else up).xyz)
    write_c3d(tmp_path / "x.c3d", d, units="m", up="y")
    np.testing.assert_allclose(read_markers(tmp_path / "x.c3d", up="y").xyz, xyz, atol=1e-6)
    with pytest.raises(MotionError, match=r"x\.mot: expected a \.trc or \.c3d"):
        read_markers(tmp_path / "x.mot")


def test_c3d_without_ezc3d(monkeypatch, tmp_path):
    """Without the optional package the error names it and the extra to install."""
    from torchmsk.io import c3d
    real = builtins.__import__

    def fake(name, *a, **k):
        if name == "ezc3d":
            raise ImportError("no ezc3d")
        return real(name, *a, **k)
    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(ConfigError, match="ezc3d.*mocap"):
        c3d.read_c3d(tmp_path / "x.c3d")


def test_ik_setups(data_root):
    """The weights and values the setup files write (subject01: ASIS 10, Top.Head 0.1, subtalar
    and mtp held at their defaults with 1000; Rajagopal: the apply=false tasks left out; Hamner's
    setup, whose comments are malformed, and its stand-alone task file)."""
    pipe = data_root / "opensim-models/Pipelines"
    s = read_ik_setup(pipe / "Gait2392_Simbody/subject01_Setup_IK.xml")
    assert s.marker_weights["R.ASIS"] == 10 and s.marker_weights["Top.Head"] == 0.1
    assert len(s.marker_weights) == 31 and s.time_range == (0.5, 2.5)
    assert [(t.name, t.weight, t.value_type) for t in s.coordinate_tasks][0] == \
        ("subtalar_angle_r", 1000.0, "default_value")
    assert s.marker_file.endswith("subject01_walk1.trc") and s.constraint_weight == 20
    r = read_ik_setup(pipe / "Rajagopal/IK/ik_setup_walk.xml")
    assert "R.Biceps" in r.ignored_markers and "R.Biceps" not in r.marker_weights
    assert r.marker_weights["R.ASIS"] == 50 and r.constraint_weight == np.inf
    h = read_ik_setup(pipe / "Hamner/Setup_IK.xml")
    assert h.marker_weights["V.Sacral"] == 50 and "L.Bicep" in h.ignored_markers
    assert read_ik_tasks(pipe / "Hamner/Tasks_IK.xml").marker_weights == h.marker_weights


def test_old_format_setup_and_task_file(tmp_path):
    """Analytic: a pre-2.3 <IKTool>/<IKTrialSet> setup and an <IKTaskSet file=...> reference."""
    (tmp_path / "tasks.xml").write_text(
        "<OpenSimDocument><IKTaskSet><objects>"
        "<IKMarkerTask name='M1'><apply>true</apply><weight>3</weight></IKMarkerTask>"
        "<IKCoordinateTask name='c'><apply>true</apply><weight>2</weight>"
        "<from_file>true</from_file></IKCoordinateTask></objects></IKTaskSet></OpenSimDocument>")
    (tmp_path / "old.xml").write_text(
        "<OpenSimDocument Version='20201'><IKTool name='old'><model_file>m.osim</model_file>"
        "<IKTaskSet file='tasks.xml'/><IKTrialSet><objects><IKTrial name='t'>"
        "<marker_file>w.trc</marker_file><time_range>0 1</time_range></IKTrial></objects>"
        "</IKTrialSet></IKTool></OpenSimDocument>")
    s = read_ik_setup(tmp_path / "old.xml")
    assert s.marker_weights == {"M1": 3.0} and s.time_range == (0.0, 1.0)
    assert s.coordinate_tasks[0].value_type == "from_file"
    assert s.marker_file == str((tmp_path / "w.trc").resolve())


def test_scale_files(data_root):
    """Rajagopal's applied scale set (pelvis 1.2446 1.0017 1.1974 as written) and placed marker
    set (41 markers on bodies); gait2392's measurement set (pelvis from R.ASIS-L.ASIS)."""
    pipe = data_root / "opensim-models/Pipelines"
    f = read_scale_set(pipe / "Rajagopal/Scale/scaleSet_applied_walk.xml")
    assert f["pelvis"] == pytest.approx((1.2446319356391389, 1.0016674577239326, 1.1973582015456916))
    bodies = ["ground", "pelvis", "torso", "femur_r", "femur_l", "tibia_r", "tibia_l", "calcn_r",
              "calcn_l", "toes_r", "toes_l", "humerus_r", "humerus_l", "radius_r", "radius_l",
              "ulna_r", "ulna_l", "hand_r", "hand_l", "talus_r", "talus_l", "patella_r", "patella_l"]
    ms = read_marker_set(pipe / "Rajagopal/Scale/subject_scaled_walk_markerset.xml", bodies)
    assert len(ms) == 41 and ms[0].name == "R.Shoulder" and ms[0].body == "torso"
    with pytest.raises(ModelError, match="R.Shoulder"):
        read_marker_set(pipe / "Rajagopal/Scale/subject_scaled_walk_markerset.xml", ["pelvis"])
    meas = {m.name: m for m in read_measurements(pipe / "Gait2392_Simbody/subject01_Setup_Scale.xml")}
    assert meas["pelvis"].pairs == [("R.ASIS", "L.ASIS")] and "pelvis" in meas["pelvis"].bodies


def test_a_marker_record_becomes_a_marker_spec():
    """io's MarkerRecord goes onto the model's frame of its body (identity rotation, zero origin);
    a MarkerSpec passes unchanged; anything else is a ModelError naming its type."""
    from torchmsk.io.ik_setup import MarkerRecord
    from torchmsk.optim.scale import marker_spec
    s = marker_spec(MarkerRecord("RASI", "pelvis", (0.01, 0.02, 0.13), True))
    assert (s.name, s.frame.body, s.location, s.fixed) == ("RASI", "pelvis", (0.01, 0.02, 0.13), True)
    assert np.array_equal(s.frame.R, np.eye(3)) and np.array_equal(s.frame.p, np.zeros(3))
    assert marker_spec(s) is s
    with pytest.raises(ModelError, match="tuple"):
        marker_spec(("RASI", "pelvis"))
