"""The problem of a run, built once: model, muscles, the ideal actuators beside them, captured
motion, its ground contact and (``optim.paths=polynomial``) the muscle-path surrogate used inside
the optimisation.

A motion given as captured markers (``motion.markers`` and/or ``motion.ik_setup``) goes through
the library's own tools, as ``torchmsk scale`` and ``torchmsk ik`` run them: an optional ScaleTool
setup (``motion.scale_setup``, :func:`torchmsk.optim.scale_tool.scale` on ``model.file``; the
scaled model is the run's), then :func:`torchmsk.optim.ik.run_ik` with the IK setup's marker and
coordinate tasks over ``motion.start``..``motion.end`` (default: the setup's ``<time_range>``;
the setup's ``<model_file>`` is not used, ``model.*`` says the model). Every input file, and the
IK setup's markers against the trial, are checked before any work; against the model once it is
built. With a run directory the scaled model (``model_scaled.osim``) and the IK result
(``ik.mot``) are written into it, and ``report.json`` gets their summaries (``scale``, ``ik``)."""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..dynamics.actuators import Actuator, check_actuators, from_model, read_actuators
from ..dynamics.contact import ContactPoint, GroundContact
from ..errors import ConfigError, DataNotFoundError, ModelError, MotionError
from ..io.motion import read_motion, write_motion
from ..io.trc import read_markers
from ..model.coordinates import motion_coordinates
from ..model.model import load_model
from ..muscle.hill import HillMuscles
from ..optim.feasibility import actuated_coordinates, bounded_actuators, unmuscled_actuators
from .config import ActuatorConfig, ContactConfig, MotionConfig, RunConfig, parse_config

__all__ = ["Problem", "load_problem", "load_motion", "load_actuators", "contact_points", "ground_velocity",
           "actuator_report", "MarkerMotion", "read_marker_motion", "build_model", "solve_marker_motion",
           "read_plates", "check_plates", "plate_phases"]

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
    # what report.json says of the model's scaling and the motion's IK ("scale", "ik"; a marker motion)
    sources: dict = dataclasses.field(default_factory=dict)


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


def load_motion(model, motion: MotionConfig, ik=None, window: tuple[float | None, float | None] | None = None
                ) -> tuple[np.ndarray, torch.Tensor]:
    """The configured motion on the model: times ``(T,)`` and coordinates ``(T, n_q)``. A marker
    motion's come from its :class:`~torchmsk.optim.ik.IKResult` ``ik`` (solved on a margin around
    ``window``, the (start, end) s it is cut to after the low-pass filter, as a ``.mot`` is)."""
    if ik is not None:
        times, q = ik.time, ik.q.detach().cpu().numpy()
    elif motion.file:
        mot = read_motion(motion.file)
        times, q = mot.time, motion_coordinates(mot, model).cpu().numpy()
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
    if ik is None:
        window = (motion.start, motion.end) if motion.file else None
    start, end = window or (None, None)
    if start is not None or end is not None:
        lo = -np.inf if start is None else start - 1e-9
        hi = np.inf if end is None else end + 1e-9
        keep = (times >= lo) & (times <= hi)
        if not keep.any():
            raise MotionError(f"{motion.file or motion.markers or motion.ik_setup}: no frames in [{start}, {end}] "
                              f"(motion.start, motion.end; the motion covers {times[0]:g}..{times[-1]:g} s)")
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


def actuator_report(actuators: list[Actuator], so=None) -> list[dict]:
    """What report.json says of each actuator: name, type, what it drives, force bounds; with a
    static optimisation ``so`` of the motion, the RMS and peak magnitude of its force over the
    frames (N·m for coordinate and torque actuators, N for point actuators; ``forces.sto`` has
    them per frame)."""
    out = []
    column = {n: k for k, n in enumerate(so.actuator_names)} if so is not None else {}
    for a in actuators:
        on = {"coordinate": a.coordinate} if a.type == "CoordinateActuator" else {"body": a.body}
        row = {"name": a.name, "type": a.type, **on, "min": a.min_control * a.optimal_force,
               "max": a.max_control * a.optimal_force}
        if a.name in column:
            f = so.actuator_force[..., column[a.name]].detach()
            row.update(force_rms=float(f.square().mean().sqrt()), force_max_abs=float(f.abs().max()))
        out.append(row)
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


# ---- a motion given as captured markers: scale, then IK --------------------------------------------
@dataclass
class MarkerMotion:
    """A marker motion's inputs, read and checked against each other before any work: the trial
    ``data`` (m, Y up), the IK ``setup`` (None: every marker the model and the trial share, weight
    1), the ``window`` (start, end) s of the motion (None: not cut), the ``time_range`` IK solves
    (the window and a margin, None: the whole trial) and the ``coordinates`` motion of
    ``from_file`` coordinate tasks."""
    data: object
    setup: object = None
    window: tuple[float | None, float | None] | None = None
    time_range: tuple[float, float] | None = None
    coordinates: object = None


def _existing(cfg: RunConfig) -> dict[str, str]:
    """The input files of the scaling and marker-motion keys, resolved (paths or data keys); one
    ConfigError naming every key whose file is missing (``model.file`` and a ``.mot`` / BVH motion
    are read, and refused, where they are loaded)."""
    from ..data import resolve
    keys = {"model.scaleset": cfg.model.scaleset, "model.markerset": cfg.model.markerset,
            "motion.markers": cfg.motion.markers, "motion.ik_setup": cfg.motion.ik_setup,
            "motion.scale_setup": cfg.motion.scale_setup, "motion.external_loads": cfg.motion.external_loads}
    files, problems = {}, []
    for key, value in keys.items():
        if value is None:
            continue
        try:
            files[key] = str(resolve(value))
        except DataNotFoundError as e:
            problems.append(f"{key}={value!r}: {e}")
    if problems:
        raise ConfigError("input files not found:\n  - " + "\n  - ".join(problems))
    return files


def read_marker_motion(motion: MotionConfig, files: dict[str, str]) -> MarkerMotion:
    """The marker trial, the IK setup and the time range of a marker motion (``files``: the
    resolved input files). The IK setup's marker file and time range give way to
    ``motion.markers`` and ``motion.start``/``motion.end``.

    Raises:
        ConfigError for a file that is not an IK setup or names no (existing) marker file;
        MotionError for IK marker tasks the trial lacks, or a window outside the trial.
    """
    from ..io.ik_setup import read_ik_setup
    setup = read_ik_setup(files["motion.ik_setup"]) if "motion.ik_setup" in files else None
    marker_file = files.get("motion.markers")
    if marker_file is None:
        if setup.marker_file is None or not Path(setup.marker_file).is_file():
            named = "names none" if setup.marker_file is None else f"names {setup.marker_file}, which does not exist"
            raise ConfigError(f"motion.ik_setup={motion.ik_setup!r}: its <marker_file> {named}; give "
                              f"motion.markers=FILE.trc|.c3d")
        marker_file = setup.marker_file
    if not str(marker_file).lower().endswith((".trc", ".c3d")):
        raise ConfigError(f"motion.markers={marker_file!r}: expected a .trc or .c3d marker file")
    data = read_markers(marker_file)
    if setup is not None:
        absent = [n for n, w in setup.marker_weights.items() if w > 0 and n not in data.names]
        if absent:
            raise MotionError(f"{setup.file}: IK marker tasks {absent} name markers that {data.file} does not "
                              f"have; set their <apply> to false or use the trial the setup was written for")
    lo, hi = setup.time_range if setup is not None else (-math.inf, math.inf)
    lo = motion.start if motion.start is not None else lo
    hi = motion.end if motion.end is not None else hi
    window = time_range = None
    if math.isfinite(lo) or math.isfinite(hi):
        t = data.time
        if lo > t[-1] + 1e-9 or hi < t[0] - 1e-9:
            raise MotionError(f"{data.file}: no frames in [{lo:g}, {hi:g}] (motion.start, motion.end or the IK "
                              f"setup's <time_range>; the trial covers {t[0]:g}..{t[-1]:g} s)")
        window = (lo if math.isfinite(lo) else None, hi if math.isfinite(hi) else None)
        # IK solves a margin of one period of the low-pass cutoff on either side of the window (inside
        # the trial), so that the filter's ends fall outside it, as a .mot's filtered whole take does
        # (Rajagopal walk 0.8-1.2 s, captured: J 3406 filtered on the window alone, 281.8 with the margin,
        # 282.3 with the whole trial)
        margin = 1.0 / motion.lowpass if motion.lowpass else 0.0
        time_range = (max(lo - margin, float(t[0])), min(hi + margin, float(t[-1])))
    coordinates = None
    if setup is not None and any(c.value_type == "from_file" and c.weight > 0 for c in setup.coordinate_tasks):
        if setup.coordinate_file is None or not Path(setup.coordinate_file).is_file():
            raise ConfigError(f"{setup.file}: IK coordinate tasks take values from_file, but its "
                              f"<coordinate_file> {setup.coordinate_file or 'names none'} does not exist")
        coordinates = read_motion(setup.coordinate_file)
    return MarkerMotion(data, setup, window, time_range, coordinates)


def build_model(cfg: RunConfig, files: dict[str, str], dtype: torch.dtype, run_dir: Path | None = None):
    """The run's model: ``model.file``, scaled by ``motion.scale_setup`` (OpenSim's ScaleTool on
    ``model.file`` as the generic model, with the setup's static trial and mass) or by
    ``model.scaleset`` / ``model.markerset`` (as ``torchmsk ik --scale-set/--marker-set``).
    A changed model is written to ``run_dir/model_scaled.osim`` (with a run directory).

    Returns:
        (model, model_key: the file that holds the run's model, scale report or None)
    """
    m = cfg.model
    out = run_dir / "model_scaled.osim" if run_dir is not None else None
    if cfg.motion.scale_setup:
        from ..data import resolve
        from ..io.scale_setup import read_scale_setup
        from ..optim.scale_tool import scale
        setup = read_scale_setup(files["motion.scale_setup"])
        named = Path(setup.model_file) if setup.model_file is not None else None
        if named is not None and named.is_file() and named.resolve() != Path(resolve(m.file)).resolve():
            log.warning("motion.scale_setup names the generic model %s; scaling model.file=%s instead (model.* is "
                        "the generic model: pass model.file=%s for the setup's)", setup.model_file, m.file,
                        setup.model_file)
        result = scale(setup, model=m.file, skip=list(m.skip), dtype=dtype, out=out)
        errors = list(result.marker_errors.values())
        report = {"setup": files["motion.scale_setup"], "generic_model": result.model_file,
                  "static_trials": result.static_files, "mass": result.mass, "factors": result.factors,
                  "static_marker_error_rms": math.sqrt(sum(e * e for e in errors) / len(errors)) if errors else None,
                  "markers_placed": len(result.moved_markers), "markers_deleted": result.deleted_markers,
                  "model_file": str(out) if out is not None else None}
        log.info("scaled %s with %s: %.2f kg%s", result.model_file, files["motion.scale_setup"], result.mass,
                 f"; static pose marker error RMS {1e3 * report['static_marker_error_rms']:.1f} mm"
                 if errors else "")
        return result.model, str(out or m.file), report
    model = load_model(m.file, skip=list(m.skip), dtype=dtype)
    if not (m.scaleset or m.markerset):
        return model, str(m.file), None
    from ..io.ik_setup import read_marker_set, read_scale_set
    from ..optim.scale import scale_model
    markers = read_marker_set(files["model.markerset"], model.body_names) if m.markerset else None
    factors = read_scale_set(files["model.scaleset"]) if m.scaleset else {}
    model = scale_model(model, factors, markers=markers)
    if out is not None:
        from ..io.osim_writer import write_scaled_osim
        write_scaled_osim(model.spec, out, scales=factors, source=model.spec.file)
    report = {"scaleset": files.get("model.scaleset"), "markerset": files.get("model.markerset"),
              "generic_model": model.spec.file, "model_file": str(out) if out is not None else None}
    return model, str(out or m.file), report


def solve_marker_motion(model, markers: MarkerMotion):
    """Inverse kinematics of a marker motion on the run's model, as ``torchmsk ik --setup``
    solves it (:func:`~torchmsk.optim.ik.run_ik`, its defaults); frames the visible markers cannot
    determine are interpolated over gaps of up to 10 frames (``torchmsk ik --undetermined
    interpolate``: counted in the report, with a warning), longer gaps refused. Returns the
    :class:`~torchmsk.optim.ik.IKResult`.

    Raises:
        ModelError naming the IK setup and the markers / coordinates the model lacks (before the
        solve); MotionError naming the frames no marker data determine.
    """
    from ..io.ik_setup import check_against_model
    from ..optim.ik import run_ik
    from ..optim.ik.determinacy import describe_frames
    setup = markers.setup
    if setup is not None:
        check_against_model(setup, model)
    result = run_ik(model, markers.data, setup.marker_weights if setup else None,
                    setup.coordinate_tasks if setup else (), coordinate_data=markers.coordinates,
                    time_range=markers.time_range, undetermined="interpolate")
    time = np.asarray(result.time, float)
    left = np.nonzero(~np.isfinite(result.q.detach().cpu().numpy()).all(-1))[0]
    if len(left):
        raise MotionError(f"{markers.data.file}: IK cannot determine the pose in {describe_frames(left, time)} "
                          f"(too few visible markers, gaps longer than 10 frames); choose motion.start / "
                          f"motion.end around them")
    filled = np.nonzero(result.status == "interpolated")[0]
    if len(filled):
        log.warning("IK of %s: %s interpolated (too few visible markers to determine the pose)",
                    markers.data.file, describe_frames(filled, time))
    s = result.summary()
    log.info("IK of %s: %d frames, marker error RMS %.1f mm mean, max %.1f mm", markers.data.file, s["frames"],
             1e3 * s["rms_mean"], 1e3 * s["max"])
    return result


def _ik_report(markers: MarkerMotion, result, out: Path | None) -> dict:
    s = result.summary()
    return {"markers": markers.data.file, "setup": markers.setup.file if markers.setup else None,
            "time_range": [float(result.time[0]), float(result.time[-1])], "frames": s["frames"],
            "marker_names": list(result.marker_names),
            "marker_error_rms": s["rms_mean"], "marker_error_max": s["max"],   # m, over the solved frames
            "status": {k: s[k] for k in ("solved", "interpolated", "undetermined", "suspect", "not_converged")},
            "motion_file": str(out) if out is not None else None}


def load_problem(cfg, run_dir: str | Path | None = None) -> Problem:
    """Model, muscles, captured motion and its ground contact, from a run config (a
    :class:`RunConfig`, or a mapping :func:`parse_config` takes). The input files are checked
    first (a marker motion's trial against its IK setup too), the effects' names against the model
    right after it is built (before the motion's inverse kinematics). With ``run_dir`` a scaled
    model and a marker motion's IK are written there (``model_scaled.osim``, ``ik.mot``)."""
    cfg = cfg if isinstance(cfg, RunConfig) else parse_config(cfg)
    dtype = {"float64": torch.float64, "float32": torch.float32}[cfg.dtype]
    m = cfg.model
    run_dir = Path(run_dir) if run_dir is not None else None
    files = _existing(cfg)
    markers = read_marker_motion(cfg.motion, files) if (cfg.motion.markers or cfg.motion.ik_setup) else None
    plates = read_plates(cfg.motion, files)
    model, model_key, scaled = build_model(cfg, files, dtype, run_dir)
    cfg.check(model)
    sources = {"scale": scaled} if scaled is not None else {}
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
    if plates is not None:
        check_plates(plates, model, contact)
    ik = None
    if markers is not None:
        ik = solve_marker_motion(model, markers)
        out = run_dir / "ik.mot" if run_dir is not None else None
        if out is not None:
            write_motion(out, model, ik.time, ik.q, in_degrees=True, name="ik")
        sources["ik"] = _ik_report(markers, ik, out)
    times, q = load_motion(model, cfg.motion, ik, markers.window if markers is not None else None)
    x = contact.positions(model.kinematics(q))
    if c.ground_height is None:
        contact.fit_plane_height(x)
    else:
        contact.plane.point.copy_(c.ground_height * contact.plane.normal)
    if plates is None:
        phases = contact.phases_from_motion(x, times)
    else:
        phases = plate_phases(model, contact, plates, x, q, times, c.force_threshold)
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
    return Problem(model, muscles, contact, times, q, phases, x.detach(), model_key, paths, actuators, sources)


def read_plates(motion: MotionConfig, files: dict[str, str]):
    """The trial's force plates (``motion.external_loads``: an OpenSim ExternalLoads .xml and the
    GRF .mot it names), or None. Read before any work: ConfigError for a file that is not such an
    XML; MotionError for a window (``motion.start``/``end``) outside the plates' data."""
    if not motion.external_loads:
        return None
    from ..io.external_loads import read_external_loads
    file = files["motion.external_loads"]
    if not file.lower().endswith(".xml"):
        raise ConfigError(f"motion.external_loads={motion.external_loads!r}: give the OpenSim ExternalLoads .xml "
                          f"that applies the trial's ground reactions (it names the GRF .mot as <datafile> and "
                          f"the foot body each force acts on), not the data file itself")
    try:
        plates = read_external_loads(file)
    except ModelError as e:
        raise ConfigError(f"motion.external_loads={motion.external_loads!r}: {e}") from None
    if not plates.forces:
        raise ConfigError(f"motion.external_loads={motion.external_loads!r}: {file} applies no ExternalForce")
    window = [t for t in (motion.start, motion.end) if t is not None]
    if window:
        plates.check_covers(np.asarray(window, float))
    return plates


def check_plates(plates, model, contact: GroundContact) -> None:
    """Each force of the plates on a body of the model that carries contact points (ModelError /
    ConfigError naming the file, the force and the body), before the motion's inverse kinematics."""
    feet = {contact.body_names[b] for b in contact.body.tolist()}
    for f in plates.forces:
        if f.body not in model.body_index:
            raise ModelError(f"{plates.file}: ExternalForce {f.name!r} acts on body {f.body!r}, which model "
                             f"{model.spec.name!r} does not have")
        if f.body not in feet:
            raise ConfigError(f"{plates.file}: ExternalForce {f.name!r} acts on body {f.body!r}, which carries no "
                              f"contact points (they are on {', '.join(sorted(feet))}): the plates say when a "
                              f"foot is down; apply them to a foot body, or add its points in contact.points")


def plate_phases(model, contact: GroundContact, plates, x: torch.Tensor, q: torch.Tensor, times: np.ndarray,
                 threshold: float) -> torch.Tensor:
    """Contact ``(T, K)`` from the trial's force plates at the motion's ``times (T,)``
    (:meth:`GroundContact.phases_from_loads`: a foot is down where its plate pushes more than
    ``threshold`` N, its lowest points down); the ground velocity estimated from the points down."""
    from ..dynamics.loads import measured_body_loads
    loads = measured_body_loads(model, plates, times, q=q, dtype=x.dtype, device=x.device)
    phases = contact.phases_from_loads(x, loads, threshold, times)
    h = contact.plane.height(x.detach())
    loaded = phases.any(-1)
    for f, side in enumerate(("right", "left")):
        own = phases[:, contact.foot == f].any(-1)
        if not bool(own.any()):
            continue
        lowest = torch.where(contact.foot == f, h, torch.full_like(h, math.inf)).amin(-1)[own]
        log.info("%s foot down on its plate in %d of %d frames; its lowest point %.1f..%.1f mm above the ground "
                 "there", side, int(own.sum()), len(times), 1e3 * float(lowest.min()), 1e3 * float(lowest.max()))
        if float(lowest.max()) > 2 * contact.height_threshold:
            log.warning("the model's %s foot is up to %.0f mm above the ground where its plate says it is down: "
                        "is the model the subject's size (scale it), are the markers placed on it?",
                        side, 1e3 * float(lowest.max()))
    log.info("force plates %s: %d flight frames (no foot down) of %d", plates.data.file, int((~loaded).sum()),
             len(times))
    return phases


def ground_velocity(contact: GroundContact) -> list[float]:
    """The ground surface's velocity the run used (given, or estimated: a treadmill's belt)."""
    v = contact.ground_velocity if contact.ground_velocity is not None else contact.estimated_ground_velocity
    return [0.0, 0.0, 0.0] if v is None else [float(x) for x in v]
