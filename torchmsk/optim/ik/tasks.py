"""OpenSim marker trials: :func:`run_ik` with ``IKMarkerTask`` / ``IKCoordinateTask`` semantics."""
from __future__ import annotations


import numpy as np
import torch

from ...errors import ConfigError, ModelError, MotionError
from ...model.coordinates import motion_coordinates
from .core import CoordinateTargets, IKResult, model_marker_points
from .solver import solve_ik


# ---- a trial: captured markers + OpenSim tasks ------------------------------------------------------
def run_ik(model, data, marker_weights: dict[str, float] | None = None, coordinate_tasks=(), *,
           coordinate_data=None, time_range: tuple[float, float] | None = None,
           missing_markers: str = "error", **options) -> IKResult:
    """IK of a marker trial with OpenSim's task semantics.

    Args:
        model: a :class:`torchmsk.Model` with the markers the tasks name.
        data: :class:`torchmsk.io.trc.MarkerData` (metres, Y up).
        marker_weights: applied ``IKMarkerTask`` weights by marker name (an
            :class:`~torchmsk.io.ik_setup.IKSetup`'s ``marker_weights``); default: every marker
            the model and the data share, weight 1. Markers with a task but absent from the data
            are skipped (OpenSim does the same).
        coordinate_tasks: :class:`~torchmsk.io.ik_setup.CoordinateTask` list.
        coordinate_data: a :class:`torchmsk.Motion` for ``from_file`` tasks (interpolated to the
            marker times).
        time_range: (start, end) s; frames nearest to them, as OpenSim's tool.
        missing_markers: ``"error"`` when a weighted marker is missing from the model, or
            ``"ignore"``.
        options: passed to :func:`solve_ik` (``undetermined``, ``max_gap``, ...).
    Returns:
        :class:`IKResult` with ``time`` and ``marker_names`` set; ``status`` says which frames
        were solved (the mean marker error over the solved ones: ``result.summary()``).
    """
    import warnings
    if time_range is not None:
        lo = max(time_range[0], float(data.time[0]))
        hi = min(time_range[1], float(data.time[-1]))
        data = data.window(lo, hi)
    if marker_weights is None:
        marker_weights = {n: 1.0 for n in data.names if n in model.marker_names}
        if not marker_weights:
            raise ModelError(f"model {model.spec.name!r} and {data.file} share no marker names")
    weighted = {n: w for n, w in marker_weights.items() if w > 0}
    lacking = [n for n in weighted if n not in model.marker_names]
    if lacking:
        if missing_markers == "error":
            raise ModelError(f"IK marker tasks {lacking} name markers that model "
                             f"{model.spec.name!r} ({model.spec.file}) lacks; remove their tasks, "
                             f"set <apply>false</apply>, or pass missing_markers='ignore'")
        warnings.warn(f"ignoring IK tasks for markers the model lacks: {lacking}", stacklevel=2)
    absent = [n for n in weighted if n in model.marker_names and n not in data.names]
    if absent:
        warnings.warn(f"{data.file}: no data for IK markers {absent}; they are skipped, as in "
                      f"OpenSim", stacklevel=2)
    names = [n for n in weighted if n in model.marker_names and n in data.names]
    if not names:
        raise MotionError(f"{data.file}: none of the weighted IK markers is in both the model and "
                          f"the data")
    dtype, device = model.dtype, model.device
    body, local = model_marker_points(model, names)
    targets = torch.as_tensor(data.select(names).xyz, dtype=dtype, device=device)
    weights = torch.tensor([weighted[n] for n in names], dtype=dtype, device=device)
    coords = coordinate_targets(model, coordinate_tasks, data.time, coordinate_data)
    result = solve_ik(model, targets, body, local, weights, coordinates=coords, marker_names=names,
                      time=np.asarray(data.time, float), **options)
    result.marker_names = names
    return result


def coordinate_targets(model, tasks, time: np.ndarray, coordinate_data=None
                       ) -> CoordinateTargets | None:
    """:class:`CoordinateTargets` of OpenSim ``IKCoordinateTask``s at the frame ``time``s.

    Tasks on locked coordinates are dropped (OpenSim locks the coordinate instead). ``from_file``
    values are interpolated linearly in the coordinate motion (OpenSim fits GCV splines)."""
    tasks = [t for t in tasks if t.weight > 0]
    unknown = [t.name for t in tasks if t.name not in model.coordinate_index]
    if unknown:
        raise ModelError(f"IK coordinate tasks {unknown} are not coordinates of model "
                         f"{model.spec.name!r}")
    spec = {c.name: c for c in model.spec.coordinates}
    tasks = [t for t in tasks if not spec[t.name].locked]
    if not tasks:
        return None
    values = np.zeros((len(time), len(tasks)))
    file_q = None
    for k, t in enumerate(tasks):
        if t.value_type == "default_value":
            values[:, k] = spec[t.name].default_value
        elif t.value_type == "manual_value":
            values[:, k] = t.value
        else:
            if coordinate_data is None:
                raise ConfigError(f"IK coordinate task {t.name!r} takes its value from_file but no "
                                  f"coordinate file was given")
            if file_q is None:
                file_q = motion_coordinates(coordinate_data, model, missing="default", unknown="ignore")
                file_q = file_q.detach().cpu().numpy()
            values[:, k] = np.interp(time, coordinate_data.time, file_q[:, model.coordinate_index[t.name]])
    dtype, device = model.dtype, model.device
    return CoordinateTargets(
        torch.tensor([model.coordinate_index[t.name] for t in tasks], dtype=torch.long, device=device),
        torch.as_tensor(values, dtype=dtype, device=device),
        torch.tensor([t.weight for t in tasks], dtype=dtype, device=device))


