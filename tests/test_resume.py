"""Resuming an interrupted conversion: a real ``torchmsk convert`` killed (SIGKILL) in the middle
of its Levenberg–Marquardt stage and run again ends with the report and motion of an
uninterrupted run; the converter continues exactly from a state saved in each of its three
optimisers (Adam, LM, L-BFGS); a corrupt checkpoint is named, moved aside, and the run restarts;
a checkpoint of another configuration is refused with the keys that differ."""
from __future__ import annotations

import json
import logging
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from torchmsk import pipeline
from torchmsk.effects import Body, World
from torchmsk.errors import ConfigError
from torchmsk.io.motion import read_motion
from torchmsk.pipeline.checkpoint import Checkpoint, Task
from torchmsk.pipeline.config import config_changes, config_hash, default_settings, parse_config

# a short window, targets that are never met (so every iteration runs), a checkpoint every 2
ARGS = ["threads=1", "motion.start=0.9", "motion.end=1.3", "optim.lm_steps=7", "optim.progress=false",
        "optim.checkpoint_every=2", "optim.target_tau_ext_rms=0", "optim.target_balance_rms=0"]


def _command(out: Path) -> list[str]:
    return [sys.executable, "-m", "torchmsk", "convert", f"hydra.run.dir={out}", *ARGS]


def _env(data_root) -> dict:
    return {**os.environ, "TORCHMSK_DATA": str(data_root), "OMP_NUM_THREADS": "1"}


def _partial(path: Path) -> dict | None:
    if not path.exists():
        return None
    try:
        return torch.load(path, weights_only=False)["partial"]
    except Exception:               # being replaced this instant
        return None


def _numbers(report, drop=("wall_s",)):
    """The report without its timings: nested dicts of numbers and strings."""
    if isinstance(report, dict):
        return {k: _numbers(v) for k, v in report.items() if k not in drop}
    return report


def _assert_close(a, b, path="report"):
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _assert_close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, float):
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12), (path, a, b)
    else:
        assert a == b, (path, a, b)


@pytest.fixture(scope="module")
def uninterrupted(data_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("resume") / "full"
    subprocess.run(_command(out), env=_env(data_root), check=True, capture_output=True, timeout=900)
    return out


def _assert_same_run(full: Path, other: Path) -> None:
    """report.json (timings aside), history.csv and motion_converted.mot as the uninterrupted run's."""
    a = json.loads((full / "report.json").read_text())
    b = json.loads((other / "report.json").read_text())
    assert a["iterations"] == b["iterations"] == 7
    _assert_close(_numbers(a), _numbers(b))
    assert (full / "history.csv").read_text() == (other / "history.csv").read_text()
    qa, qb = read_motion(full / "motion_converted.mot"), read_motion(other / "motion_converted.mot")
    assert np.abs(qa.values - qb.values).max() < 1e-9


def _wait_for(proc, condition, what: str) -> None:
    deadline = time.time() + 900
    while not condition():
        assert proc.poll() is None, f"the run ended before {what}"
        assert time.time() < deadline, f"no {what} after 900 s"
        time.sleep(0.2)


def test_killed_mid_stage_resumes_to_the_uninterrupted_result(data_root, uninterrupted, tmp_path):
    """SIGKILL once a checkpoint inside the retarget's LM stage exists (at least 2 of its 7
    iterations saved, the stage unfinished); the rerun resumes there (it says so) and ends with
    the uninterrupted run's report, history and motion."""
    env = _env(data_root)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_command(killed), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for(proc, lambda: (_partial(killed / "checkpoint.pt") or {}).get("key") == "retarget",
                  "a mid-stage checkpoint")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    saved = len(_partial(killed / "checkpoint.pt")["state"]["history"])
    assert 2 <= saved < 7 and not (killed / "report.json").exists()
    rerun = subprocess.run(_command(killed), env=env, check=True, capture_output=True, text=True, timeout=900)
    assert f"retarget at iteration {saved}" in rerun.stdout + rerun.stderr
    _assert_same_run(uninterrupted, killed)


def test_sigterm_saves_the_iteration_in_progress_and_stops(data_root, uninterrupted, tmp_path):
    """With periodic checkpoints off (optim.checkpoint_every=0), SIGTERM during the retarget makes
    the run save its state at the end of the iteration in progress and exit with 130; the rerun
    continues from there to the uninterrupted result."""
    env = _env(data_root)
    out = tmp_path / "term"
    command = _command(out) + ["optim.checkpoint_every=0"]
    proc = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _wait_for(proc, lambda: (out / "motion_captured.mot").exists(), "the retarget's start")
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=900)
    assert proc.returncode == 130, err
    partial = _partial(out / "checkpoint.pt")
    assert partial is not None and partial["key"] == "retarget", "no state saved on SIGTERM"
    saved = len(partial["state"]["history"])
    assert 1 <= saved < 7 and not (out / "report.json").exists()
    rerun = subprocess.run(command, env=env, check=True, capture_output=True, text=True, timeout=900)
    assert f"retarget at iteration {saved}" in rerun.stdout + rerun.stderr
    _assert_same_run(uninterrupted, out)


@pytest.fixture(scope="module")
def short_problem(data_root):
    os.environ["TORCHMSK_DATA"] = str(data_root)
    return pipeline.load_problem({"motion": {"start": 0.9, "end": 1.1}})


def test_each_optimiser_resumes_exactly_from_its_saved_state(short_problem):
    """Adam (with its one-cycle schedule), LM and L-BFGS in one conversion: resumed from the
    state saved after iteration 2 (Adam), 5 (LM) and 7 (L-BFGS), a fresh converter ends with the
    uninterrupted run's trajectory, objective and history (bit for bit: the loop is
    deterministic given the state, the warm starts included)."""
    problem = short_problem
    s = default_settings(adam_steps=5, adam_lr=1e-4, lm_steps=2, lbfgs_steps=3, progress=False, target_tau_ext_rms=0.0,
                         target_balance_rms=0.0)
    task = Task(problem, Body(problem.model, problem.muscles), World(problem.model.gravity.clone()), problem.q,
                problem.phases, problem.footprints, 0.05)
    states = []

    def run(resume=None, keep=None):
        return task.converter(s).convert(problem.times, problem.q, problem.q, problem.phases, problem.footprints,
                                         resume=resume, checkpoint=keep)
    full = run(keep=lambda make: states.append(make()))
    assert [h["stage"] for h in full.history] == ["adam"] * 5 + ["lm"] * 2 + ["lbfgs"] * 3
    for i in (1, 5, 7):                          # after iterations 2 (adam), 6 (lm), 8 (lbfgs)
        again = run(resume=states[i])
        assert again.history == full.history, i
        assert torch.equal(again.trajectory.delta, full.trajectory.delta), i
        assert again.objective_final == full.objective_final and again.J_initial == full.J_initial


def _run_config(tmp_path, **optim):
    return {"motion": {"start": 0.9, "end": 1.2}, "threads": 1,
            "optim": {"lm_steps": 1, "progress": False, **optim}}


def test_corrupt_checkpoint_is_named_moved_aside_and_the_run_restarts(data_root, tmp_path, caplog):
    os.environ["TORCHMSK_DATA"] = str(data_root)
    (tmp_path / "checkpoint.pt").write_bytes(b"PK\x03\x04 half a file")
    with caplog.at_level(logging.WARNING, logger="torchmsk.convert"):
        report = pipeline.run(_run_config(tmp_path), tmp_path)
    said = " ".join(r.getMessage() for r in caplog.records)
    assert "checkpoint.pt is unreadable" in said and "corrupt-" in said
    aside = list(tmp_path.glob("checkpoint.pt.corrupt-*"))
    assert len(aside) == 1 and aside[0].read_bytes() == b"PK\x03\x04 half a file"
    assert report["iterations"] == 1 and (tmp_path / "report.json").exists()
    assert "retarget" in torch.load(tmp_path / "checkpoint.pt", weights_only=False)["stages"]


def test_checkpoint_of_another_configuration_is_refused_naming_the_keys(tmp_path):
    """A result-defining change (optim.lm_steps) is refused, naming it with both values; a change
    that does not define the result (threads, progress, the checkpoint interval) resumes."""
    first = parse_config(_run_config(tmp_path))
    ckpt = Checkpoint(tmp_path / "checkpoint.pt", config_hash(first), config_changes(first), True, 0)
    ckpt.put("retarget", {"trajectory": {}})
    other = parse_config(_run_config(tmp_path, lm_steps=3))
    with pytest.raises(ConfigError, match=r"optim\.lm_steps: 1 -> 3.*resume=false"):
        Checkpoint(tmp_path / "checkpoint.pt", config_hash(other), config_changes(other), True, 0)
    same = parse_config({**_run_config(tmp_path, checkpoint_every=1), "threads": 2})
    resumed = Checkpoint(tmp_path / "checkpoint.pt", config_hash(same), config_changes(same), True, 0)
    assert resumed.get("retarget") == {"trajectory": {}}
    fresh = Checkpoint(tmp_path / "checkpoint.pt", config_hash(other), config_changes(other), False, 0)
    assert fresh.get("retarget") is None


def test_checkpoint_of_an_older_format_is_refused(tmp_path):
    """A checkpoint.pt of torchmsk before this layout (no format number) cannot be resumed: the
    message says so and what to do."""
    torch.save({"config": "0123456789abcdef", "stages": {"retarget": {}}}, tmp_path / "checkpoint.pt")
    cfg = parse_config({})
    with pytest.raises(ConfigError, match="older torchmsk.*resume=false"):
        Checkpoint(tmp_path / "checkpoint.pt", config_hash(cfg), config_changes(cfg), True, 0)
