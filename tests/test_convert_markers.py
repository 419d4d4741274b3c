"""``torchmsk convert`` from the lab's files (issue #17): a motion given as captured markers
(``motion.markers`` / ``motion.ik_setup``), optionally scaled first (``motion.scale_setup``), goes
through IK inside the run.

- config: exactly one motion source, scaling only for a marker motion and not beside
  ``model.scaleset``/``model.markerset`` — ConfigErrors naming the keys, nothing computed;
- inputs checked before any work, naming the key, file and element: missing files (all at once),
  a file that is not an IK setup, IK marker tasks the trial lacks (before the model loads), or
  the model lacks (before IK), a window outside the trial, an IK setup naming no marker file;
- a .c3d of the trial gives the .trc's coordinates; frames with no marker seen: a short gap
  interpolated (its neighbours as without it), a long one refused naming its frames;
- the Rajagopal walk from its markers through the installed ``torchmsk`` (a 0.2 s window, two
  Adam steps): ``ik.mot`` holds the coordinates ``torchmsk ik`` writes for the same model, setup
  and frames (equal), its marker error is at OpenSim 4.6's IK level on the same frames (OpenSim's
  own IK of the trial, tests/data/ik), and report.json's arm and lumbar actuators carry the forces
  ``forces.sto`` holds;
- gait2392 from subject01's markers with its scale setup: ``model_scaled.osim`` is the file
  ``torchmsk scale`` writes for the same setup and generic model (equal bytes), ``ik.mot`` the
  coordinates ``torchmsk ik`` gives on it (equal), the subject's mass the setup's.
"""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from torchmsk.cli.main import main
from torchmsk.errors import ConfigError, ModelError, MotionError
from torchmsk.pipeline.config import parse_config

TORCHMSK = Path(sys.executable).with_name("torchmsk")
IK_REFERENCE = Path(__file__).parent / "data" / "ik" / "rajagopal_walk_ik_osim46.csv"
S01 = "opensim-models/Pipelines/Gait2392_Simbody"
RAJ = "opensim-models/Pipelines/Rajagopal"
GENERIC_GAIT = "opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim"
MARKERS = {"file": None, "markers": f"{S01}/subject01_walk1.trc", "ik_setup": f"{S01}/subject01_Setup_IK.xml"}
# a short window and two Adam steps: the runs check the wiring and the inputs, not feasibility
TINY = ["optim.lm_steps=0", "optim.adam_steps=2", "optim.progress=false", "threads=1", "render=none"]


# ---- the config ------------------------------------------------------------------------------------
@pytest.mark.parametrize("cfg, message", [
    ({"motion": {"markers": "walk.trc"}},
     r"motion.file=.*subject01_walk1_ik.mot.*motion.markers=\"walk.trc\": give exactly one motion source"),
    ({"motion": {"file": None, "bvh": "kick.bvh", "map": "cmu_poser_to_gait2392", "ik_setup": "ik.xml"}},
     r"motion.bvh=\"kick.bvh\", motion.ik_setup=\"ik.xml\": give exactly one motion source"),
    ({"motion": {"file": None}}, r"motion.file=null, motion.bvh=null: give exactly one motion source"),
    ({"motion": {"scale_setup": "scale.xml"}},
     r"motion.scale_setup=\"scale.xml\": scaling needs a marker motion \(motion.markers / motion.ik_setup\)"),
    ({"motion": {**MARKERS, "scale_setup": "scale.xml"}, "model": {"markerset": "lab.xml"}},
     r"model.markerset with motion.scale_setup=\"scale.xml\""),
    ({"motion": {**MARKERS, "start": 2.0, "end": 1.0}}, r"motion.start=2, motion.end=1: start must be before end"),
])
def test_motion_sources_are_one(cfg, message):
    with pytest.raises(ConfigError, match=message):
        parse_config(cfg)


def test_marker_keys_leave_the_hash_of_other_runs_alone():
    """The new keys at their defaults (null) change no existing run's config hash (resuming)."""
    from torchmsk.pipeline.config import config_changes
    assert config_changes(parse_config({})) == {}
    changes = config_changes(parse_config({"motion": MARKERS, "model": {"markerset": "lab.xml"}}))
    assert changes == {"motion.file": None, "motion.markers": MARKERS["markers"],
                       "motion.ik_setup": MARKERS["ik_setup"], "model.markerset": "lab.xml"}


# ---- inputs, before any work -------------------------------------------------------------------------
@pytest.fixture
def data_env(data_root, monkeypatch):
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    return data_root


def _nothing_computed(out: Path) -> bool:
    return not any((out / f).exists() for f in ("motion_captured.mot", "ik.mot", "model_scaled.osim",
                                                "checkpoint.pt", "report.json"))


def test_missing_files_are_named_through_the_command_line(data_env, tmp_path, capsys):
    """Every missing input at once, each with its key; exit status 1 and nothing written."""
    out = tmp_path / "run"
    rc = main(["convert", f"hydra.run.dir={out}", *TINY, "motion.file=null", "motion.markers=/nowhere/walk.trc",
               "motion.ik_setup=/nowhere/ik_setup.xml", "model.markerset=/nowhere/lab_markers.xml"])
    err = capsys.readouterr().err
    assert rc == 1
    for key in ("motion.markers='/nowhere/walk.trc'", "motion.ik_setup='/nowhere/ik_setup.xml'",
                "model.markerset='/nowhere/lab_markers.xml'"):
        assert key in err, err
    assert _nothing_computed(out)
    rc = main(["convert", f"hydra.run.dir={out}", *TINY, f"motion.markers={S01}/subject01_walk1.trc"])
    assert rc == 1 and "give exactly one motion source" in capsys.readouterr().err
    assert _nothing_computed(out)


def _ik_setup_with(tmp_path: Path, data_root: Path, *markers: str) -> Path:
    """subject01's IK setup in another folder (its relative marker file then names nothing) with
    extra marker tasks."""
    text = (data_root / S01 / "subject01_Setup_IK.xml").read_text()
    tasks = "".join(f"<IKMarkerTask name=\"{m}\"><apply>true</apply><weight>1</weight></IKMarkerTask>"
                    for m in markers)
    path = tmp_path / "setup" / "ik_setup.xml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(text.replace("<IKMarkerTask ", tasks + "<IKMarkerTask ", 1))
    return path


@pytest.fixture
def no_work(monkeypatch):
    """Loading a model or solving IK fails the test: the error must come before."""
    import torchmsk.optim.ik
    import torchmsk.pipeline.problem as problem

    def fail(*args, **kwargs):
        raise AssertionError("work started before the input was checked")
    monkeypatch.setattr(problem, "load_model", fail)
    monkeypatch.setattr(torchmsk.optim.ik, "run_ik", fail)
    return monkeypatch


def test_ik_setup_markers_the_trial_lacks(data_env, tmp_path, no_work):
    from torchmsk.pipeline.problem import load_problem
    setup = _ik_setup_with(tmp_path, data_env, "R.Nowhere")
    cfg = {"motion": {**MARKERS, "ik_setup": str(setup)}}
    with pytest.raises(MotionError, match=r"ik_setup.xml: IK marker tasks \['R.Nowhere'\] name markers that "
                                          r".*subject01_walk1.trc does not have"):
        load_problem(cfg)
    with pytest.raises(ConfigError, match=r"its <marker_file> names .*setup/subject01_walk1.trc, which does "
                                          r"not exist; give motion.markers"):
        load_problem({"motion": {"file": None, "ik_setup": str(setup)}})
    with pytest.raises(ConfigError, match=r"not an OpenSim IK setup"):
        load_problem({"motion": {**MARKERS, "ik_setup": f"{S01}/subject01_Setup_Scale.xml"}})
    with pytest.raises(ConfigError, match=r"motion.markers=.*subject01_walk1_ik.mot.*expected a .trc or .c3d"):
        load_problem({"motion": {**MARKERS, "markers": f"{S01}/subject01_walk1_ik.mot"}})
    with pytest.raises(MotionError, match=r"subject01_walk1.trc: no frames in \[50, 60\]"):
        load_problem({"motion": {**MARKERS, "start": 50.0, "end": 60.0}})


def test_ik_setup_markers_the_model_lacks(data_env, tmp_path, monkeypatch):
    """A marker the trial has (a copy of the trial with one more) but the model lacks: a
    ModelError naming the setup, the marker and the model, before IK."""
    import torchmsk.optim.ik
    from torchmsk.io.trc import MarkerData, read_trc, write_trc
    from torchmsk.pipeline.problem import load_problem
    data = read_trc(data_env / MARKERS["markers"])
    extra = MarkerData(data.time, data.names + ["R.Extra"], np.concatenate([data.xyz, data.xyz[:, :1]], 1),
                       data.rate)
    trc = tmp_path / "walk_extra.trc"
    write_trc(trc, extra)
    setup = _ik_setup_with(tmp_path, data_env, "R.Extra")

    def fail(*args, **kwargs):
        raise AssertionError("IK started before the model's markers were checked")
    monkeypatch.setattr(torchmsk.optim.ik, "run_ik", fail)
    with pytest.raises(ModelError, match=r"ik_setup.xml: IK tasks name markers \['R.Extra'\] that model "
                                         r".*subject01_simbody.osim\) does not have"):
        load_problem({"motion": {**MARKERS, "markers": str(trc), "ik_setup": str(setup)}})


# ---- through the installed entry point -----------------------------------------------------------------
def _torchmsk(data_root: Path, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    if not TORCHMSK.is_file():
        pytest.fail(f"the torchmsk entry point is not installed beside {sys.executable}")
    env = dict(os.environ, OMP_NUM_THREADS="1", TORCHMSK_DATA=str(data_root))
    r = subprocess.run([str(TORCHMSK), *args], capture_output=True, text=True, timeout=timeout, env=env)
    assert r.returncode == 0, f"torchmsk {' '.join(args)}:\n{r.stdout}\n{r.stderr}"
    return r


def _mot(path: Path) -> tuple[np.ndarray, list[str], np.ndarray]:
    from torchmsk.io.motion import read_motion
    m = read_motion(path)
    return m.time, list(m.labels), m.values


def _assert_same_motion(a: Path, b: Path) -> None:
    ta, la, qa = _mot(a)
    tb, lb, qb = _mot(b)
    assert la == lb
    np.testing.assert_array_equal(ta, tb)
    np.testing.assert_array_equal(qa, qb)


def _osim46_marker_rms(times: np.ndarray) -> float:
    """OpenSim 4.6's IK marker error RMS of the Rajagopal walk, mean over the frames at ``times``."""
    with open(IK_REFERENCE) as f:
        rows = list(csv.reader(f))
    t = np.array([float(r[0]) for r in rows[1:]])
    rms = np.array([float(r[rows[0].index("marker_error_RMS")]) for r in rows[1:]])
    idx = np.abs(t[:, None] - times[None]).argmin(0)
    assert np.abs(t[idx] - times).max() < 1e-6
    return float(rms[idx].mean())


def test_rajagopal_walk_from_markers(data_root, tmp_path):
    run = tmp_path / "run"
    _torchmsk(data_root, "convert", "model=rajagopal2016_walk", "motion=rajagopal_walk", "motion.start=1.0",
              "motion.end=1.2", *TINY, f"hydra.run.dir={run}")
    report = json.loads((run / "report.json").read_text())
    ik = report["ik"]
    # IK solves one period of the 6 Hz low-pass cutoff on either side of the window (frames at 100 Hz)
    assert ik["time_range"] == pytest.approx([0.83, 1.37], abs=1e-9)
    assert ik["frames"] == 55 and ik["status"]["solved"] == 55 and report["frames"] == 21
    assert ik["setup"].endswith("ik_setup_walk.xml") and ik["motion_file"] == str(run / "ik.mot")

    # the same coordinates as torchmsk ik on the same model, setup and frames
    alone = tmp_path / "ik_alone.mot"
    raj = data_root / RAJ            # (torchmsk ik reads its --scale-set / --marker-set as paths)
    _torchmsk(data_root, "ik", "--model", "opensim-models/Models/Rajagopal/Rajagopal2016.osim",
              "--scale-set", str(raj / "Scale/scaleSet_applied_walk.xml"),
              "--marker-set", str(raj / "Scale/subject_scaled_walk_markerset.xml"),
              "--setup", str(raj / "IK/ik_setup_walk.xml"),
              "--time-range", ",".join(f"{t:.6f}" for t in ik["time_range"]), "--out", str(alone))
    _assert_same_motion(run / "ik.mot", alone)

    # its marker error at OpenSim 4.6's level on the same frames (test_ik's tolerance)
    times = _mot(run / "ik.mot")[0]
    osim = _osim46_marker_rms(times)
    print(f"rajagopal walk IK in convert: marker RMS {1e3 * ik['marker_error_rms']:.2f} mm, OpenSim 4.6 "
          f"{1e3 * osim:.2f} mm")
    assert ik["marker_error_rms"] <= 1.1 * osim

    # the arm and lumbar actuators, with the forces forces.sto holds
    from torchmsk.io.storage import read_storage
    forces = read_storage(run / "forces.sto")
    acts = {a["name"]: a for a in report["actuators"]}
    for name in ("lumbar_ext", "lumbar_bend", "lumbar_rot", "shoulder_flex_r", "shoulder_add_l", "elbow_flex_r",
                 "pro_sup_l"):
        f = forces.data[:, forces.labels.index(name)]
        assert acts[name]["force_rms"] == pytest.approx(float(np.sqrt(np.mean(f ** 2))), rel=1e-5, abs=1e-6)
        assert acts[name]["force_max_abs"] == pytest.approx(float(np.abs(f).max()), rel=1e-5, abs=1e-6)
    assert acts["lumbar_ext"]["force_rms"] > 1.0          # the trunk is held up by its actuators
    assert json.loads((run / "run.json").read_text())["model"] == str(run / "model_scaled.osim")


def test_gait2392_from_markers_with_scale_setup(data_root, tmp_path):
    """subject01: the generic gait2392 scaled by subject01_Setup_Scale.xml inside the run, then IK
    with subject01_Setup_IK.xml (its own marker file)."""
    run = tmp_path / "run"
    _torchmsk(data_root, "convert", "model=gait2392", "motion.file=null", f"motion.ik_setup={S01}/subject01_Setup_IK.xml",
              f"motion.scale_setup={S01}/subject01_Setup_Scale.xml", "motion.start=1.0", "motion.end=1.2", *TINY,
              f"hydra.run.dir={run}")
    report = json.loads((run / "report.json").read_text())
    scaled = tmp_path / "subject01.osim"
    _torchmsk(data_root, "scale", "--setup", f"{S01}/subject01_Setup_Scale.xml", "--model", GENERIC_GAIT,
              "--out", str(scaled))
    assert (run / "model_scaled.osim").read_bytes() == scaled.read_bytes()
    assert report["model"] == str(run / "model_scaled.osim")
    assert report["scale"]["mass"] == pytest.approx(72.6)       # the setup's <mass>
    alone = tmp_path / "ik_alone.mot"
    _torchmsk(data_root, "ik", "--model", str(scaled), "--setup", f"{S01}/subject01_Setup_IK.xml", "--time-range",
              ",".join(f"{t:.6f}" for t in report["ik"]["time_range"]), "--out", str(alone))
    _assert_same_motion(run / "ik.mot", alone)
    assert report["ik"]["markers"].endswith("subject01_walk1.trc")


def test_frames_without_markers(data_env, tmp_path):
    """Frames with no marker seen: a short gap is interpolated (as ``torchmsk ik --undetermined
    interpolate``; counted in the report) and its neighbours solved as without it; a gap longer
    than 10 frames is a MotionError naming its frames."""
    from torchmsk.io.trc import MarkerData, read_trc, write_trc
    from torchmsk.pipeline.problem import load_problem
    data = read_trc(data_env / MARKERS["markers"])
    cfg = {"motion": {**MARKERS, "start": 1.0, "end": 1.2, "lowpass": None}}
    whole = load_problem(cfg)

    def with_gap(lo, hi, name):
        xyz = data.xyz.copy()
        xyz[(data.time > lo) & (data.time < hi)] = np.nan
        path = tmp_path / name
        write_trc(path, MarkerData(data.time, data.names, xyz, data.rate))
        return str(path)
    gap = load_problem({"motion": {**cfg["motion"], "markers": with_gap(1.07, 1.11, "gap.trc")}})
    ik = gap.sources["ik"]
    assert ik["status"]["interpolated"] == 2 and ik["status"]["solved"] == ik["frames"] - 2
    assert np.isfinite(gap.q.numpy()).all()
    solved = (np.abs(gap.times - 1.08) > 0.02) & (np.abs(gap.times - 1.1) > 0.02)
    assert float((gap.q - whole.q)[solved].abs().max()) < 1e-3     # rad / m: the same minimum
    with pytest.raises(MotionError, match=r"long_gap.trc: IK cannot determine the pose in frames 2-14 "
                                          r"\(t=1.033-1.233 s\)"):
        load_problem({"motion": {**cfg["motion"], "end": 1.4, "markers": with_gap(1.02, 1.24, "long_gap.trc")}})


def test_c3d_markers(data_env, tmp_path):
    """The same trial as a .c3d (Z up, mm: written by ezc3d, its vertical axis detected on reading)
    gives the coordinates of the .trc (to the c3d's float32 storage)."""
    pytest.importorskip("ezc3d")
    from torchmsk.io.c3d import write_c3d
    from torchmsk.io.trc import read_trc
    from torchmsk.pipeline.problem import load_problem
    window = {"start": 1.0, "end": 1.1, "lowpass": None}
    trc = load_problem({"motion": {**MARKERS, **window}})
    data = read_trc(data_env / MARKERS["markers"])
    assert data.time[0] == 0.0             # (a .c3d's times start at 0)
    path = tmp_path / "walk.c3d"
    write_c3d(path, data, units="mm", up="z")
    c3d = load_problem({"motion": {**MARKERS, **window, "markers": str(path)}})
    np.testing.assert_allclose(c3d.times, trc.times, atol=1e-6)
    # the float32 samples move where the solver stops (tolerance 1e-5 relative) by up to ~0.1 deg on
    # the coordinates the markers observe least; the fit itself is the same to a micrometre
    assert float((c3d.q - trc.q).abs().max()) < np.deg2rad(0.25)
    assert c3d.sources["ik"]["marker_error_rms"] == pytest.approx(trc.sources["ik"]["marker_error_rms"], abs=1e-6)


def test_scale_setup_naming_another_generic_model_warns(data_env, tmp_path, monkeypatch, caplog):
    """model.* is the generic model a scale setup scales; a setup naming another (existing) one
    says so, with the key to pass."""
    import torchmsk.optim.scale_tool
    from torchmsk.pipeline.problem import load_problem
    text = (data_env / S01 / "subject01_Setup_Scale.xml").read_text()
    setup = tmp_path / "scale.xml"
    setup.write_text(text.replace("<model_file> gait2392_simbody.osim </model_file>",
                                  f"<model_file>{data_env / GENERIC_GAIT}</model_file>"))
    assert str(data_env / GENERIC_GAIT) in setup.read_text()

    class Stop(Exception):
        pass

    def stop(*args, **kwargs):
        raise Stop
    monkeypatch.setattr(torchmsk.optim.scale_tool, "scale", stop)
    with pytest.raises(Stop):
        load_problem({"motion": {**MARKERS, "scale_setup": str(setup)}})
    assert "scaling model.file=opensim-models/Pipelines/Gait2392_Simbody/OutputReference/subject01_simbody.osim " \
           "instead" in caplog.text and f"pass model.file={data_env / GENERIC_GAIT}" in caplog.text
