"""The problem of a run, built once: model, muscles, the ideal actuators beside them, captured
motion, its ground contact and (``optim.paths=polynomial``) the muscle-path surrogate used inside
the optimisation."""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np
import torch

from ..dynamics.actuators import Actuator, check_actuators, from_model, read_actuators
from ..dynamics.contact import ContactPoint, GroundContact
from ..errors import ConfigError, MotionError
from ..io.motion import read_motion
from ..model.model import load_model
from ..muscle.hill import HillMuscles
from ..optim.feasibility import actuated_coordinates, bounded_actuators, unmuscled_actuators
from .config import ActuatorConfig, ContactConfig, MotionConfig, RunConfig, parse_config

__all__ = ["Problem", "load_problem", "load_motion", "load_actuators", "contact_points", "ground_velocity",
           "actuator_report"]

log = logging.getLogger("torchmsk.convert")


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
    # ideal actuators sharing the QP with the muscles, infinite controls bounded (none on gait2392)
    actuators: list = dataclasses.field(default_factory=list)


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


def load_motion(model, motion: MotionConfig) -> tuple[np.ndarray, torch.Tensor]:
    """The configured motion on the model: times ``(T,)`` and coordinates ``(T, n_q)``."""
    if motion.file:
        mot = read_motion(motion.file)
        times, q = mot.time, mot.to_model(model).cpu().numpy()
    else:  # the captured-motion path: BVH joint centres as virtual markers, inverse kinematics
        from ..io.bvh import read_bvh, read_bvh_map
        from ..optim.ik import run_bvh_ik
        data = read_bvh(motion.bvh)
        t = data.time
        keep = np.ones(len(t), bool)
        keep[0] = False                     # CMU conversions start with the rest (T-) pose
        if motion.start is not None:
            keep &= t >= motion.start - 1e-9
        if motion.end is not None:
            keep &= t <= motion.end + 1e-9
        if not keep.any():
            raise MotionError(f"{motion.bvh}: no frames in [{motion.start}, {motion.end}] (motion.start, motion.end)")
        first = int(np.argmax(keep))
        data.motion = data.motion[keep]
        # a frame the BVH points cannot determine would flow on as NaN: refuse, naming it
        result = run_bvh_ik(model, data, read_bvh_map(motion.map), undetermined="error")
        times = t[first] + np.arange(data.n_frames) * data.frame_time
        q = result.q.detach().cpu().numpy()
    times, q = _uniform(np.asarray(times, float), np.asarray(q, float), motion.fps)
    if motion.lowpass:  # captured coordinates are noisy: OpenSim's zero-lag filter,
        from ..dynamics.filtering import lowpass_opensim  # on the whole take, before windowing
        q = lowpass_opensim(times, q, motion.lowpass)
    if motion.file and (motion.start is not None or motion.end is not None):
        lo = -np.inf if motion.start is None else motion.start - 1e-9
        hi = np.inf if motion.end is None else motion.end + 1e-9
        keep = (times >= lo) & (times <= hi)
        if not keep.any():
            raise MotionError(f"{motion.file}: no frames in [{motion.start}, {motion.end}] (motion.start, "
                              f"motion.end; the motion covers {times[0]:g}..{times[-1]:g} s)")
        times, q = times[keep], q[keep]
    return times, model.enforce_couplers(torch.as_tensor(q, dtype=model.dtype, device=model.device))


def load_actuators(model, cfg: ActuatorConfig) -> list[Actuator]:
    """The ``model.actuators`` of a run: the model's own (``own``), those of the actuator files
    (``files``), then a ±``unmuscled`` N·m CoordinateActuator on each actuated coordinate no muscle
    crosses and none of those drives; infinite controls bounded at ±``max_torque``
    (:func:`~torchmsk.optim.feasibility.bounded_actuators`). Checked against the model (ConfigError
    naming the file and actuator)."""
    acts = from_model(model) if cfg.own else []
    for k, f in enumerate(cfg.files):
        try:
            acts += read_actuators(f)
        except FileNotFoundError:
            raise ConfigError(f"model.actuators.files[{k}]={f!r}: no such file") from None
    check_actuators(model, acts)
    if cfg.unmuscled is not None:
        acts += unmuscled_actuators(model, cfg.unmuscled, acts)
    acts = bounded_actuators(acts, cfg.max_torque)
    actuated = {model.coordinate_names[i] for i in actuated_coordinates(model)}
    for a in acts:
        if a.type == "CoordinateActuator" and a.coordinate not in actuated and not bool(
                model.dependent[model.coordinate_index[a.coordinate]]):
            log.info("actuator %s drives %s, which is not actuated (locked or the root's): it changes nothing",
                     a.name, a.coordinate)
    return acts


def actuator_report(actuators: list[Actuator]) -> list[dict]:
    """What report.json says of each actuator: name, type, what it drives, force bounds."""
    out = []
    for a in actuators:
        on = {"coordinate": a.coordinate} if a.type == "CoordinateActuator" else {"body": a.body}
        out.append({"name": a.name, "type": a.type, **on, "min": a.min_control * a.optimal_force,
                    "max": a.max_control * a.optimal_force})
    return out


def contact_points(model, cfg: ContactConfig) -> list[ContactPoint] | None:
    """``contact.points`` as contact points (None: the model's Delp-style feet), named
    ``<body>_<k>``; a body the model lacks is a ConfigError naming the entry."""
    if not cfg.points:
        return None
    out = []
    for k, p in enumerate(cfg.points):
        if p.body not in model.body_index:
            raise ConfigError(f"contact.points[{k}].body={p.body!r}: model {model.spec.name!r} has no such body "
                              f"(its bodies: {', '.join(model.body_names)})")
        out.append(ContactPoint(f"{p.body}_{k}", p.body, tuple(p.location), p.foot))
    return out


def load_problem(cfg) -> Problem:
    """Model, muscles, captured motion and its ground contact, from a run config (a
    :class:`RunConfig`, or a mapping :func:`parse_config` takes). The effects' names are checked
    against the model right after it loads (before the motion's inverse kinematics)."""
    cfg = cfg if isinstance(cfg, RunConfig) else parse_config(cfg)
    dtype = {"float64": torch.float64, "float32": torch.float32}[cfg.dtype]
    m = cfg.model
    model = load_model(m.file, skip=list(m.skip), dtype=dtype)
    cfg.check(model)
    muscles = HillMuscles(model.spec.muscles, family=m.muscle.family, tendon=m.muscle.tendon,
                          passive=m.muscle.passive).to(dtype)
    actuators = load_actuators(model, m.actuators)
    if actuators:
        log.info("actuators beside the muscles: %s", "; ".join(
            f"{a.name} ({a.type} {a.coordinate or a.body}, {a.min_control * a.optimal_force:g}.."
            f"{a.max_control * a.optimal_force:g})" for a in actuators))
    c = cfg.contact
    contact = GroundContact(model, points=contact_points(model, c), split=c.split, margin=c.margin,
                            height_threshold=c.height_threshold, speed_threshold=c.speed_threshold).to(dtype)
    times, q = load_motion(model, cfg.motion)
    x = contact.positions(model.kinematics(q))
    if c.ground_height is None:
        contact.fit_plane_height(x)
    else:
        contact.plane.point.copy_(c.ground_height * contact.plane.normal)
    phases = contact.phases_from_motion(x, times)
    if not bool(phases.any()):
        raise MotionError("the captured motion never touches the ground (no contact phases found); "
                          "check contact.height_threshold / contact.ground_height")
    paths = None
    if cfg.optim.paths == "polynomial":
        from ..model.polynomial_paths import PolynomialPaths
        paths = PolynomialPaths.fit(model, around=q)
        w = paths.worst
        log.info("polynomial muscle paths inside the optimisation (held-out worst RMS: length %.2f mm, "
                 "moment arm %.2f mm); reports use the exact paths", 1e3 * w["length_rms"],
                 1e3 * w["moment_arm_rms"])
    return Problem(model, muscles, contact, times, q, phases, x.detach(), str(m.file), paths, actuators)


def ground_velocity(contact: GroundContact) -> list[float]:
    """The ground surface's velocity the run used (given, or estimated: a treadmill's belt)."""
    v = contact.ground_velocity if contact.ground_velocity is not None else contact.estimated_ground_velocity
    return [0.0, 0.0, 0.0] if v is None else [float(x) for x in v]
