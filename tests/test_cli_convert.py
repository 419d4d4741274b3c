"""``torchmsk convert`` through its real entry point (the installed ``torchmsk`` script, in a
subprocess): Hydra's own flags (``--help``, ``--cfg job``, ``-m``/``--multirun`` before or after an
override), a two-job sweep with its summary (``multirun.csv``, ``summary.md``, the plot), failed
jobs as rows and a non-zero exit status, and the ``experiment`` group composing exactly the
settings ``scripts/paper_experiments.py`` passed as overrides before it ran the configs."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from torchmsk.data import config_dir

TORCHMSK = Path(sys.executable).with_name("torchmsk")
# a very short window and one iteration per stage: the sweep test checks the wiring, not the result
WINDOW = ["motion.start=0.9", "motion.end=1.2"]
TINY = ["optim.lm_steps=1", "optim.effect.lm_steps=1",
        "optim.progress=false", "threads=1", "render=none", "hydra.launcher.n_jobs=1"]


def _torchmsk(*args, data_root=None, timeout=300) -> subprocess.CompletedProcess:
    if not TORCHMSK.is_file():
        pytest.fail(f"the torchmsk entry point is not installed beside {sys.executable}")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    if data_root is not None:
        env["TORCHMSK_DATA"] = str(data_root)
    return subprocess.run([str(TORCHMSK), *args], capture_output=True, text=True, timeout=timeout, env=env)


def test_help_lists_the_config_groups():
    r = _torchmsk("convert", "--help")
    assert r.returncode == 0, r.stderr
    groups = r.stdout.split("== Configuration groups ==")[1].split("==")[0]
    listed = {line.split(":")[0].strip(): line.split(":", 1)[1] for line in groups.splitlines() if ":" in line}
    for group in ("model", "motion", "effect", "optim", "render", "experiment"):
        assert group in listed, r.stdout
    assert {"injury", "slope", "spring", "fatigue"} <= {s.strip() for s in listed["effect"].split(",")}
    assert {"slope30", "limp", "spring_kick", "fatigue_kick"} <= {s.strip() for s in listed["experiment"].split(",")}


def test_cfg_job_prints_the_composed_config_and_runs_nothing(tmp_path):
    run_dir = tmp_path / "run"
    r = _torchmsk("convert", "--cfg", "job", "+experiment=limp", "effect.strength=0.3", f"hydra.run.dir={run_dir}")
    assert r.returncode == 0, r.stderr
    cfg = yaml.safe_load(r.stdout)
    assert cfg["effect"]["name"] == "injury" and cfg["effect"]["side"] == "right"
    assert cfg["effect"]["strength"] == 0.3                       # the command line wins over the experiment
    assert cfg["optim"]["effect"]["lbfgs_steps"] == 100
    assert "hydra" not in cfg
    assert not run_dir.exists()


def test_conflicting_hydra_flags_are_a_usage_error(tmp_path):
    r = _torchmsk("convert", "effect=injury", "-m", "effect.strength=0.2,0.4", "--cfg", "job",
                  f"hydra.sweep.dir={tmp_path / 'sweep'}")
    assert r.returncode == 1
    assert r.stderr.startswith("torchmsk convert: error:") and "Only one of" in r.stderr
    assert not (tmp_path / "sweep").exists()


def test_two_job_sweep_writes_both_runs_and_the_summary(data_root, tmp_path):
    sweep = tmp_path / "sweep"
    # -m after an override, as a user types it
    r = _torchmsk("convert", "effect=injury", "-m", "effect.strength=0.2,0.6", *WINDOW, *TINY, f"hydra.sweep.dir={sweep}",
                  data_root=data_root)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert len(jobs) == 2
    reports = [json.loads((j / "report.json").read_text()) for j in jobs]
    for j in jobs:
        assert (j / "motion_converted.mot").is_file() and (j / "activations.sto").is_file()

    rows = list(csv.DictReader((sweep / "multirun.csv").open()))
    assert [row["job"] for row in rows] == ["0", "1"]
    assert [row["effect.strength"] for row in rows] == ["0.2", "0.6"]
    for row, report in zip(rows, reports):
        assert row["status"] == "ok" and row["error"] == ""
        assert "effect.strength=" in row["overrides"]
        for key in ("J_final", "tau_ext_rms", "balance_rms", "zmp_inside_fraction"):
            assert float(row[key]) == pytest.approx(report[key], rel=1e-12)
        knee = report["effect_metrics"]["injury"]["knee_angle_r_range_deg"]["effect"]
        assert float(row["effect_metrics.injury.knee_angle_r_range_deg.effect"]) == pytest.approx(knee, rel=1e-12)
    md = (sweep / "summary.md").read_text()
    assert "2 jobs, 2 finished, 0 failed" in md and md.count("| ok |") == 2
    png = sweep / "summary_effect.strength.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # the paper script's naturalness of a run directory, from its files: lumbar means read off the
    # .mot columns (degrees) directly
    from torchmsk.io.storage import read_storage
    nat = _paper_experiments().natural(jobs[0], "limp")
    lumbar = {f: read_storage(jobs[0] / f"motion_{f}.mot") for f in ("captured", "converted")}
    mean = {f: s.data[:, s.labels.index("lumbar_extension")].mean() for f, s in lumbar.items()}
    assert nat["base"]["lumbar_extension_reference_mean_deg"]["value"] == pytest.approx(mean["captured"], abs=1e-6)
    assert nat["converted"]["lumbar_extension_mean_deg"]["value"] == pytest.approx(mean["converted"], abs=1e-6)
    assert nat["converted"]["effort_mean_a2"]["value"] > 0                       # activations.sto read
    assert [b["name"].split(":")[0] for b in nat["bands"]] == [
        "stance_asymmetry_pp", "knee_flexion_r_swing_peak_deg", "lumbar_extension_vs_reference_max_deg",
        "torso_forward_lean_vs_reference_max_deg"]


def test_failed_jobs_are_rows_with_their_error_and_the_exit_status_is_1(data_root, tmp_path):
    sweep = tmp_path / "sweep"
    # windows past the end of the walk: each job stops with a MotionError before any optimisation
    r = _torchmsk("convert", "--multirun", "motion.start=50", "motion.end=51,52", *TINY,
                  f"hydra.sweep.dir={sweep}", data_root=data_root)
    assert r.returncode == 1
    assert "2 of 2 jobs failed" in r.stderr
    rows = list(csv.DictReader((sweep / "multirun.csv").open()))
    assert [row["motion.end"] for row in rows] == ["51", "52"]
    for row in rows:
        assert row["status"] == "failed"
        assert row["error"].startswith("MotionError:") and "no frames in [50" in row["error"]
        assert not (sweep / row["dir"] / "report.json").exists()
    md = (sweep / "summary.md").read_text()
    assert "0 finished, 2 failed" in md and "## Failed jobs" in md
    assert not list(sweep.glob("*.png"))


# What scripts/paper_experiments.py passed as overrides for each experiment before the experiment
# group existed (its EXPERIMENTS table at commit af897bb): the experiment configs must compose to
# the same config (slope30 has gained the naturalness terms since).
_LONG = ["optim.effect.lm_steps=120", "+optim.effect.lbfgs_steps=100"]
_KICK = ["motion=kick_10"]
_RAJAGOPAL = ["model=rajagopal2016_walk", "motion=rajagopal_walk", "optim.paths=polynomial"]
_STRIDE = ["motion.start=0.27", "motion.end=1.41"]
SCRIPT_OVERRIDES = {
    "limp": ["effect=injury", "effect.strength=0.2", "effect.side=right", *_LONG,
             # since 2026-12-18: the right stance's timing chosen among four
             "optim.effect_contact.stance_shortening=[0.0,0.03,0.06,0.09]"],
    "slope30": ["effect=slope", "effect.angle_deg=30", "optim.effect_stages=15", "optim.paths=exact",
                "optim.effect_contact.double_support_extension=0.1", "optim.effect_contact.extension_points=all",
                "+optim.effect.friction_coefficient=1.0", "+optim.effect.lean_weight=1000",
                "+optim.effect.lean_start_steps=100",
                # since 2026-12-18: the naturalness terms (trunk against gravity, a lumbar comfort band
                # about the reference's mean; [-45, 15] degrees until the band about the mean existed)
                "+optim.comfort_bands_about_mean.lumbar_extension=15", "+optim.effect.trunk_weight=3000",
                "+optim.effect.comfort_weight=10000"],
    "spring_kick": [*_KICK, "effect=spring", "effect.stiffness=100", "optim.effect_stages=8",  # 4 until 2026-12-18
                    "optim.paths=polynomial", *_LONG],
    "fatigue_kick": [*_KICK, "effect=fatigue", "effect.repetitions=50", "effect.save=[1,20,50]",
                     "optim.paths=polynomial"],
    # issue #17: the Rajagopal2016 walk from its markers, and an effect on one right stride of it
    "rajagopal_walk": [*_RAJAGOPAL],
    "rajagopal_limp": [*_RAJAGOPAL, *_STRIDE, "effect=injury", "effect.strength=0.2", "effect.side=right", *_LONG],
    "rajagopal_slope10": [*_RAJAGOPAL, *_STRIDE, "effect=slope", "effect.angle_deg=10", "optim.paths=exact",
                          "optim.effect_stages=2", "+optim.effect.lean_weight=1000", "+optim.effect.lean_start_steps=100"],
    # issue #17: the Hamner2010 run, flight phases included
    "hamner_run": ["model=hamner2010", "motion=hamner_run", "optim.lm_steps=200"],
}


def _compose(overrides: list[str]) -> dict:
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return OmegaConf.to_container(compose("convert", overrides=overrides), resolve=True)


@pytest.mark.parametrize("name", sorted(SCRIPT_OVERRIDES))
def test_experiment_config_composes_what_the_script_passed(name):
    by_config = _compose([f"+experiment={name}"])
    assert by_config == _compose(SCRIPT_OVERRIDES[name])
    # the same values and the same types (the run's config hash, and so resuming, depends on them)
    assert json.dumps(by_config, sort_keys=True) == json.dumps(_compose(SCRIPT_OVERRIDES[name]), sort_keys=True)


def _paper_experiments():
    import importlib.util
    spec = importlib.util.spec_from_file_location("paper_experiments",
                                                  Path(__file__).parents[1] / "scripts" / "paper_experiments.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_experiment_configs_are_the_scripts_experiments():
    assert sorted(_paper_experiments().experiments()) == sorted(SCRIPT_OVERRIDES)


def test_hydra_flags_move_before_the_overrides():
    from torchmsk.cli.convert import hydra_argv
    assert hydra_argv(["effect=injury", "-m", "effect.strength=0.2,0.6"]) == ["-m", "effect=injury", "effect.strength=0.2,0.6"]
    assert hydra_argv(["a=1", "--cfg", "job", "b=2", "--multirun"]) == ["--cfg", "job", "--multirun", "a=1", "b=2"]
    # --info's value is optional: only one of its choices is taken as the value
    assert hydra_argv(["--info", "a=1"]) == ["--info", "a=1"]
    assert hydra_argv(["a=1", "--info", "defaults"]) == ["--info", "defaults", "a=1"]
    assert hydra_argv(["~key", "--cfg=job", "--bogus", "x=1"]) == ["--cfg=job", "--bogus", "~key", "x=1"]


def _job(sweep: Path, num: int, overrides: list[str], report: dict | None = None, error: str | None = None) -> Path:
    d = sweep / f"{num}_job"
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump({"hydra": {"job": {"num": num},
                                                                       "overrides": {"task": overrides}}}))
    if report is not None:
        (d / "report.json").write_text(json.dumps(report))
    if error is not None:
        (d / "error.txt").write_text(error)
    return d


def test_summary_of_a_hand_made_sweep(tmp_path):
    """Rows from hand-written job directories: flattened metrics, failures with their first error
    line or the missing report, a plot with a line per other varying override, exit status 1."""
    from omegaconf import OmegaConf

    from torchmsk.sweep import SweepSummary, summarize_sweep
    sweep = tmp_path / "sweep"

    def report(j, zmp):
        return {"J_initial": 10.0, "J_final": j, "tau_ext_rms": j / 10, "balance_rms": 0.0, "zmp_inside_fraction": zmp,
                "wall_s": 1.0, "effect_metrics": {"injury": {"knee_range_deg": {"base": 60.0, "effect": 30.0 + j}}},
                "naturalness": {"torso_tilt_max_deg": {"value": 12.5, "unit": "deg", "band": None}}}
    _job(sweep, 0, ["effect=injury", "effect.strength=0.2"], report(1.0, 1.0))
    _job(sweep, 1, ["effect=injury", "effect.strength=0.6"], report(2.0, 0.9))
    _job(sweep, 2, ["effect=limp_slope", "effect.strength=0.2"], report(3.0, 0.8))
    _job(sweep, 3, ["effect=limp_slope", "effect.strength=0.6"], error="ConfigError: bad thing\n\nTraceback ...")
    _job(sweep, 10, ["effect=limp_slope", "effect.strength=0.9"])
    s = summarize_sweep(sweep)
    assert s["failed"] == 2
    rows = list(csv.DictReader((sweep / "multirun.csv").open()))
    assert [r["job"] for r in rows] == ["0", "1", "2", "3", "10"]           # numerically, not as text
    assert [r["status"] for r in rows] == ["ok", "ok", "ok", "failed", "failed"]
    assert rows[3]["error"] == "ConfigError: bad thing"
    assert "no report.json" in rows[4]["error"]
    assert float(rows[1]["effect_metrics.injury.knee_range_deg.effect"]) == 32.0
    assert float(rows[2]["naturalness.torso_tilt_max_deg.value"]) == 12.5
    assert rows[0]["effect"] == "injury" and rows[2]["effect.strength"] == "0.2"
    assert s["plot"] == sweep / "summary_effect.strength.png" and s["plot"].is_file()
    md = (sweep / "summary.md").read_text()
    assert "5 jobs, 3 finished, 2 failed" in md and "job 3 (`3_job`): ConfigError: bad thing" in md
    with pytest.raises(SystemExit) as e:
        SweepSummary().on_multirun_end(OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep)}}}))
    assert e.value.code == 1
    # two numeric overrides varying: no single value to plot against
    other = tmp_path / "other"
    _job(other, 0, ["a=1", "b=1"], report(1.0, 1.0))
    _job(other, 1, ["a=2", "b=3"], report(2.0, 1.0))
    assert summarize_sweep(other)["plot"] is None
