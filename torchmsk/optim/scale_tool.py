"""OpenSim's ScaleTool: a generic model scaled to a subject from a static trial (``torchmsk scale``).

:func:`scale` runs a ScaleTool setup (:func:`torchmsk.io.scale_setup.read_scale_setup`) the way
``ScaleTool::run`` (OpenSim 4.6) does:

1. **GenericModelMaker** — load the generic model; the marker set file's markers replace the
   model's markers of the same name and add the others (``Model::updateMarkerSet``).
2. **ModelScaler** — per ``scaling_order``: ``measurements`` (marker-pair distances in the static
   trial over the model's at the default pose, :func:`~torchmsk.optim.scale.measurement_scale_factors`)
   and ``manualScale`` (the setup's ScaleSet); then ``Model::scale`` with the subject's mass
   (:func:`~torchmsk.optim.scale.scale_model`: bodies, frames, paths, wrap objects, markers, and
   the muscles' optimal fibre and tendon slack lengths by their default-pose length ratio).
3. **MarkerPlacer** — the static trial averaged over its ``time_range`` (one frame); model markers
   the trial does not have are deleted (``Model::deleteUnusedMarkers``); inverse kinematics of that
   frame with the placer's IK tasks (only markers with an applied task are tracked); then every
   marker that is not ``fixed`` is moved onto its experimental position, expressed in its frame at
   that pose (``MarkerPlacer::moveModelMarkersToPose``).

Stricter than OpenSim, before any work starts: a file the setup names that does not exist, a
marker that a measurement or an IK task names and the trial or the model lacks, and a missing
(NaN) sample of a used marker inside the time range are errors naming the setup, the element and
the file (OpenSim drops such a measurement, leaving its bodies unscaled, or such a marker, with a
log line). As OpenSim, a placer ``max_marker_movement`` > 0 (in the trial's units) warns about
markers that move more than that over the averaged frames.
"""
from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError, ModelError, MotionError
from ..io.scale_setup import MarkerPlacerSetup, ScaleSetup, read_scale_setup
from ..io.trc import MarkerData
from .scale import frame_range, measurement_scale_factors, replace_markers, scale_model

__all__ = ["scale", "ScaleResult"]


@dataclass
class ScaleResult:
    """What :func:`scale` made: the scaled ``model`` with its placed markers, the applied
    ``factors`` per body, the placer's ``static_pose`` ``(n_q,)`` at ``static_time`` s and its
    per-marker IK errors (m; None / empty without a MarkerPlacer), the markers moved and deleted,
    and the files used."""
    model: object
    factors: dict[str, tuple[float, float, float]]
    mass: float
    static_pose: torch.Tensor | None = None
    static_time: float = math.nan
    marker_errors: dict[str, float] = field(default_factory=dict)
    moved_markers: list[str] = field(default_factory=list)
    deleted_markers: list[str] = field(default_factory=list)
    setup: ScaleSetup | None = None
    model_file: str = ""
    static_files: list[str] = field(default_factory=list)
    out: str | None = None


def _existing(setup: ScaleSetup, model: str | None, static: str | None) -> dict[str, str]:
    """The files to read, flags over the setup; one ConfigError naming every problem at once."""
    from ..data import resolve
    from ..errors import DataNotFoundError
    problems, files = [], {}

    def need(key: str, given: str | None, named: str | None, element: str, flag: str) -> None:
        if given is not None:       # a flag: a path or a data key
            try:
                files[key] = os.fspath(resolve(given))
            except DataNotFoundError as e:
                problems.append(f"{flag.split(' ')[0]} {given}: {e}")
        elif named is None:
            problems.append(f"{element} names no file (pass {flag})")
        elif not Path(named).is_file():
            problems.append(f"{element} names {named}, which does not exist (pass {flag})")
        else:
            files[key] = named

    need("model", model, setup.model_file, "<GenericModelMaker><model_file>", "--model / model=")
    if setup.marker_set_file is not None:
        need("marker_set", None, setup.marker_set_file, "<GenericModelMaker><marker_set_file>",
             "a setup naming an existing file")
    scaler, placer = setup.scaler, setup.placer
    if scaler is not None and "measurements" in scaler.scaling_order and scaler.measurements:
        need("scaler_trial", static, scaler.marker_file, "<ModelScaler><marker_file>",
             "--static / static=")
    if placer is not None:
        need("placer_trial", static, placer.marker_file, "<MarkerPlacer><marker_file>",
             "--static / static=")
        if not any(w > 0 for w in placer.tasks.marker_weights.values()):
            problems.append("<MarkerPlacer><IKTaskSet> has no applied IKMarkerTask with a weight "
                            "> 0, so no marker can be tracked to place the markers (add the "
                            "marker tasks, or set the MarkerPlacer's <apply> to false)")
        if placer.coordinate_file is not None:
            need("coordinates", None, placer.coordinate_file, "<MarkerPlacer><coordinate_file>",
                 "a setup naming an existing file")
    if scaler is None and placer is None:
        problems.append("neither a <ModelScaler> nor a <MarkerPlacer> is applied: nothing to do")
    if problems:
        raise ConfigError(f"{setup.file}: ScaleTool setup {setup.name!r} cannot run as written:\n  - "
                          + "\n  - ".join(problems))
    return files


def _placer_rows(data: MarkerData, placer: MarkerPlacerSetup) -> tuple[np.ndarray, np.ndarray, float]:
    """OpenSim's two averages of the static trial: the IK's (``TimeSeriesTable::averageRow``, the
    rows inside the time range clamped to the data) and the placement's (``averageFrames`` over
    :func:`frame_range`). Returns both frame masks and the start time."""
    t = data.time
    t0, t1 = max(placer.time_range[0], float(t[0])), min(placer.time_range[1], float(t[-1]))
    if not t1 > t0:
        raise ConfigError(f"{placer.where}: <time_range> {placer.time_range} leaves no interval "
                          f"inside {data.file} ({t[0]:g}..{t[-1]:g} s); the placer averages the "
                          f"frames of a time range with end > start")
    ik_rows = (t >= t0) & (t <= t1)
    if not ik_rows.any():
        raise ConfigError(f"{placer.where}: <time_range> {placer.time_range} holds no frame of "
                          f"{data.file} (frames every {np.median(np.diff(t)) if len(t) > 1 else 0:g} s)")
    i0, i1 = frame_range(t, t0, t1)
    place_rows = np.zeros(len(t), bool)
    place_rows[i0:i1 + 1] = True
    if placer.max_marker_movement > 0:      # MarkerData::averageFrames' warning, in file units
        from ..io.trc import unit_scale
        span = np.nanmax(data.xyz[place_rows], axis=0) - np.nanmin(data.xyz[place_rows], axis=0)
        moving = [n for n, d in zip(data.names, span.max(axis=-1))
                  if d / unit_scale(data.units, data.file) > placer.max_marker_movement]
        if moving:
            warnings.warn(f"{placer.where}: markers {moving} move more than <max_marker_movement> "
                          f"{placer.max_marker_movement} {data.units} in {data.file} over the "
                          f"averaged frames", stacklevel=3)
    return ik_rows, place_rows, t0


def _check_placer(setup: ScaleSetup, model, data: MarkerData, rows: np.ndarray) -> list[str]:
    """Errors (before any work) for IK marker tasks the trial or the model lacks and for missing
    samples of the markers used; returns the tracked markers."""
    placer = setup.placer
    tracked = [n for n, w in placer.tasks.marker_weights.items() if w > 0]
    not_in_trial = [n for n in tracked if n not in data.names]
    if not_in_trial:
        raise MotionError(f"{setup.file}: <MarkerPlacer> IKMarkerTasks {not_in_trial} name markers "
                          f"that the static trial {data.file} does not have; set their <apply> "
                          f"to false or use the trial the setup was written for")
    not_in_model = [n for n in tracked if n not in model.marker_names]
    if not_in_model:
        hint = ("the setup names no <marker_set_file> to add them" if setup.marker_set_file is None
                else f"nor does its marker set {setup.marker_set_file}")
        raise ModelError(f"{setup.file}: <MarkerPlacer> IKMarkerTasks {not_in_model} name markers "
                         f"that model {model.spec.name!r} ({model.spec.file}) does not have; {hint}")
    coords = [t.name for t in placer.tasks.coordinate_tasks if t.name not in model.coordinate_index]
    if coords:
        raise ModelError(f"{setup.file}: <MarkerPlacer> IKCoordinateTasks {coords} name coordinates "
                         f"that model {model.spec.name!r} does not have")
    if placer.coordinate_file is None and any(t.value_type == "from_file" and t.weight > 0
                                              for t in placer.tasks.coordinate_tasks):
        raise ConfigError(f"{setup.file}: <MarkerPlacer> IKCoordinateTasks take values from_file, "
                          f"but the placer names no <coordinate_file>")
    used = tracked + [m.name for m in model.spec.markers
                      if not m.fixed and m.name in data.names and m.name not in tracked]
    xyz = data.select(used).xyz[rows]
    missing = [n for k, n in enumerate(used) if not np.isfinite(xyz[:, k]).all()]
    if missing:
        bad = data.time[rows][~np.isfinite(xyz).all(axis=(1, 2))]
        raise MotionError(f"{setup.file}: the static trial {data.file} misses (NaN) markers "
                          f"{missing} in {len(bad)} of the {int(rows.sum())} frames of the "
                          f"<MarkerPlacer><time_range> {setup.placer.time_range} (first at "
                          f"{bad[0]:g} s); choose a time range where every marker is seen, or "
                          f"set their tasks' <apply> to false and their markers <fixed>")
    return tracked


def _manual_scales(setup: ScaleSetup, model) -> dict[str, tuple[float, float, float]]:
    bodies = set(model.body_names)
    strangers = [s for s, f in setup.scaler.scales.items()
                 if s not in bodies and any(v != 1.0 for v in f)]
    if strangers:
        raise ModelError(f"{setup.file}: <ModelScaler><ScaleSet> scales segments {strangers}, which "
                         f"are not bodies of model {model.spec.name!r}")
    return {s: f for s, f in setup.scaler.scales.items() if s in bodies}


def _place_markers(model, q: torch.Tensor, data: MarkerData, rows: np.ndarray):
    """Markers not ``fixed`` moved onto the trial's averaged positions, in their frames at ``q``."""
    R, p = (x.detach().cpu().numpy() for x in model.body_poses(q))
    target = {n: data.xyz[rows, k].mean(axis=0) for k, n in enumerate(data.names)}
    placed, moved = [], []
    for m in model.spec.markers:
        y = target.get(m.name)
        if m.fixed or y is None:
            placed.append(m)
            continue
        b = model.body_index[m.frame.body]
        in_body = R[b].T @ (y - p[b])
        location = m.frame.R.T @ (in_body - m.frame.p)
        placed.append(replace(m, location=tuple(float(v) for v in location)))
        moved.append(m.name)
    return placed, moved


def scale(setup, *, model: str | os.PathLike | None = None, static: str | os.PathLike | None = None,
          mass: float | None = None, out: str | os.PathLike | None = None, skip=(),
          dtype: torch.dtype = torch.float64, device: str | torch.device | None = None,
          **ik_options) -> ScaleResult:
    """Run an OpenSim ScaleTool setup (see the module docstring).

    Args:
        setup: the ScaleTool setup file (path or data key), or a read
            :class:`~torchmsk.io.scale_setup.ScaleSetup`.
        model: the generic model, instead of the setup's ``<model_file>``.
        static: the static trial (.trc), instead of the ModelScaler's and MarkerPlacer's
            ``<marker_file>``.
        mass: the subject's mass (kg), instead of the setup's ``<mass>`` (<= 0: keep the
            model's total).
        out: write the scaled model there (``.osim``, :func:`torchmsk.io.osim_writer.write_scaled_osim`).
        skip: element tags of the generic model to leave out when reading it (as
            :func:`torchmsk.load_model`); the written model keeps them as they were, which is
            refused for elements that scaling would change (paths, frames, wrap objects).
        dtype, device: of the returned model.
        ik_options: passed to :func:`torchmsk.optim.ik.solve_ik` for the placer's IK.
    Returns:
        :class:`ScaleResult`.
    Raises:
        ConfigError / ModelError / MotionError naming the setup, the element and the file, before
        any scaling or IK is done.
    """
    from ..io.ik_setup import read_marker_set
    from ..io.trc import read_trc
    from ..model import Model, load_model

    setup = setup if isinstance(setup, ScaleSetup) else read_scale_setup(setup)
    static = os.fspath(static) if static is not None else None
    files = _existing(setup, os.fspath(model) if model is not None else None, static)
    mass = setup.mass if mass is None else float(mass)
    if not math.isfinite(mass):
        raise ConfigError(f"subject mass must be a number, got {mass}")
    generic = load_model(files["model"], skip=skip, dtype=dtype, device=device)
    if "marker_set" in files:
        markers = read_marker_set(files["marker_set"], generic.body_names)
        generic = Model(replace_markers(generic.spec, markers)).to(dtype=dtype, device=device)
    trials = {}
    for key in ("scaler_trial", "placer_trial"):
        if key in files:
            same = [t for t in trials.values() if t.file == files[key]]
            trials[key] = same[0] if same else read_trc(files[key])

    # every check before the work: the placer's inputs, then the factors (cheap)
    placer = setup.placer
    if placer is not None:
        ik_rows, place_rows, t0 = _placer_rows(trials["placer_trial"], placer)
        tracked = _check_placer(setup, generic, trials["placer_trial"], ik_rows | place_rows)
    factors = _scale_factors(setup, generic, trials.get("scaler_trial"))
    if setup.scaler is not None:
        scaled = scale_model(generic, factors,
                             preserve_mass_distribution=setup.scaler.preserve_mass_distribution,
                             mass=mass if mass > 0 else None)
    else:
        scaled = generic
    result = ScaleResult(scaled, factors, scaled.total_mass, setup=setup, model_file=files["model"],
                         static_files=sorted({t.file for t in trials.values()}))
    if placer is not None:
        from ..io import read_motion
        coordinates = read_motion(files["coordinates"]) if "coordinates" in files else None
        _run_placer(result, trials["placer_trial"], tracked, ik_rows, place_rows, t0, coordinates,
                    ik_options)
    result.model.spec.name = setup.name
    if out is not None:
        from ..io.osim_writer import write_scaled_osim
        write_scaled_osim(result.model.spec, out, scales=factors, source=files["model"],
                          name=setup.name)
        result.out = os.fspath(Path(out).resolve())
    return result


def _scale_factors(setup: ScaleSetup, model, trial: MarkerData | None
                   ) -> dict[str, tuple[float, float, float]]:
    """The ModelScaler's factors, step after step of its ``scaling_order``."""
    scaler = setup.scaler
    if scaler is None:
        return {}
    manual = _manual_scales(setup, model)
    factors: dict[str, tuple[float, float, float]] = {}
    for step in scaler.scaling_order:
        if step == "measurements" and scaler.measurements:
            factors = measurement_scale_factors(model, trial, scaler.measurements,
                                                time_range=scaler.time_range, where=setup.file,
                                                initial=factors)
        elif step == "manualScale":
            factors.update(manual)
    return factors


def _run_placer(result: ScaleResult, data: MarkerData, tracked: list[str], ik_rows: np.ndarray,
                place_rows: np.ndarray, t0: float, coordinates, ik_options: dict) -> None:
    """The MarkerPlacer on ``result.model``: delete the markers the trial lacks, IK of the
    averaged frame, move the markers; updates ``result``."""
    from ..model import Model
    from .ik import run_ik
    model, tasks = result.model, result.setup.placer.tasks
    result.deleted_markers = [m.name for m in model.spec.markers if m.name not in data.names]
    keep = [m for m in model.spec.markers if m.name in data.names]
    model = Model(replace_markers(model.spec, keep, keep_others=False)).to(dtype=model.dtype,
                                                                          device=model.device)
    average = MarkerData(np.array([t0]), list(data.names), data.xyz[ik_rows].mean(axis=0)[None],
                         data.rate, data.units, data.up, data.file)
    ik = run_ik(model, average, {n: tasks.marker_weights[n] for n in tracked},
                tasks.coordinate_tasks, coordinate_data=coordinates, **ik_options)
    q = ik.q[0]
    placed, result.moved_markers = _place_markers(model, q, data, place_rows)
    result.model = Model(replace_markers(model.spec, placed)).to(dtype=model.dtype, device=model.device)
    result.static_pose, result.static_time = q, t0
    errors = ik.errors[0].detach().cpu().numpy()
    result.marker_errors = {n: float(e) for n, e in zip(ik.marker_names, errors)}
