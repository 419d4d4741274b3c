"""C3D marker files (the motion-capture labs' binary format), through the ``ezc3d`` package.

``ezc3d`` is an optional dependency (the ``mocap`` extra: ``pip install torchmsk[mocap]`` or
``pip install ezc3d``); without it :func:`read_c3d` raises a clear error naming it.

Units come from ``POINT:UNITS`` (mm in most labs) unless given; most labs record Z up, which the
reader detects from the data (``up=None``) or takes as given, and turns into OpenSim's Y up.
Markers a camera lost are NaN (ezc3d's residual < 0, or exact zeros as some writers leave), so
IK skips them frame by frame as OpenSim does.

>>> data = read_c3d("walk.c3d")                    # MarkerData: metres, Y up
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import ConfigError, MotionError
from .trc import MarkerData, detect_up_axis, to_y_up, unit_scale

__all__ = ["read_c3d", "write_c3d"]


def _ezc3d():
    try:
        import ezc3d
    except ImportError:
        raise ConfigError("reading .c3d files needs the optional package 'ezc3d': install the "
                          "'mocap' extra (pip install 'torchmsk[mocap]') or 'pip install ezc3d'; "
                          "or export the markers as .trc") from None
    return ezc3d


def read_c3d(path: str | os.PathLike, *, units: str | None = None, up: str | None = None
             ) -> MarkerData:
    """Read the 3D points of a ``.c3d`` file (a path or a data key).

    Args:
        units: override ``POINT:UNITS`` ('mm', 'm', ...).
        up: the file's vertical axis ('z' for most labs, 'y', ...), or None to detect it.
    Returns:
        :class:`~torchmsk.io.trc.MarkerData` in metres, Y up, NaN where a marker is missing.
    """
    from ..data import resolve
    ezc3d = _ezc3d()
    path = os.fspath(resolve(path))
    try:
        c = ezc3d.c3d(path)
    except Exception as e:  # ezc3d raises plain RuntimeErrors for malformed files
        raise MotionError(f"cannot read C3D file {path}: {e}") from None
    point = c["parameters"]["POINT"]
    names = [str(n).strip() for n in point["LABELS"]["value"]]
    pts = np.asarray(c["data"]["points"], dtype=float)            # (4, M, T)
    if pts.ndim != 3 or pts.shape[1] != len(names):
        raise MotionError(f"{path}: {pts.shape[1] if pts.ndim == 3 else 0} points but "
                          f"{len(names)} POINT:LABELS")
    xyz = np.transpose(pts[:3], (2, 1, 0)).copy()                 # (T, M, 3)
    meta = c["data"].get("meta_points", {})
    residuals = meta.get("residuals") if isinstance(meta, dict) else None
    if residuals is not None:
        res = np.asarray(residuals, float)[0].T                   # (T, M)
        xyz[res < 0] = np.nan
    xyz[np.all(xyz == 0.0, axis=-1)] = np.nan
    file_units = units or (point["UNITS"]["value"][0] if "UNITS" in point and
                           point["UNITS"]["value"] else "")
    if not file_units:
        raise MotionError(f"{path}: POINT:UNITS is empty; pass units='mm' (or 'm')")
    xyz = xyz * unit_scale(str(file_units), path)
    rate = float(c["header"]["points"]["frame_rate"])
    first = int(c["header"]["points"]["first_frame"])
    time = (np.arange(xyz.shape[0]) + first) / rate
    if up is None:
        up = detect_up_axis(xyz)
    return MarkerData(time, names, to_y_up(xyz, up), rate, str(file_units), up, path)


def write_c3d(path: str | os.PathLike, data: MarkerData, *, units: str = "mm", up: str = "z"
              ) -> None:
    """Write ``data`` (metres, Y up) as a ``.c3d`` in ``units`` with vertical axis ``up``
    (mostly for tests and for handing markers to lab software)."""
    ezc3d = _ezc3d()
    # the inverse of to_y_up: find R with to_y_up(R x) = x by transforming the basis
    basis = to_y_up(np.eye(3), up)                                 # rows: images of e_x, e_y, e_z
    xyz = data.xyz @ np.linalg.inv(basis)
    xyz = xyz / unit_scale(units, os.fspath(path))
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(data.rate)]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(data.names)
    c["parameters"]["POINT"]["UNITS"]["value"] = [units]
    pts = np.ones((4, len(data.names), data.n_frames))
    pts[:3] = np.transpose(np.nan_to_num(xyz, nan=0.0), (2, 1, 0))
    c["data"]["points"] = pts
    c.write(os.fspath(path))
