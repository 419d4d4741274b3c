"""The paper's pipeline as one run (Komura et al. 2001, §3): (1) retarget the captured motion to
one the musculoskeletal model can perform; (2) apply an effect (fatigue, injury, slope, spring,
gravity, or several); (3) convert again from (1). ``torchmsk convert`` calls :func:`run` with its
Hydra config; scripts can call it with any mapping of the same shape (keys it lacks take the
shipped defaults).

The package: :mod:`~torchmsk.pipeline.config` (the typed, validated config and its hash),
:mod:`~torchmsk.pipeline.problem` (model, muscles, motion, contact: built once),
:mod:`~torchmsk.pipeline.stages` (retarget, effect, fatigue repetitions),
:mod:`~torchmsk.pipeline.checkpoint` (resuming, one evaluation path), and
:mod:`~torchmsk.pipeline.outputs` (writing).

A run writes its directory atomically (see :mod:`torchmsk.io.rundir` for the contract the
renderer reads): the captured, reference and converted motions (OpenSim ``.mot``), muscle
activations and forces (``.sto``, static optimisation of the converted motion), the ground
reactions it needs (GRF ``.mot`` + ``ExternalLoads`` ``.xml``), ``ground.json``,
``residuals.sto``, ``history.csv``, ``report.json``, and ``checkpoint.pt``: an interrupted run
(killed, or stopped by SIGTERM/SIGINT) resumes from its last checkpoint — inside a conversion
every ``optim.checkpoint_every`` iterations — with the same result as an uninterrupted run.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import logging
import os
import time
from pathlib import Path

import torch

from ..effects import Body, Outcome, World
from ..io.motion import write_motion
from ..io.rundir import write_run_json
from ..io.storage import atomic_write_text
from ..metrics.naturalness import naturalness
from . import stages
from .checkpoint import Checkpoint, Interrupted, Task, evaluate
from .config import RunConfig, config_changes, config_hash, parse_config
from .outputs import write_conversion, write_repetitions
from .problem import Problem, actuator_report, ground_velocity, load_problem

__all__ = ["run", "Problem", "load_problem", "parse_config", "RunConfig", "Checkpoint", "Interrupted",
           "Task", "evaluate"]

log = logging.getLogger("torchmsk.convert")


def run(cfg, run_dir: str | os.PathLike) -> dict:
    """Run the pipeline of a config (the ``torchmsk convert`` Hydra config, or a plain mapping)
    into ``run_dir``; returns the report (what ``report.json`` holds). Every value is validated
    before anything is computed."""
    t_start = time.perf_counter()
    config = parse_config(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if config.threads:
        torch.set_num_threads(config.threads)
    ckpt = Checkpoint(run_dir / "checkpoint.pt", config_hash(config), config_changes(config), config.resume,
                      config.optim.checkpoint_every)
    with ckpt.handle_signals():
        report = _run(config, run_dir, ckpt)
    report["wall_s"] = time.perf_counter() - t_start
    atomic_write_text(run_dir / "report.json", json.dumps(report, indent=2, default=float) + "\n")
    log.info("done in %.1f s: %s", report["wall_s"], run_dir)
    if config.render.get("enabled"):
        from ..render.video import render_from_config
        report["rendered"] = [str(p) for p in render_from_config(run_dir, config.render)]
    return report


def _run(config: RunConfig, run_dir: Path, ckpt: Checkpoint) -> dict:
    problem = load_problem(config, run_dir)
    model, plane = problem.model, problem.contact.plane
    start = model.kinematics(problem.q[:1])

    def world() -> World:
        return World(model.gravity.clone(), [], plane, start)
    write_motion(run_dir / "motion_captured.mot", model, problem.times, problem.q)
    effects = config.effects
    log.info("%s: %d frames, %.2f s; %d contact points; effects: %s", problem.model_key,
             len(problem.times), problem.times[-1] - problem.times[0], problem.phases.shape[1],
             ", ".join(e.name for e in effects) or "none")

    # (1) retarget the captured motion
    base, retargeted = stages.retarget(problem, config.optim, world(), ckpt)
    motion = config.motion
    report = {"model": problem.model_key,
              "motion": {"file": motion.file, "bvh": motion.bvh, "start": motion.start, "end": motion.end},
              "frames": len(problem.times), "effects": [{"name": e.name, **dataclasses.asdict(e)} for e in effects],
              "actuators": actuator_report(problem.actuators), **problem.sources,
              "retarget": stages.report_of(retargeted)}
    final, body, env = retargeted, base.body, base.world
    criterion = "crowninshield"

    # (2) apply the effects, (3) convert again from (1)
    if effects:
        body, env = Body(model, copy.deepcopy(problem.muscles)), world()
        report["effect_applied"] = [e.apply(body, env) for e in effects]
        fatigue = config.fatigue
        if fatigue is not None:
            criterion = fatigue.criterion

            def outputs(rep, conv, so, rows):
                if rep in fatigue.save or rep == fatigue.repetitions:
                    write_conversion(run_dir / "repetitions" / f"rep_{rep:03d}", problem, conv, so)
                write_repetitions(run_dir / "repetitions", body.muscles.names, rows)
            reps = stages.repetitions(base, retargeted, body, env, fatigue, config.optim, ckpt, outputs)
            final = reps.final
            report["fatigue"] = [{k: v for k, v in r.items() if k != "fatigue"} for r in reps.rows]
        else:
            final, search = stages.effect(base, retargeted, body, env, config.optim, ckpt)
            if search:
                report["stance_search"] = search
        report["effect"] = stages.report_of(final)
        report["effect_metrics"] = stages.effect_metrics(effects, Outcome(retargeted, base.body, base.world),
                                                         Outcome(final, body, env))

    # outputs: the reference ("original") and the converted motion
    so = stages.static_optimization_of(final, body, criterion, problem.actuators)
    report["actuators"] = actuator_report(problem.actuators, so)     # with their forces in the result
    report["ground_reactions"] = write_conversion(run_dir, problem, final, so)
    report["naturalness"] = _naturalness(problem, config, retargeted if effects else None, final, env, so)
    if effects:
        write_motion(run_dir / "motion_original.mot", model, retargeted.times.detach().cpu().numpy(), retargeted.q)
        labels = {"original": "feasible", "converted": ", ".join(e.name for e in effects)}
    else:
        write_motion(run_dir / "motion_original.mot", model, problem.times, problem.q)
        labels = {"original": "captured", "converted": "feasible"}
    write_run_json(run_dir, problem.model_key, effect=config.effect, gravity=env.gravity.tolist(),
                   gravity_original=model.gravity.tolist(), labels=labels,
                   ground_height=float(plane.point @ plane.normal), ground_velocity=ground_velocity(problem.contact),
                   title=f"{Path(problem.model_key).stem}: {labels['converted']}")
    summary = stages.report_of(final)
    report.update({k: summary[k] for k in ("J_initial", "J_final", "tau_ext_rms", "tau_ext_max",
                                           "balance_rms", "zmp_inside_fraction", "iterations")})
    report["J_initial"] = summary["J_initial"] if effects else report["retarget"]["J_initial"]
    report.setdefault("effect_metrics", {})
    return report


def _naturalness(problem: Problem, config: RunConfig, base, final, env: World, so) -> dict:
    """The naturalness measures (:mod:`torchmsk.metrics.naturalness`) of the captured motion, the
    base conversion (when an effect applies) and the result, each with the literature bands of
    the motion's ``motion.kind`` (a walk under a slope's gravity: the uphill bands)."""
    kind = config.motion.kind
    if kind == "walk" and any(e.name == "slope" for e in config.effects):
        result_kind = "uphill"
    else:
        result_kind = kind
    contact, model = problem.contact, problem.model
    common = dict(contact_foot=contact.foot, ground_height=float(contact.plane.point @ contact.plane.normal),
                  ground_velocity=ground_velocity(contact))
    out = {"captured": naturalness(model, problem.times, problem.q, contact=problem.phases, kind=kind,
                                   gravity=model.gravity, **common)}
    if base is not None:
        out["base"] = naturalness(model, base.times.detach(), base.q.detach(), contact=base.terms.balance.contact,
                                  reference_q=problem.q, kind=kind, gravity=model.gravity, **common)
    out["converted"] = naturalness(model, final.times.detach(), final.q.detach(),
                                   contact=final.terms.balance.contact, reference_q=problem.q, kind=result_kind,
                                   activations=so.activation, gravity=env.gravity, **common)
    return out
