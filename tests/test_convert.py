"""The converter and the ``torchmsk convert`` experiment runner: outputs that OpenSim's formats
and torchmsk's own tools read back, replay through inverse dynamics, effects, resuming an
interrupted fatigue run, and bad input. Short motions and few steps keep it fast; the full-length
acceptance runs are scripts/bench_convert.py and scripts/paper_experiments.py."""
from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import torch

import torchmsk
from torchmsk import pipeline
from torchmsk.cli.main import main
from torchmsk.effects import Body, World
from torchmsk.errors import ConfigError, MotionError
from torchmsk.io.external_loads import read_external_loads
from torchmsk.io.storage import read_storage
from torchmsk.optim.trajectory import BSplineTrajectory
from torchmsk.pipeline import stages
from torchmsk.pipeline.checkpoint import Checkpoint, Task, evaluate
from torchmsk.pipeline.config import default_settings, parse_config, parse_effects

from conftest import check_gauss_newton_system

SHORT = ["motion.start=0.9", "motion.end=1.4", "optim.progress=false"]


def _convert(tmp_path, *overrides, name="run"):
    out = tmp_path / name
    rc = main(["convert", f"hydra.run.dir={out}", *SHORT, *overrides])
    return rc, out


@pytest.fixture(scope="module")
def short_run(data_root, tmp_path_factory):
    import os
    os.environ["TORCHMSK_DATA"] = str(data_root)
    rc, out = _convert(tmp_path_factory.mktemp("convert"))
    assert rc == 0
    return out


def test_outputs_are_complete_and_readable(short_run, data_root):
    out = short_run
    report = json.loads((out / "report.json").read_text())
    for key in ("J_initial", "J_final", "tau_ext_rms", "tau_ext_max", "balance_rms",
                "zmp_inside_fraction", "iterations", "wall_s", "effect_metrics"):
        assert key in report
    assert report["J_final"] < report["J_initial"]
    model = torchmsk.load_model(data_root / report["model"])
    q = torchmsk.motion_coordinates(torchmsk.read_motion(out / "motion_converted.mot"), model)
    assert q.shape == (31, model.n_q) and torch.isfinite(q).all()
    act = read_storage(out / "activations.sto")
    assert act.labels[:92] == model.muscle_names
    a = act.data[:, :92]
    assert (a >= -1e-9).all() and (a <= 1 + 1e-9).all()
    loads = read_external_loads(out / "grf.xml")
    assert [f.body for f in loads.forces] == ["calcn_r", "calcn_l"]
    run = json.loads((out / "run.json").read_text())
    assert run["model"] == report["model"] and len(run["gravity"]) == 3
    ground = json.loads((out / "ground.json").read_text())
    assert len(ground["frames"]) == 31


def test_report_carries_naturalness_of_the_files_it_wrote(short_run):
    """report.json's naturalness of the captured and converted motions, against the lumbar
    extension and knee columns of the .mot files the run wrote (read back here, degrees)."""
    report = json.loads((short_run / "report.json").read_text())
    nat = report["naturalness"]
    assert set(nat) == {"captured", "converted"}          # no effect: no base conversion
    for which in ("captured", "converted"):
        mot = read_storage(short_run / f"motion_{which}.mot")
        col = {name: mot.data[:, i] for i, name in enumerate(mot.labels)}
        m = nat[which]
        assert m["lumbar_extension_mean_deg"]["value"] == pytest.approx(col["lumbar_extension"].mean(), abs=1e-6)
        assert m["knee_flexion_r_peak_deg"]["value"] == pytest.approx(-col["knee_angle_r"].min(), abs=1e-6)
        assert m["lumbar_extension_mean_deg"]["band"] is None or len(m["lumbar_extension_mean_deg"]["band"]) == 2
    assert nat["converted"]["effort_mean_a2"]["value"] > 0          # static optimisation's activations
    assert nat["captured"]["effort_mean_a2"]["value"] is None


def test_replay_through_inverse_dynamics_gives_the_runs_torques(short_run, data_root, tmp_path):
    """The written motion and ground reactions, through `torchmsk id` (quintic-spline derivatives
    of the samples, as OpenSim's tool): the run's own torques within 2% of each peak away from the
    first and last three frames, where the spline's natural end conditions differ from the
    B-spline's."""
    out = short_run
    report = json.loads((out / "report.json").read_text())
    replay = tmp_path / "replay.sto"
    assert main(["id", "--model", str(data_root / report["model"]), "--motion", str(out / "motion_converted.mot"),
                 "--external-loads", str(out / "grf.xml"), "--out", str(replay)]) == 0
    a, b = read_storage(out / "torques.sto"), read_storage(replay)
    assert a.labels == b.labels and np.abs(a.time - b.time).max() < 1e-9
    for j, label in enumerate(a.labels):
        peak = np.abs(a.data[:, j]).max()
        if peak > 5.0:
            d = (a.data[3:-3, j] - b.data[3:-3, j])
            assert np.sqrt((d ** 2).mean()) <= 0.02 * peak, label


def _task(problem) -> Task:
    """The retarget of a problem: its captured motion as start and reference."""
    return Task(problem, Body(problem.model, problem.muscles), World(problem.model.gravity.clone()), problem.q,
                problem.phases, problem.footprints, 0.05)


def _no_checkpoint(tmp_path) -> Checkpoint:
    return Checkpoint(tmp_path / "checkpoint.pt", "test", {}, resume=False, every=0)


def test_converter_reduces_J_on_the_walk(data_root, tmp_path):
    """A short window of the walk: the conversion lowers J (eq. 11) by at least 10x."""
    cfg = _config(data_root, optim={"lm_steps": 8, "progress": False})
    problem = pipeline.load_problem(cfg)
    conv = stages.convert(_task(problem), parse_config(cfg).optim.settings, _no_checkpoint(tmp_path), "retarget")
    assert conv.J_final < 0.1 * conv.J_initial
    assert conv.metrics["zmp_inside_fraction"] > 0.8


def test_polynomial_paths_inside_the_optimisation_report_exact_numbers(data_root, tmp_path):
    """optim.paths=polynomial: the optimisation runs on the smooth surrogate, and J before and
    after are the exact model's (recomputed independently here from the two trajectories)."""
    from torchmsk.model.polynomial_paths import PolynomialPaths
    cfg = _config(data_root, optim={"lm_steps": 5, "progress": False})
    problem = pipeline.load_problem(cfg)
    problem.paths = PolynomialPaths.fit(problem.model, around=problem.q, samples=1500)
    settings = parse_config(cfg).optim.settings
    start = BSplineTrajectory.fit(problem.times, problem.q, knot_spacing=0.05)
    task = _task(problem)
    conv = stages.convert(task, settings, _no_checkpoint(tmp_path), "retarget", trajectory=copy.deepcopy(start))
    problem.paths = None
    before = evaluate(task, settings, start)
    after = evaluate(task, settings, conv.trajectory)
    assert math.isclose(conv.J_initial, before.J_final, rel_tol=1e-9)
    assert math.isclose(conv.J_final, after.J_final, rel_tol=1e-9)
    assert conv.J_final < 0.1 * conv.J_initial and conv.iterations > 0


def test_swing_feet_below_the_ground_cost_their_depth(data_root):
    """Lowering the whole body by δ (pelvis_ty) pushes swing contact points δ deeper: their
    residual grows by √w·δ; stance points are the footprints' business, not this term's."""
    from torchmsk.optim.converter import MotionConverter
    from torchmsk.optim.feasibility import Feasibility
    cfg = _config(data_root)
    problem = pipeline.load_problem(cfg)
    s = default_settings(progress=False)
    conv = MotionConverter(Feasibility(problem.model, problem.muscles, problem.contact), s)
    q = problem.q[:4].clone()
    q[:, problem.model.coordinate_index["pelvis_ty"]] -= 0.5          # every point under the floor
    zero = torch.zeros_like(q)
    K = problem.phases.shape[1]
    contact = torch.zeros(4, K, dtype=torch.bool)
    contact[:, 0] = True                                            # one stance point
    blocks = [conv.residual_blocks(q - d * torch.eye(q.shape[1])[problem.model.coordinate_index["pelvis_ty"]],
                                   zero, zero, q, contact, problem.footprints[:4])[0][1][:, -K:]
              for d in (0.0, 0.01)]
    w = math.sqrt(s.footprint_weight)
    assert torch.allclose(blocks[1][:, 1:] - blocks[0][:, 1:], torch.full((4, K - 1), 0.01 * w, dtype=q.dtype))
    assert (blocks[0][:, 0] == 0).all() and (blocks[0][:, 1:] > 0).all()


def test_gauss_newton_system_against_autograd_and_finite_differences(data_root):
    """The Levenberg–Marquardt stage's g = Jᵀr equals half the autograd gradient of the objective,
    and its H = JᵀJ matches Jacobian-vector products of the residuals by central differences."""
    from torchmsk.optim.converter import MotionConverter
    from torchmsk.optim.feasibility import Feasibility
    cfg = _config(data_root)
    cfg["motion"].update(start=0.9, end=1.1)
    problem = pipeline.load_problem(cfg)
    conv = MotionConverter(Feasibility(problem.model, problem.muscles, problem.contact),
                           default_settings(progress=False))
    check_gauss_newton_system(conv, problem.times, problem.q, problem.phases, problem.footprints)


def _config(data_root, **over):
    from hydra import compose, initialize_config_dir
    from torchmsk.data import config_dir
    with initialize_config_dir(version_base="1.3", config_dir=str(config_dir())):
        cfg = compose("convert", overrides=SHORT)
    cfg = pipeline.config.plain(cfg)
    for k, v in over.items():
        cfg[k] = v if k == "effect" else {**cfg[k], **v}
    return cfg


def test_bad_effect_and_config_errors(data_root, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    with pytest.raises(ConfigError, match="effect: no muscle named 'soleus_x'"):
        pipeline.load_problem(_config(data_root, effect={"name": "injury", "muscles": ["soleus_x"], "side": None}))
    with pytest.raises(ConfigError, match="strenght"):
        parse_effects({"name": "injury", "strenght": 0.2})
    cfg = _config(data_root)
    cfg["model"]["muscle"]["pasive"] = False
    with pytest.raises(ConfigError, match="pasive"):
        pipeline.load_problem(cfg)
    rc, out = _convert(tmp_path, "effect=injury", "effect.muscles=[soleus_x]", "effect.side=null", name="bad")
    assert rc == 1 and not (out / "report.json").exists()      # no finished-looking output
    with pytest.raises(SystemExit):                               # Hydra's own message for a typo
        main(["convert", f"hydra.run.dir={tmp_path / 'typo'}", *SHORT, "effect=injury", "effect.strenght=0.2"])
    assert "strenght" in capsys.readouterr().err
    with pytest.raises(SystemExit):                               # and for an unknown group option
        main(["convert", f"hydra.run.dir={tmp_path / 'typo'}", *SHORT, "effect=limpp"])
    assert "limpp" in capsys.readouterr().err


def test_motion_shorter_than_a_spline_span(data_root):
    q = torch.zeros(3, 23, dtype=torch.float64)
    with pytest.raises(MotionError, match="spline span"):
        BSplineTrajectory.fit(np.array([0.0, 1 / 60, 2 / 60]), q)


def test_fatigue_run_resumes_where_it_stopped(data_root, tmp_path, monkeypatch):
    """Kill a fatigue run after its second repetition and run it again into the same directory:
    it continues from the checkpoint and ends with the same motion as an uninterrupted run."""
    monkeypatch.setenv("TORCHMSK_DATA", str(data_root))
    args = ["effect=fatigue", "effect.repetitions=3", "effect.save=[3]", "optim.lm_steps=4",
            "optim.repetition.lm_steps=2"]
    rc, full = _convert(tmp_path, *args, name="full")
    assert rc == 0
    original = Checkpoint.put

    def put_then_die(self, key, value):
        original(self, key, value)
        if key == "rep_002_fatigue":
            raise KeyboardInterrupt("killed half-way")
    monkeypatch.setattr(Checkpoint, "put", put_then_die)
    rc, _ = _convert(tmp_path, *args, name="resumed")
    assert rc == 130                                             # the CLI's exit status for an interrupt
    assert not (tmp_path / "resumed" / "report.json").exists()
    monkeypatch.setattr(Checkpoint, "put", original)
    rc, resumed = _convert(tmp_path, *args, name="resumed")
    assert rc == 0
    a = torchmsk.read_motion(full / "motion_converted.mot")
    b = torchmsk.read_motion(resumed / "motion_converted.mot")
    assert np.abs(a.values - b.values).max() < 1e-9
    ra = json.loads((full / "report.json").read_text())["fatigue"]
    rb = json.loads((resumed / "report.json").read_text())["fatigue"]
    assert [r["repetition"] for r in rb] == [1, 2, 3]
    assert ra[-1]["mean_force_scale"] == pytest.approx(rb[-1]["mean_force_scale"], rel=1e-12)
    assert ra[-1]["mean_force_scale"] < 1.0                          # the muscles did tire


def test_converted_motion_scores_near_zero_on_the_loss(short_run, data_root):
    """PhysiologicalLoss on the run's converted walk, with the run's ground and contact labels and
    the converter's muscle model (De Groote curves, elastic tendons, passive force): its torque and balance parts are those of a feasible motion
    (RMS per actuated coordinate well under 1 N·m), far below the same motion with 5 mm noise."""
    run = json.loads((short_run / "run.json").read_text())
    ground = json.loads((short_run / "ground.json").read_text())
    model = torchmsk.load_model(data_root / run["model"])
    loss = torchmsk.PhysiologicalLoss(model, family="degroote2016", tendon="elastic", passive=True,
                                      ground_height=run["ground_height"],
                                      ground_velocity=run["ground_velocity"])
    assert ground["contact_points"] == loss.contact.names
    contact = torch.tensor(ground["contact"], dtype=torch.bool)[None]
    motion = torchmsk.read_motion(short_run / "motion_converted.mot")
    q = torchmsk.motion_coordinates(motion, model)[None]
    with torch.no_grad():
        value, parts = loss(q, fps=motion.fps, contact=contact, return_parts=True)
        noisy = loss(q + 0.005 * torch.randn(q.shape, generator=torch.Generator().manual_seed(1),
                                             dtype=q.dtype), fps=motion.fps, contact=contact)
    n_act = len(model.coordinate_names) - 6
    rms = float((parts.tau_ext + parts.balance).mean().sqrt()) * model.total_mass / math.sqrt(n_act)
    assert rms < 0.5, rms
    assert float(value) < 1e-3 * float(noisy)
