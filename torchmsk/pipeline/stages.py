"""The stages of a run (Komura et al. 2001, §3): retarget the captured motion, convert it again
for an effect (by continuation in ``optim.effect_stages`` steps), or for fatigue repetitions.
Each is a function of typed inputs: the run config's records, the :class:`Problem`, a
:class:`~torchmsk.pipeline.checkpoint.Task` and the run's :class:`Checkpoint`."""
from __future__ import annotations

import copy
import dataclasses
import logging
import math
from dataclasses import dataclass

import torch

from ..dynamics.schedule import extend_stance, limit_heel_stance, shorten_stance
from ..dynamics.tool import PreparedMotion
from ..effects import Body, Fatigue, Outcome, World, blend
from ..metrics.bands import is_feasible
from ..optim.converter import Conversion, ConvertSettings
from ..optim.trajectory import BSplineTrajectory
from .checkpoint import Checkpoint, Task, evaluate
from .config import EffectContactConfig, OptimConfig
from .problem import Problem, ground_velocity

__all__ = ["convert", "retarget", "effect", "repetitions", "effect_contact", "static_optimization_of",
           "effect_metrics", "kick_metrics", "summary", "report_of", "Repetitions"]

_SIDE = {"right": 0, "left": 1}
log = logging.getLogger("torchmsk.convert")


def convert(task: Task, settings: ConvertSettings, ckpt: Checkpoint, key: str, *,
            trajectory: BSplineTrajectory | None = None) -> Conversion:
    """The conversion ``key`` of ``task`` from ``trajectory`` (None: fitted to the reference):
    restored if the checkpoint has it finished, continued if it has it in progress. With
    ``problem.paths`` (``optim.paths=polynomial``) the optimisation runs on the polynomial paths and
    the start and the result are evaluated on the exact ones, so every reported number is the
    exact model's."""
    problem = task.problem
    like = trajectory if trajectory is not None else BSplineTrajectory.fit(
        problem.times, task.q_ref, knot_spacing=task.knot_spacing)
    done = ckpt.restore(key, task, settings, like)
    if done is not None:
        return done
    trajectory = copy.deepcopy(trajectory) if trajectory is not None else None
    steps = settings.adam_steps + settings.lm_steps + settings.lbfgs_steps
    run = dict(knot_spacing=task.knot_spacing, label=key.replace("_", " "), resume=ckpt.partial(key),
               checkpoint=ckpt.progress(key))
    if problem.paths is None or not steps:
        conv = task.converter(settings).convert(problem.times, task.q_ref, task.q_ref, task.phases,
                                                task.footprints, trajectory=trajectory, **run)
    else:
        start = evaluate(task, settings, copy.deepcopy(like))
        surrogate = task.converter(settings, problem.paths).convert(
            problem.times, task.q_ref, task.q_ref, task.phases, task.footprints, trajectory=trajectory, **run)
        conv = evaluate(task, settings, surrogate.trajectory)
        conv.J_initial, conv.objective_initial = start.J_final, start.objective_final
        conv.iterations, conv.history = surrogate.iterations, surrogate.history
        conv.wall_s = surrogate.wall_s + start.wall_s + conv.wall_s
    ckpt.finish(key, conv)
    return conv


def retarget(problem: Problem, optim: OptimConfig, world: World, ckpt: Checkpoint) -> tuple[Task, Conversion]:
    """(1) The captured motion converted into one the model can perform (its own reference)."""
    task = Task(problem, Body(problem.model, problem.muscles), world, problem.q, problem.phases,
                problem.footprints, optim.knot_spacing)
    conv = convert(task, optim.settings, ckpt, "retarget")
    log.info("retarget: %s", summary(conv))
    return task, conv


def effect_contact(problem: Problem, cfg: EffectContactConfig, footprints: torch.Tensor,
                   shortening: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The contact schedule ``(T, K)`` and footprints ``(T, K, 3)`` of the conversions after an
    effect (``optim.effect_contact``; at its defaults: the captured schedule and ``footprints``).
    ``double_support_extension`` (s) keeps the trailing foot's last contact points on the ground
    that much longer after each captured lift-off (a steep ascent is walked with a longer double
    support; with ``extension_points: all`` every point's lift-off is delayed so);
    ``heel_stance_fraction`` (0..1) lifts the heel points after that fraction of each stance (toe
    support; 0: forefoot only); ``shortening`` (s, one of ``stance_shortening``) shortens
    ``stance_side``'s stances, the other foot covering (:func:`~torchmsk.dynamics.schedule.shorten_stance`)."""
    if cfg.identity:
        return problem.phases, footprints
    foot = problem.contact.foot
    phases = limit_heel_stance(problem.phases, problem.contact.names, foot, cfg.heel_stance_fraction)
    phases, footprints = extend_stance(phases, footprints, problem.times, foot, cfg.double_support_extension,
                                       ground_velocity(problem.contact), points=cfg.extension_points)
    phases, footprints = shorten_stance(phases, footprints, problem.times, foot, _SIDE[cfg.stance_side],
                                        shortening, ground_velocity(problem.contact))

    def double(p):
        return int((p[:, foot == 0].any(-1) & p[:, foot == 1].any(-1)).sum())

    def stance(p, f):
        return int(p[:, foot == f].any(-1).sum())
    log.info("effect contact schedule: double support %d -> %d frames (trailing toes held %.3g s longer), "
             "stance points %d -> %d (heels down for %.3g of each stance), stance frames right %d -> %d, "
             "left %d -> %d (%s stances %.3g s shorter)", double(problem.phases), double(phases),
             cfg.double_support_extension, int(problem.phases.sum()), int(phases.sum()), cfg.heel_stance_fraction,
             stance(problem.phases, 0), stance(phases, 0), stance(problem.phases, 1), stance(phases, 1),
             cfg.stance_side, shortening)
    return phases, footprints


def effect(base: Task, retargeted: Conversion, body: Body, world: World, optim: OptimConfig,
           ckpt: Checkpoint) -> tuple[Conversion, list[dict]]:
    """(3) The retargeted motion converted for the effect's ``body`` and ``world``, tracking it
    and keeping its footprints (or ``optim.effect_contact``'s schedule). With
    ``optim.effect_stages`` = n > 1 the effect is applied by continuation: converted at 1/n,
    2/n, ... of its strength (gravity turned, strengths and loads blended), each stage starting
    from the previous one — a strong effect (a 30° slope) from a motion made for none. The result
    reports J from the retargeted motion in the full effect, and the stages' iterations and time.

    With several ``optim.effect_contact.stance_shortening`` candidates the effect is converted on
    each candidate's schedule to convergence (without the early stop at the feasibility targets,
    so that the objectives compared are minima, not the first feasible points), and the feasible
    one with the lowest objective is kept (none feasible: the lowest objective); returns (that
    conversion, one row per candidate — empty with a single candidate)."""
    candidates = optim.effect_contact.stance_shortening
    if len(candidates) == 1:
        return _effect_on_schedule(base, retargeted, body, world, optim, optim.effect, ckpt, candidates[0],
                                   "effect"), []
    converged = dataclasses.replace(optim.effect, target_tau_ext_rms=-math.inf)   # never met: no early stop
    rows, results = [], []
    for c, shortening in enumerate(candidates):
        final = _effect_on_schedule(base, retargeted, body, world, optim, converged, ckpt, shortening,
                                    f"effect_stance_{c}")
        row = report_of(final)
        rows.append({"stance_shortening_s": shortening, "feasible": is_feasible(row), **row})
        results.append(final)
        log.info("stance shortening %.3g s: %s", shortening, summary(final))
    best = min(range(len(rows)), key=lambda c: (not rows[c]["feasible"], rows[c]["objective_final"]))
    for c, row in enumerate(rows):
        row["chosen"] = c == best
    log.info("effect: the schedule with the %s stance %.3g s shorter (objective %.4g)",
             optim.effect_contact.stance_side, candidates[best], rows[best]["objective_final"])
    return results[best], rows


def _effect_on_schedule(base: Task, retargeted: Conversion, body: Body, world: World, optim: OptimConfig,
                        s: ConvertSettings, ckpt: Checkpoint, shortening: float, name: str) -> Conversion:
    """:func:`effect` on one contact schedule (``shortening``) with settings ``s``; checkpoints
    under ``name``."""
    problem = base.problem
    q_ref = retargeted.q.detach()
    phases, foot = effect_contact(problem, optim.effect_contact,
                                  problem.contact.positions(retargeted.terms.kin).detach(), shortening)
    full = Task(problem, body, world, q_ref, phases, foot, optim.knot_spacing)
    start = evaluate(full, s, copy.deepcopy(retargeted.trajectory))
    traj, wall, iterations, history = retargeted.trajectory, start.wall_s, 0, []
    n = optim.effect_stages
    for k in range(1, n + 1):
        w, strength = blend(base.world, world, base.body.muscles.strength, body.muscles.strength, k / n)
        muscles = copy.deepcopy(body.muscles)
        muscles.strength.copy_(strength)
        task = dataclasses.replace(full, body=Body(body.model, muscles), world=w)
        final = convert(task, s, ckpt, name if n == 1 else f"{name}_stage_{k}", trajectory=traj)
        wall, iterations, history = wall + final.wall_s, iterations + final.iterations, history + final.history
        if k < n:
            log.info("effect stage %d/%d: %s", k, n, summary(final))
        traj = final.trajectory
    final.J_initial, final.objective_initial = start.J_final, start.objective_final
    final.wall_s, final.iterations, final.history = wall, iterations, history
    log.info("effect: %s", summary(final))
    return final


def static_optimization_of(conv: Conversion, body: Body, criterion: str = "crowninshield", actuators=()):
    """Static optimisation of a conversion's motion and torques (muscle forces, activations);
    ``actuators`` (the run's, :attr:`Problem.actuators`) beside SO's default reserves."""
    from ..dynamics.actuators import default_reserves
    from ..optim.static_opt import static_optimization
    times = conv.times.detach()
    prepared = PreparedMotion(times.cpu().numpy(), conv.q.detach(), conv.qd.detach(), conv.qdd.detach())
    with torch.no_grad():
        return static_optimization(body.model, prepared, conv.terms.tau.detach(), criterion=criterion,
                                   muscles=body.muscles,
                                   actuators=list(actuators) + default_reserves(body.model) if actuators else None)


@dataclass
class Repetitions:
    """A fatigue run's outcome: the last repetition and each repetition's report row
    ``{"repetition", report numbers, kick metrics, force scales, "fatigue": (M,)}``."""
    final: Conversion
    rows: list[dict]


def repetitions(base: Task, retargeted: Conversion, body: Body, world: World, fatigue: Fatigue,
                optim: OptimConfig, ckpt: Checkpoint, on_repetition=None) -> Repetitions:
    """Repetitions with fatigue (§8.1): rep 1 is the retargeted motion; after each repetition the
    muscle forces are predicted (static optimisation), their activations drive the fatigue state
    over the repetition (and the rest), the peak force is lowered (eq. 20) and the motion is
    converted again, starting from the previous repetition. ``on_repetition(rep, conv, so, rows)``
    is called after each one (outputs)."""
    from ..muscle.fatigue import make_fatigue
    problem, model = base.problem, base.problem.model
    fat = make_fatigue(fatigue.model, body.muscles.n_muscles).to(model.dtype)
    base_strength = body.muscles.strength.clone()
    s = optim.repetition
    task = Task(problem, body, world, retargeted.q.detach(), problem.phases,
                problem.contact.positions(retargeted.terms.kin).detach(), optim.knot_spacing)
    rows, state, conv, first = [], fat.initial_state(dtype=model.dtype), retargeted, 1
    for k in range(fatigue.repetitions, 0, -1):              # resume after the last finished rep
        done = ckpt.get(f"rep_{k:03d}_fatigue")
        if done is not None:
            state, rows, first = done["fatigue_state"], done["rows"], k + 1
            body.muscles.strength.copy_(done["strength"])
            if k > 1:
                task.body.muscles.strength.copy_(done["strength_converted"])
                conv = ckpt.restore(f"rep_{k:03d}", task, s, retargeted.trajectory)
                body.muscles.strength.copy_(done["strength"])
            break
    from tqdm import tqdm
    for rep in tqdm(range(first, fatigue.repetitions + 1), desc="fatigue", unit="rep", initial=first - 1,
                    total=fatigue.repetitions, disable=not s.progress):
        strength_converted = body.muscles.strength.clone()
        if rep > 1:
            conv = convert(task, s, ckpt, f"rep_{rep:03d}", trajectory=conv.trajectory)
        so = static_optimization_of(conv, body, fatigue.criterion, base.problem.actuators)
        times = conv.times.detach()
        with torch.no_grad():
            a = so.activation.clamp(0.0, 1.0)
            state = fat.integrate(state, times - times[0], a)[-1]     # carried into the next rep
            if fatigue.rest > 0:
                state = fat.rest(state, fatigue.rest)
            scale = fat.force_scale(state)
        row = {"repetition": rep, **report_of(conv), **kick_metrics(problem, conv),
               "mean_force_scale": float(scale.mean()), "min_force_scale": float(scale.min()),
               "fatigue": (1.0 - scale).tolist()}
        rows.append(row)
        if on_repetition is not None:
            on_repetition(rep, conv, so, rows)
        body.muscles.strength.copy_(base_strength * scale)
        ckpt.put(f"rep_{rep:03d}_fatigue", {"fatigue_state": state, "rows": rows,
                                            "strength": body.muscles.strength.clone(),
                                            "strength_converted": strength_converted})
        log.info("repetition %d: %s; kick height %.3f m, trunk sway %.2f deg, mean force scale %.3f",
                 rep, summary(conv), row["kick_height_m"], row.get("trunk_sway_deg", float("nan")),
                 row["mean_force_scale"])
    return Repetitions(conv, rows)


def kick_metrics(problem: Problem, conv: Conversion) -> dict:
    """Kick height: highest kicking-toe point above the ground; trunk sway: RMS angle (deg) of the
    torso about its mean orientation over the repetition."""
    model, c = problem.model, problem.contact
    x = c.positions(conv.terms.kin)
    h = c.plane.height(x)                                              # (T, K)
    right, left = h[:, c.foot == 0].max(), h[:, c.foot == 1].max()
    side = 0 if right >= left else 1
    out = {"kicking_side": "right" if side == 0 else "left",
           "kick_height_m": float(h[:, c.foot == side].max())}
    if "torso" in model.body_index:
        R = conv.terms.kin.R[:, model.body_index["torso"]]
        U, _, Vt = torch.linalg.svd(R.mean(0))
        rel = (U @ Vt).transpose(-1, -2) @ R
        angle = torch.arccos(((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
        out["trunk_sway_deg"] = float(angle.pow(2).mean().sqrt() * 180 / math.pi)
    return out


def effect_metrics(effects, base: Outcome, result: Outcome) -> dict:
    """Each effect's measurable change against the unmodified conversion ``base``."""
    out = {}
    for e in effects:
        m = e.metrics(base, result)
        if m:
            out[e.name] = m
    return out


def summary(conv: Conversion) -> str:
    m = conv.metrics
    return (f"J {conv.J_initial:.4g} -> {conv.J_final:.4g}, tau_ext RMS {m['tau_ext_rms']:.3g} N m, "
            f"balance RMS {m['balance_rms']:.3g} N m, ZMP inside {100 * m['zmp_inside_fraction']:.1f}%, "
            f"{conv.iterations} iterations, {conv.wall_s:.1f} s")


def report_of(conv: Conversion) -> dict:
    m = conv.metrics
    return {"J_initial": conv.J_initial, "J_final": conv.J_final,
            "objective_initial": conv.objective_initial, "objective_final": conv.objective_final,
            "tau_ext_rms": m["tau_ext_rms"], "tau_ext_max": m["tau_ext_max"],
            "balance_rms": m["balance_rms"], "zmp_inside_fraction": m["zmp_inside_fraction"],
            "force_residual_rms": m["force_residual_rms"], "iterations": conv.iterations,
            "wall_s": conv.wall_s, "end_time": float(conv.trajectory.tf.detach())}
