"""The paper's pipeline as one run (Komura et al. 2001, §3): (1) retarget the captured motion to
one the musculoskeletal model can perform; (2) apply an effect (fatigue, injury, slope, spring,
gravity, or several); (3) convert again from (1). ``torchmsk convert`` calls :func:`run` with its
Hydra config; scripts can call it with any mapping of the same shape.

A run writes its directory atomically (see :mod:`torchmsk.render.rundir` for the contract the
renderer reads): the captured, reference and converted motions (OpenSim ``.mot``), muscle
activations and forces (``.sto``, static optimisation of the converted motion), the ground
reactions it needs (GRF ``.mot`` + ``ExternalLoads`` ``.xml``), ``ground.json``,
``residuals.sto``, ``history.csv``, ``report.json``, and ``checkpoint.pt``: an interrupted run
(e.g. fatigue over 50 repetitions) resumes after the last finished stage or repetition, with the
same result as an uninterrupted run.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .dynamics.contact import GroundContact, extend_stance, limit_heel_stance
from .dynamics.tool import PreparedMotion
from .effects import World, apply_effects, blend, effect_list
from .errors import ConfigError, MotionError
from .io.grf import write_ground_reactions
from .io.motion import read_motion, write_motion
from .io.storage import atomic_write_text, write_storage
from .model.model import load_model
from .muscle.hill import HillMuscles
from .optim.converter import Conversion, ConvertSettings, MotionConverter
from .optim.feasibility import Feasibility, actuated_coordinates
from .optim.trajectory import BSplineTrajectory

__all__ = ["run", "Problem", "load_problem", "SETTINGS_KEYS"]

log = logging.getLogger("torchmsk.convert")
SETTINGS_KEYS = set(ConvertSettings.__dataclass_fields__)
_PIPELINE_OPTIM = {"knot_spacing", "effect", "repetition", "effect_stages", "paths", "effect_contact"}
_EFFECT_CONTACT = {"double_support_extension": 0.0, "extension_points": "last", "heel_stance_fraction": 1.0}


def _plain(cfg) -> dict:
    """A Hydra/OmegaConf node (or mapping) as plain Python containers."""
    try:
        from omegaconf import OmegaConf
        if OmegaConf.is_config(cfg):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:
        pass
    return json.loads(json.dumps(cfg))


# ---- the problem: model, muscles, motion, contact ------------------------------------------------
@dataclass
class Problem:
    model: object
    muscles: HillMuscles
    contact: GroundContact
    times: np.ndarray            # (T,)
    q: torch.Tensor              # (T, n_q) captured coordinates
    phases: torch.Tensor         # (T, K) contact of the contact points (from the capture)
    footprints: torch.Tensor     # (T, K, 3) captured contact point positions
    model_key: str
    paths: object = None         # PolynomialPaths used inside the optimisation (None: exact paths)


def _uniform(times: np.ndarray, q: np.ndarray, fps: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Resample to ``fps`` (or to the mean rate, if the file's time stamps are not uniform) with
    cubic interpolation."""
    from scipy.interpolate import CubicSpline
    steps = np.diff(times)
    if fps is None and steps.max() - steps.min() <= 1e-6 * steps.mean():
        return times, q
    rate = fps or 1.0 / steps.mean()
    n = int(math.floor((times[-1] - times[0]) * rate + 1e-9)) + 1
    t = times[0] + np.arange(n) / rate
    return t, CubicSpline(times, q, axis=0)(t)


def load_motion(model, motion_cfg: Mapping) -> tuple[np.ndarray, torch.Tensor]:
    """The configured motion on the model: times ``(T,)`` and coordinates ``(T, n_q)``."""
    file, bvh = motion_cfg.get("file"), motion_cfg.get("bvh")
    if bool(file) == bool(bvh):
        raise ConfigError("motion: give exactly one of motion.file (.mot/.sto) or motion.bvh")
    if file:
        mot = read_motion(file)
        times, q = mot.time, mot.to_model(model).cpu().numpy()
    else:  # the captured-motion path: BVH joint centres as virtual markers, inverse kinematics
        from .io.bvh import read_bvh, read_bvh_map
        from .optim.ik import run_bvh_ik
        if not motion_cfg.get("map"):
            raise ConfigError("motion.bvh needs motion.map (a BVH map name, e.g. cmu_poser_to_gait2392)")
        data = read_bvh(bvh)
        t = data.time
        keep = np.ones(len(t), bool)
        keep[0] = False                     # CMU conversions start with the rest (T-) pose
        if motion_cfg.get("start") is not None:
            keep &= t >= float(motion_cfg["start"]) - 1e-9
        if motion_cfg.get("end") is not None:
            keep &= t <= float(motion_cfg["end"]) + 1e-9
        if not keep.any():
            raise MotionError(f"{bvh}: no frames in [{motion_cfg.get('start')}, {motion_cfg.get('end')}]")
        first = int(np.argmax(keep))
        data.motion = data.motion[keep]
        result = run_bvh_ik(model, data, read_bvh_map(motion_cfg["map"]))
        times = t[first] + np.arange(data.n_frames) * data.frame_time
        q = result.q.detach().cpu().numpy()
    times, q = _uniform(np.asarray(times, float), np.asarray(q, float), motion_cfg.get("fps"))
    if motion_cfg.get("lowpass"):  # captured coordinates are noisy: OpenSim's zero-lag filter,
        from .dynamics.filtering import lowpass_opensim  # on the whole take, before windowing
        q = lowpass_opensim(times, q, float(motion_cfg["lowpass"]))
    if file and (motion_cfg.get("start") is not None or motion_cfg.get("end") is not None):
        lo = -np.inf if motion_cfg.get("start") is None else float(motion_cfg["start"]) - 1e-9
        hi = np.inf if motion_cfg.get("end") is None else float(motion_cfg["end"]) + 1e-9
        keep = (times >= lo) & (times <= hi)
        if not keep.any():
            raise MotionError(f"{file}: no frames in [{motion_cfg.get('start')}, {motion_cfg.get('end')}] "
                              f"(the motion covers {times[0]:g}..{times[-1]:g} s)")
        times, q = times[keep], q[keep]
    return times, model.enforce_couplers(torch.as_tensor(q, dtype=model.dtype, device=model.device))


def load_problem(cfg: Mapping) -> Problem:
    """Model, muscles, captured motion and its ground contact, from a run config."""
    mcfg = cfg["model"]
    dtype = {"float64": torch.float64, "float32": torch.float32}.get(cfg.get("dtype", "float64"))
    if dtype is None:
        raise ConfigError(f"dtype must be float64 or float32, got {cfg.get('dtype')!r}")
    model = load_model(mcfg["file"], skip=mcfg.get("skip") or [], dtype=dtype)
    mus = mcfg.get("muscle") or {}
    unknown = set(mus) - {"family", "tendon", "passive"}
    if unknown:
        raise ConfigError(f"model.muscle has unknown keys {sorted(unknown)}; it takes family, tendon, passive")
    muscles = HillMuscles(model.spec.muscles, family=mus.get("family", "degroote2016"),
                          tendon=mus.get("tendon", "elastic"), passive=bool(mus.get("passive", True))).to(dtype)
    times, q = load_motion(model, cfg["motion"])
    c = cfg.get("contact") or {}
    contact = GroundContact(model, split=c.get("split", "zmp"), margin=float(c.get("margin", 0.02)),
                            height_threshold=float(c.get("height_threshold", 0.04)),
                            speed_threshold=float(c.get("speed_threshold", 0.6))).to(dtype)
    kin = model.kinematics(q)
    x = contact.positions(kin)
    height = c.get("ground_height", "auto")
    if height in (None, "auto"):
        contact.fit_plane_height(x)
    else:
        contact.plane.point.copy_(float(height) * contact.plane.normal)
    phases = contact.phases_from_motion(x, times)
    if not bool(phases.any()):
        raise MotionError("the captured motion never touches the ground (no contact phases found); "
                          "check contact.height_threshold / ground_height")
    return Problem(model, muscles, contact, times, q, phases, x.detach(), str(mcfg["file"]))


def _ground_velocity(contact: GroundContact) -> list[float]:
    """The ground surface's velocity the run used (given, or estimated: a treadmill's belt)."""
    v = contact.ground_velocity if contact.ground_velocity is not None else contact.estimated_ground_velocity
    return [0.0, 0.0, 0.0] if v is None else [float(x) for x in v]


# ---- effect metrics ------------------------------------------------------------------------------
def _coordinate_range_deg(model, q, name) -> float:
    v = q[:, model.coordinate_index[name]]
    return float((v.max() - v.min()) * 180.0 / math.pi)


def _kick_metrics(problem: Problem, conv: Conversion) -> dict:
    """Kick height: highest kicking-toe point above the ground; trunk sway: RMS angle (deg) of the
    torso about its mean orientation over the repetition."""
    model, c = problem.model, problem.contact
    kin = conv.terms.kin
    x = c.positions(kin)
    h = c.plane.height(x)                                              # (T, K)
    right, left = h[:, c.foot == 0].max(), h[:, c.foot == 1].max()
    side = 0 if right >= left else 1
    out = {"kicking_side": "right" if side == 0 else "left",
           "kick_height_m": float(h[:, c.foot == side].max())}
    if "torso" in model.body_index:
        R = kin.R[:, model.body_index["torso"]]
        U, _, Vt = torch.linalg.svd(R.mean(0))
        mean = U @ Vt
        rel = mean.transpose(-1, -2) @ R
        angle = torch.arccos(((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
        out["trunk_sway_deg"] = float(angle.pow(2).mean().sqrt() * 180 / math.pi)
    return out


def effect_metrics(problem: Problem, effects: list[dict], base: Conversion, final: Conversion) -> dict:
    """Each effect's measurable change against the unmodified conversion ``base``."""
    model = problem.model
    out: dict = {}
    names = {e["name"] for e in effects}
    knee = model.coordinate_index.get("knee_angle_r")
    if "injury" in names:   # the contact schedule is the captured one: the gait changes in its joints
        out["injury"] = {
            f"{n}_range_deg": {"base": _coordinate_range_deg(model, base.q, n),
                               "effect": _coordinate_range_deg(model, final.q, n)}
            for n in ("hip_flexion_r", "knee_angle_r", "ankle_angle_r", "hip_flexion_l", "knee_angle_l",
                      "ankle_angle_l") if n in model.coordinate_index}
        if knee is not None:  # knee_angle is negative in flexion: a positive moment extends
            out["injury"]["peak_right_knee_extension_moment_Nm"] = {
                "base": float(base.terms.tau[:, knee].max()), "effect": float(final.terms.tau[:, knee].max())}
    if names & {"slope", "gravity"}:
        out["slope" if "slope" in names else "gravity"] = {
            f"{n}_range_deg": {"base": _coordinate_range_deg(model, base.q, n),
                               "effect": _coordinate_range_deg(model, final.q, n)}
            for n in ("hip_flexion_r", "ankle_angle_r", "hip_flexion_l", "ankle_angle_l")
            if n in model.coordinate_index}
    if "spring" in names:
        out["spring"] = {"min_attachment_height_m": {
            "base": _spring_point_min_height(problem, base, effects),
            "effect": _spring_point_min_height(problem, final, effects)}}
    return out


def _spring_point_min_height(problem: Problem, conv: Conversion, effects: list[dict]) -> float:
    e = [e for e in effects if e["name"] == "spring"][0]
    model = problem.model
    b = model.body_index[e.get("body", "talus_r")]
    pt = torch.as_tensor(e.get("point", [0, 0, 0]), dtype=model.dtype)
    kin = conv.terms.kin
    x = (kin.R[:, b] @ pt) + kin.p[:, b]
    return float(problem.contact.plane.height(x).min())


# ---- outputs --------------------------------------------------------------------------------------
def _ground_frames(problem: Problem, conv: Conversion):
    from .render.rundir import GroundFrame
    from scipy.spatial import ConvexHull
    b = conv.terms.balance
    frames = []
    contact = b.contact.cpu().numpy()
    pts = b.points.detach().cpu().numpy()
    zmp = b.zmp.detach().cpu().numpy()
    lp, lf = b.loads.point.detach().cpu().numpy(), b.loads.force.detach().cpu().numpy()
    s = b.s.detach().norm(dim=-1).cpu().numpy()
    plane = problem.contact.plane
    for t in range(len(contact)):
        c = pts[t][contact[t]]
        poly = c
        if len(c) >= 3:
            uv = plane.to_plane(torch.as_tensor(c)).numpy()
            try:
                poly = c[ConvexHull(uv).vertices]
            except Exception:  # collinear points: the segment itself
                poly = c
        frames.append(GroundFrame(c, poly, zmp[t] if contact[t].any() else None, lp[t], lf[t], float(s[t])))
    return frames


def write_conversion(folder: Path, problem: Problem, conv: Conversion, *, name: str = "converted",
                     criterion: str = "crowninshield", muscles: HillMuscles | None = None,
                     activations=None) -> dict:
    """The converted motion and what it needs: motion, activations/forces (static optimisation),
    ground reactions, ground.json, residuals. Returns the activations ``(T, M)``."""
    from .optim.static_opt import static_optimization
    from .render.rundir import write_ground_json
    model = problem.model
    folder.mkdir(parents=True, exist_ok=True)
    times = conv.times.detach().cpu().numpy()
    write_motion(folder / f"motion_{name}.mot", model, times, conv.q)
    if activations is None:
        prepared = PreparedMotion(times, conv.q.detach(), conv.qd.detach(), conv.qdd.detach())
        with torch.no_grad():
            so = static_optimization(model, prepared, conv.terms.tau.detach(), criterion=criterion,
                                     muscles=muscles)
        activations = so.activation
        labels = so.muscle_names + so.actuator_names
        write_storage(folder / "activations.sto", times, labels,
                      torch.cat([so.activation, so.controls], -1).cpu().numpy(), name="Activations")
        write_storage(folder / "forces.sto", times, labels,
                      torch.cat([so.force, so.actuator_force], -1).cpu().numpy(), name="Forces")
    write_ground_reactions(folder / "grf.mot", folder / "grf.xml", times, model,
                           conv.terms.balance.loads, ["right", "left"])
    write_ground_json(folder / "ground.json", times, _ground_frames(problem, conv),
                      contact_points=problem.contact.names, contact=conv.terms.balance.contact.cpu().numpy())
    from .cli.inverse_dynamics import coordinate_force_labels
    write_storage(folder / "torques.sto", times, coordinate_force_labels(model),
                  conv.terms.tau.detach().cpu().numpy(), name="Inverse Dynamics Generalized Forces")
    act = actuated_coordinates(model)
    cols = [model.coordinate_names[i] for i in act] + ["balance_x", "balance_y", "balance_z"]
    write_storage(folder / "residuals.sto", times, cols,
                  torch.cat([conv.terms.tau_ext.detach(), conv.terms.balance.s.detach()], -1).cpu().numpy(),
                  name="Residuals")
    keys = ["objective", "J", "tau_ext_rms", "balance_rms", "zmp_inside_fraction"]
    lines = ["iteration,stage," + ",".join(keys)]
    lines += [f"{h['iteration']},{h['stage']}," + ",".join(f"{h[k]:.6g}" for k in keys) for h in conv.history]
    atomic_write_text(folder / "history.csv", "\n".join(lines) + "\n")
    return activations


def _summary(conv: Conversion) -> str:
    m = conv.metrics
    return (f"J {conv.J_initial:.4g} -> {conv.J_final:.4g}, tau_ext RMS {m['tau_ext_rms']:.3g} N m, "
            f"balance RMS {m['balance_rms']:.3g} N m, ZMP inside {100 * m['zmp_inside_fraction']:.1f}%, "
            f"{conv.iterations} iterations, {conv.wall_s:.1f} s")


def _report(conv: Conversion) -> dict:
    m = conv.metrics
    return {"J_initial": conv.J_initial, "J_final": conv.J_final,
            "objective_initial": conv.objective_initial, "objective_final": conv.objective_final,
            "tau_ext_rms": m["tau_ext_rms"], "tau_ext_max": m["tau_ext_max"],
            "balance_rms": m["balance_rms"], "zmp_inside_fraction": m["zmp_inside_fraction"],
            "force_residual_rms": m["force_residual_rms"], "iterations": conv.iterations,
            "wall_s": conv.wall_s, "end_time": float(conv.trajectory.tf.detach())}


# ---- checkpoint -------------------------------------------------------------------------------------
def _config_hash(cfg: dict) -> str:
    keep = {k: v for k, v in cfg.items() if k not in ("render", "resume", "threads", "hydra")}
    keep["optim"] = {k: v for k, v in (keep.get("optim") or {}).items() if k != "progress"}
    # options added later hash only when set: runs checkpointed before them still resume
    if all(v is None or v == _EFFECT_CONTACT[k] for k, v in (keep["optim"].get("effect_contact") or {}).items()
           if k in _EFFECT_CONTACT):
        keep["optim"].pop("effect_contact", None)
    for group in [keep["optim"]] + [keep["optim"].get(g) for g in ("effect", "repetition")]:
        for key in ("friction_coefficient", "lean_weight", "lean_start_steps"):
            if isinstance(group, dict) and group.get(key) in (None, 0, 0.0):
                group.pop(key, None)
    return hashlib.sha256(json.dumps(keep, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Checkpoint:
    """``RUN_DIR/checkpoint.pt``: finished stages' trajectories and the fatigue state, written
    atomically after every stage or repetition."""

    def __init__(self, path: Path, config_hash: str, resume: bool):
        self.path, self.hash = path, config_hash
        self.state: dict = {"config": config_hash, "stages": {}}
        if resume and path.exists():
            state = torch.load(path, weights_only=False)
            if state.get("config") != config_hash:
                raise ConfigError(f"{path} was written by a run with a different configuration; "
                                  f"use another run directory or resume=false")
            self.state = state
            log.info("resuming from %s (stages done: %s)", path, ", ".join(state["stages"]))

    def get(self, key: str):
        return self.state["stages"].get(key)

    def put(self, key: str, value) -> None:
        self.state["stages"][key] = value
        tmp = self.path.with_suffix(".pt.tmp")
        torch.save(self.state, tmp)
        os.replace(tmp, self.path)


def _trajectory_state(conv: Conversion) -> dict:
    return {"state_dict": {k: v.detach().cpu() for k, v in conv.trajectory.state_dict().items()},
            "t0": conv.trajectory.t0, "report": _report(conv)}


def _restore_trajectory(state: dict, like: BSplineTrajectory) -> BSplineTrajectory:
    traj = copy.deepcopy(like)
    traj.load_state_dict(state["state_dict"])
    return traj


# ---- the run ----------------------------------------------------------------------------------------
def _settings(optim: Mapping, stage: str | None = None) -> ConvertSettings:
    """The converter's settings from the ``optim`` group; ``stage`` (``effect`` or
    ``repetition``) applies that sub-group's overrides (e.g. ``optim.repetition.lm_steps``)."""
    unknown = set(optim) - SETTINGS_KEYS - _PIPELINE_OPTIM
    if unknown:
        raise ConfigError(f"optim has unknown keys {sorted(unknown)}")
    values = {k: v for k, v in optim.items() if k in SETTINGS_KEYS}
    for name in ("effect", "repetition"):
        bad = set(optim.get(name) or {}) - SETTINGS_KEYS
        if bad:
            raise ConfigError(f"optim.{name} has unknown keys {sorted(bad)}; it takes the optim settings "
                              f"({', '.join(sorted(SETTINGS_KEYS))})")
    if stage is not None:
        values.update({k: v for k, v in (optim.get(stage) or {}).items() if v is not None})
    return ConvertSettings(**values)


def _convert(problem, muscles, world, settings, q_init, q_ref, footprints, knot_spacing,
             trajectory=None, label="convert"):
    """Convert; with ``problem.paths`` (``optim.paths=polynomial``) the optimisation runs on the
    polynomial paths and the start and the result are then evaluated on the exact ones, so every
    reported number is the exact model's."""
    def convert(paths, s, traj):
        feas = Feasibility(problem.model, muscles, problem.contact, gravity=world.gravity,
                           loads=world.loads, paths=paths)
        return MotionConverter(feas, s).convert(problem.times, q_init, q_ref, problem.phases, footprints,
                                                knot_spacing=knot_spacing, trajectory=traj, label=label)

    if problem.paths is None or not (settings.adam_steps or settings.lm_steps or settings.lbfgs_steps):
        return convert(None, settings, trajectory)
    start = convert(None, _no_steps(settings), copy.deepcopy(trajectory) if trajectory is not None
                    else BSplineTrajectory.fit(problem.times, q_init, knot_spacing=knot_spacing))
    conv = convert(problem.paths, settings, trajectory)
    final = convert(None, _no_steps(settings), conv.trajectory)
    final.J_initial, final.objective_initial = start.J_final, start.objective_final
    final.iterations, final.wall_s = conv.iterations, conv.wall_s + start.wall_s + final.wall_s
    final.history = conv.history
    return final


def _no_steps(settings: ConvertSettings) -> ConvertSettings:
    """The settings with every optimiser stage off: a conversion that only evaluates."""
    s = copy.copy(settings)
    s.adam_steps = s.lm_steps = s.lbfgs_steps = 0
    s.progress = False
    return s


def _evaluate(problem, muscles, world, settings, trajectory) -> Conversion:
    """A finished stage restored from a checkpoint: its terms recomputed (no optimisation)."""
    q = trajectory()[0].detach()
    return _convert(problem, muscles, world, _no_steps(settings), q, q, problem.footprints, 0.05,
                    trajectory=trajectory)


def run(cfg, run_dir: str | os.PathLike) -> dict:
    """Run the pipeline of a config (the ``torchmsk convert`` Hydra config) into ``run_dir``."""
    t_start = time.perf_counter()
    cfg = _plain(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    effects = effect_list(cfg.get("effect") or {"name": "none"})
    optim = dict(cfg.get("optim") or {})
    knot_spacing = float(optim.get("knot_spacing", 0.05))
    settings = _settings(optim)
    ckpt = Checkpoint(run_dir / "checkpoint.pt", _config_hash(cfg), bool(cfg.get("resume", True)))
    problem = load_problem(cfg)
    model = problem.model
    paths = optim.get("paths", "exact")
    if paths == "polynomial":
        from .model.polynomial_paths import PolynomialPaths
        problem.paths = PolynomialPaths.fit(model, around=problem.q)
        w = problem.paths.worst
        log.info("polynomial muscle paths inside the optimisation (held-out worst RMS: length %.2f mm, "
                 "moment arm %.2f mm); reports use the exact paths", 1e3 * w["length_rms"],
                 1e3 * w["moment_arm_rms"])
    elif paths != "exact":
        raise ConfigError(f"optim.paths={paths!r}; choose exact or polynomial")
    base_world = World(model.gravity.clone())
    write_motion(run_dir / "motion_captured.mot", model, problem.times, problem.q)

    # (1) retarget the captured motion
    done = ckpt.get("retarget")
    log.info("%s: %d frames, %.2f s; %d contact points; effects: %s", problem.model_key,
             len(problem.times), problem.times[-1] - problem.times[0], problem.phases.shape[1],
             ", ".join(e["name"] for e in effects) or "none")
    if done is None:
        retarget = _convert(problem, problem.muscles, base_world, settings, problem.q, problem.q,
                            problem.footprints, knot_spacing, label="retarget")
        ckpt.put("retarget", _trajectory_state(retarget))
        log.info("retarget: %s", _summary(retarget))
    else:
        like = BSplineTrajectory.fit(problem.times, problem.q, knot_spacing=knot_spacing)
        retarget = _evaluate(problem, problem.muscles, base_world, settings,
                             _restore_trajectory(done, like))
        retarget.J_initial, retarget.wall_s = done["report"]["J_initial"], done["report"]["wall_s"]
        retarget.iterations = done["report"]["iterations"]
    report = {"model": problem.model_key, "motion": {k: cfg["motion"].get(k) for k in ("file", "bvh", "start", "end")},
              "frames": len(problem.times), "effects": effects, "retarget": _report(retarget)}
    final, reference, world, muscles = retarget, None, base_world, problem.muscles

    # (2) apply the effects, (3) convert again from (1)
    fatigue = [e for e in effects if e["name"] == "fatigue"]
    if effects:
        muscles = copy.deepcopy(problem.muscles)
        world = World(model.gravity.clone())
        report["effect_applied"] = apply_effects(effects, model, muscles, world,
                                                 kin0=model.kinematics(problem.q[:1]),
                                                 plane=problem.contact.plane)
        q_ref = retarget.q.detach()
        foot = problem.contact.positions(retarget.terms.kin).detach()
        reference = retarget
        if fatigue:
            final, report["fatigue"] = _fatigue(problem, muscles, world, optim, settings, retarget,
                                                fatigue[0], ckpt, run_dir, knot_spacing, foot)
        else:
            final = _effect(problem, muscles, world, base_world, optim, retarget, q_ref, foot,
                            knot_spacing, ckpt)
        report["effect"] = _report(final)
        report["effect_metrics"] = effect_metrics(problem, effects, retarget, final)

    # outputs: the reference ("original") and the converted motion
    crit = (fatigue[0].get("criterion", "crowninshield") if fatigue else "crowninshield")
    write_conversion(run_dir, problem, final, muscles=muscles, criterion=crit)
    if reference is None:
        write_motion(run_dir / "motion_original.mot", model, problem.times, problem.q)
    else:
        write_motion(run_dir / "motion_original.mot", model, reference.times.detach().cpu().numpy(),
                     reference.q)
    from .render.rundir import write_run_json
    g0 = model.gravity.tolist()
    labels = ({"original": "captured", "converted": "feasible"} if reference is None else
              {"original": "feasible", "converted": ", ".join(e["name"] for e in effects)})
    write_run_json(run_dir, problem.model_key, effect=_plain(cfg.get("effect")) or {"name": "none"},
                   gravity=world.gravity.tolist(), gravity_original=g0, labels=labels,
                   ground_height=float(problem.contact.plane.point @ problem.contact.plane.normal),
                   ground_velocity=_ground_velocity(problem.contact),
                   title=f"{Path(problem.model_key).stem}: {labels['converted']}")
    summary = _report(final)
    report.update({k: summary[k] for k in ("J_initial", "J_final", "tau_ext_rms", "tau_ext_max",
                                           "balance_rms", "zmp_inside_fraction", "iterations")})
    report["J_initial"] = report["retarget"]["J_initial"] if reference is None else summary["J_initial"]
    report.setdefault("effect_metrics", {})
    report["wall_s"] = time.perf_counter() - t_start
    atomic_write_text(run_dir / "report.json", json.dumps(report, indent=2, default=float) + "\n")
    log.info("done in %.1f s: %s", report["wall_s"], run_dir)
    rcfg = cfg.get("render") or {}
    if rcfg.get("enabled"):
        from .render.video import render_from_config
        report["rendered"] = [str(p) for p in render_from_config(run_dir, rcfg)]
    return report


def _effect(problem, muscles, world, base_world, optim, retarget, q_ref, foot, knot_spacing, ckpt):
    """Convert the retargeted motion for the effect's body and world. With
    ``optim.effect_stages`` = n > 1 the effect is applied by continuation: converted at 1/n, 2/n,
    ... of its strength (gravity turned, strengths and loads blended), each stage starting from
    the previous one — a strong effect (a 30° slope) from a motion made for none."""
    s = _settings(optim, "effect")
    stages = int(optim.get("effect_stages", 1))
    if stages < 1:
        raise ConfigError(f"optim.effect_stages must be >= 1, got {stages}")
    problem, foot = _effect_contact(problem, optim, foot)
    done = ckpt.get("effect")
    if done is not None:
        final = _evaluate(problem, muscles, world, s, _restore_trajectory(done, retarget.trajectory))
        final.J_initial, final.objective_initial = done["J_initial"], done["objective_initial"]
        final.wall_s, final.iterations = done["report"]["wall_s"], done["report"]["iterations"]
        return final
    start = _evaluate(problem, muscles, world, s, copy.deepcopy(retarget.trajectory))
    traj, wall, iterations = copy.deepcopy(retarget.trajectory), start.wall_s, 0
    for k in range(1, stages + 1):
        key = f"effect_stage_{k}"
        if k < stages and ckpt.get(key) is not None:
            traj = _restore_trajectory(ckpt.get(key), retarget.trajectory)
            wall += ckpt.get(key)["report"]["wall_s"]
            iterations += ckpt.get(key)["report"]["iterations"]
            continue
        w, strength = blend(base_world, world, problem.muscles.strength, muscles.strength, k / stages)
        m = copy.deepcopy(muscles)
        m.strength.copy_(strength)
        final = _convert(problem, m, w, s, q_ref, q_ref, foot, knot_spacing, trajectory=traj,
                         label="effect" if stages == 1 else f"effect {k}/{stages}")
        wall, iterations = wall + final.wall_s, iterations + final.iterations
        if k < stages:
            ckpt.put(key, _trajectory_state(final))
            log.info("effect stage %d/%d: %s", k, stages, _summary(final))
        traj = copy.deepcopy(final.trajectory)
    final.J_initial, final.objective_initial = start.J_final, start.objective_final
    final.wall_s, final.iterations = wall, iterations
    ckpt.put("effect", {**_trajectory_state(final), "J_initial": final.J_initial,
                        "objective_initial": final.objective_initial})
    log.info("effect: %s", _summary(final))
    return final


def _effect_contact(problem: Problem, optim: Mapping, footprints: torch.Tensor) -> tuple[Problem, torch.Tensor]:
    """The contact schedule and footprints of the conversion after an effect
    (``optim.effect_contact``; default: the captured ones). ``double_support_extension`` (s)
    keeps the trailing foot's last contact points on the ground that much longer after each
    captured lift-off (a steep ascent is walked with a longer double support; with
    ``extension_points: all`` every point's lift-off is delayed so);
    ``heel_stance_fraction`` (0..1) lifts the heel points after that fraction of each stance (toe
    support; 0: forefoot only)."""
    cfg = dict(optim.get("effect_contact") or {})
    unknown = set(cfg) - set(_EFFECT_CONTACT)
    if unknown:
        raise ConfigError(f"optim.effect_contact has unknown keys {sorted(unknown)}; it takes "
                          f"{sorted(_EFFECT_CONTACT)}")
    cfg = {**_EFFECT_CONTACT, **{k: v for k, v in cfg.items() if v is not None}}
    ext, heel = float(cfg["double_support_extension"]), float(cfg["heel_stance_fraction"])
    if ext == 0.0 and heel == 1.0:
        return problem, footprints
    foot = problem.contact.foot
    phases = limit_heel_stance(problem.phases, problem.contact.names, foot, heel)
    phases, footprints = extend_stance(phases, footprints, problem.times, foot, ext,
                                       _ground_velocity(problem.contact), points=str(cfg["extension_points"]))
    def double(p):
        return int((p[:, foot == 0].any(-1) & p[:, foot == 1].any(-1)).sum())
    log.info("effect contact schedule: double support %d -> %d frames (trailing toes held %.3g s longer), "
             "stance points %d -> %d (heels down for %.3g of each stance)", double(problem.phases),
             double(phases), ext, int(problem.phases.sum()), int(phases.sum()), heel)
    return dataclasses.replace(problem, phases=phases), footprints


def _fatigue(problem, muscles, world, optim, settings, retarget, effect, ckpt, run_dir, knot_spacing, foot):
    """Repetitions with fatigue (§8.1): rep 1 is the retargeted motion; after each repetition the
    muscle forces are predicted (static optimisation), their activations drive the fatigue state
    over the repetition (and the rest), the peak force is lowered (eq. 20) and the motion is
    converted again, starting from the previous repetition."""
    from .muscle.fatigue import make_fatigue
    from .optim.static_opt import static_optimization
    model = problem.model
    n = int(effect.get("repetitions", 50))
    rest = float(effect.get("rest", 0.0))
    crit = effect.get("criterion", "crowninshield")
    save = set(int(s) for s in (effect.get("save") or [1, n]))
    fat = make_fatigue(effect.get("model", "giat"), muscles.n_muscles).to(model.dtype)
    base_strength = muscles.strength.clone()
    s = _settings(optim, "repetition")
    rows, lines = [], []
    state = fat.initial_state(dtype=model.dtype)
    conv, start = retarget, 1
    for k in range(n, 0, -1):                                  # resume after the last finished rep
        done = ckpt.get(f"rep_{k:03d}")
        if done is not None:
            state, rows, start = done["fatigue_state"], done["rows"], k + 1
            muscles.strength.copy_(done["strength"])
            conv = _evaluate(problem, muscles, world, s, _restore_trajectory(done, retarget.trajectory))
            break
    from tqdm import tqdm
    for rep in tqdm(range(start, n + 1), desc="fatigue", unit="rep", initial=start - 1, total=n,
                    disable=not settings.progress):
        if rep > 1:
            conv = _convert(problem, muscles, world, s, retarget.q.detach(), retarget.q.detach(), foot,
                            knot_spacing, trajectory=copy.deepcopy(conv.trajectory), label=f"rep {rep}")
        times = conv.times.detach()
        prepared = PreparedMotion(times.cpu().numpy(), conv.q.detach(), conv.qd.detach(), conv.qdd.detach())
        with torch.no_grad():
            so = static_optimization(model, prepared, conv.terms.tau.detach(), criterion=crit, muscles=muscles)
            a = so.activation.clamp(0.0, 1.0)
            state = fat.integrate(state, times - times[0], a)[-1]     # carried into the next rep
            if rest > 0:
                state = fat.rest(state, rest)
            scale = fat.force_scale(state)
        row = {"repetition": rep, **_report(conv), **_kick_metrics(problem, conv),
               "mean_force_scale": float(scale.mean()), "min_force_scale": float(scale.min()),
               "fatigue": (1.0 - scale).tolist()}
        rows.append(row)
        if rep in save or rep == n:
            folder = run_dir / "repetitions" / f"rep_{rep:03d}"
            write_conversion(folder, problem, conv, activations=a, muscles=muscles)
            write_storage(folder / "activations.sto", prepared.time, so.muscle_names, a.cpu().numpy(),
                          name="Activations")
        muscles.strength.copy_(base_strength * scale)
        ckpt.put(f"rep_{rep:03d}", {**_trajectory_state(conv), "fatigue_state": state, "rows": rows,
                                    "strength": muscles.strength.clone()})
        log.info("repetition %d: %s; kick height %.3f m, trunk sway %.2f deg, mean force scale %.3f",
                 rep, _summary(conv), row["kick_height_m"], row.get("trunk_sway_deg", float("nan")),
                 row["mean_force_scale"])
        keys = [k for k in row if k not in ("repetition", "fatigue")]
        lines = ["repetition," + ",".join(keys)]
        lines += [f"{r['repetition']}," + ",".join(str(r[k]) for k in keys) for r in rows]
        atomic_write_text(run_dir / "repetitions" / "repetitions.csv", "\n".join(lines) + "\n")
        write_storage(run_dir / "repetitions" / "fatigue.sto", [r["repetition"] for r in rows],
                      muscles.names, np.array([r["fatigue"] for r in rows]), name="Fatigue")
    return conv, [{k: v for k, v in r.items() if k != "fatigue"} for r in rows]
