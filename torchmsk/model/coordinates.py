"""A motion's columns as a model's coordinates: the tensor ``(T, n_q)`` in model order, radians and
metres. Lives in ``model/`` (not in the reader) because ``io/`` reads files into plain records and
imports no torch. Public as ``torchmsk.motion_coordinates(motion, model)``."""
from __future__ import annotations

import numpy as np
import torch

from ..errors import MotionError
from .guards import check_coordinates

__all__ = ["motion_coordinates"]

# OpenSim 4 state-variable column suffixes that are not coordinate values
_STATE_SUFFIXES = ("/speed", "/activation", "/fiber_length", "/normalized_tendon_force",
                   "/excitation", "/lambda")


def _columns(motion, model, unknown: str) -> dict[str, int]:
    """Model coordinate → column of ``motion``; error on other columns unless ``unknown="ignore"``."""
    index = model.coordinate_index
    cols: dict[str, int] = {}
    strangers = []
    for j, label in enumerate(motion.labels):
        c = motion.coordinate_of(label)
        if c is None and label.endswith(_STATE_SUFFIXES):
            continue
        if c in index:
            if c in cols:
                raise MotionError(f"{motion.where}: coordinate {c!r} appears in two columns")
            cols[c] = j
        else:
            strangers.append(label)
    if strangers and unknown == "error":
        raise MotionError(
            f"{motion.where}: columns {strangers[:8]}{' ...' if len(strangers) > 8 else ''} are "
            f"not coordinates of model {model.spec.name!r}; pass unknown='ignore' "
            f"(CLI: --ignore-unknown-columns) if that is expected")
    return cols


def motion_coordinates(motion, model, *, missing: str = "error", unknown: str = "error",
                       dtype: torch.dtype | None = None, device=None, check: bool = True) -> torch.Tensor:
    """Coordinates ``(T, n_q)`` of a :class:`~torchmsk.Motion` in the model's order, radians and metres.

    Degrees are converted for the model's *rotational* coordinates only, as OpenSim does.
    Dependent (coupled) and locked coordinates the file lacks take the model's constraint or
    default value; any other missing coordinate is an error unless ``missing="default"``.

    Args:
        motion: the :class:`~torchmsk.Motion` as read.
        model: a :class:`torchmsk.Model`.
        missing: ``"error"`` or ``"default"`` (fill missing free coordinates with defaults).
        unknown: ``"error"`` for columns that are not model coordinates (state columns such as
            ``.../speed`` are always ignored), or ``"ignore"``.
        check: run :func:`~torchmsk.model.guards.check_coordinates` (implausible values are an
            error, values outside the model's ranges a warning).
    Raises:
        MotionError: NaN values (naming column and time), missing or unknown columns, implausible
            coordinates (e.g. degrees in a file whose header says ``inDegrees=no``).
    """
    if missing not in ("error", "default") or unknown not in ("error", "ignore"):
        raise MotionError("missing must be 'error'|'default' and unknown 'error'|'ignore'")
    cols = _columns(motion, model, unknown)
    spec = {c.name: c for c in model.spec.coordinates}
    dependent = {c.dependent for c in model.spec.couplers}
    absent = [n for n in model.coordinate_names if n not in cols]
    free_absent = [n for n in absent if n not in dependent and not spec[n].locked]
    if free_absent and missing == "error":
        raise MotionError(
            f"{motion.where}: model {model.spec.name!r} coordinates {free_absent} have no column "
            f"in the motion; pass missing='default' to hold them at their default values")
    q = np.tile(np.array([spec[n].default_value for n in model.coordinate_names]), (motion.n_frames, 1))
    for n, j in cols.items():
        v = motion.values[:, j].astype(float)
        bad = ~np.isfinite(v)
        if bad.any():
            k = int(np.argmax(bad))
            raise MotionError(f"{motion.where}: column {motion.labels[j]!r} is {v[k]} at "
                              f"t={motion.time[k]:g} (row {k + 1}); fill or cut those frames")
        if motion.in_degrees and spec[n].motion_type == "rotational":
            v = np.deg2rad(v)
        q[:, model.coordinate_index[n]] = v
    out = model.enforce_couplers(torch.as_tensor(q, dtype=dtype or model.dtype, device=device or model.device))
    if check:
        check_coordinates(model, out, where=motion.where, time=motion.time, in_degrees=motion.in_degrees)
    return out
