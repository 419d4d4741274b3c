"""OpenSim ``ExternalLoads`` XML files and their data (e.g. measured ground reaction forces).

An ``ExternalLoads`` file lists ``ExternalForce``s: which body a force is applied to, in which
frames its force and point are expressed, and the column prefixes (``force_identifier``,
``point_identifier``, ``torque_identifier``) of the three x/y/z columns in the ``datafile``
(a ``.mot``). As OpenSim's ExternalForce does, each column is interpolated in time by an
interpolating natural cubic spline (``GCVSpline`` of degree 3 with zero error variance).
The loads as body wrenches on a model (tensors) are
:func:`torchmsk.dynamics.loads.measured_body_loads`: this reader imports no torch.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from ..errors import ModelError, MotionError
from .storage import Storage, read_storage
from .xmltree import parse_xml

__all__ = ["ExternalForceSpec", "ExternalLoads", "read_external_loads"]


@dataclass
class ExternalForceSpec:
    name: str
    body: str
    force_frame: str
    point_frame: str
    force_columns: list[str]
    point_columns: list[str] | None
    torque_columns: list[str] | None


def _columns(storage: Storage, prefix: str | None, what: str, where: str) -> list[str] | None:
    if not prefix:
        return None
    picked = [l for l in storage.labels if l.startswith(prefix) and len(l) == len(prefix) + 1
              and l[-1].lower() in "xyz"]
    if len(picked) != 3:
        picked = [l for l in storage.labels if l.startswith(prefix)]
    if len(picked) != 3:
        raise MotionError(f"{where}: {what} identifier {prefix!r} must match exactly 3 columns of "
                          f"{storage.file}, found {picked}")
    return picked


class ExternalLoads:
    """External forces from an ExternalLoads XML and its data file, evaluated at any times."""

    def __init__(self, forces: list[ExternalForceSpec], data: Storage, file: str = ""):
        self.forces = forces
        self.data = data
        self.file = file
        self._splines: dict[str, CubicSpline] = {}

    @property
    def time_range(self) -> tuple[float, float]:
        return float(self.data.time[0]), float(self.data.time[-1])

    def _spline(self, labels: tuple[str, ...]):
        """One natural cubic spline through the columns ``labels`` together."""
        if labels not in self._splines:
            t = self.data.time
            y = np.stack([self.data.column(label) for label in labels], -1)
            for label, col in zip(labels, y.T):
                if not np.all(np.isfinite(col)):
                    k = int(np.argmax(~np.isfinite(col)))
                    raise MotionError(f"{self.data.file}: column {label!r} is {col[k]} at t={t[k]:g}")
            self._splines[labels] = (
                CubicSpline(t, y, bc_type="natural", axis=0) if len(t) >= 4
                else (lambda x, t=t, y=y: np.stack([np.interp(x, t, c) for c in y.T], -1)))
        return self._splines[labels]

    def sample(self, labels: list[str], times: np.ndarray) -> np.ndarray:
        """The columns ``labels`` at ``times`` (T,): ``(T, len(labels))``."""
        return self._spline(tuple(labels))(times)

    def check_covers(self, times: np.ndarray) -> None:
        lo, hi = self.time_range
        eps = 1e-6
        if times.min() < lo - eps or times.max() > hi + eps:
            raise MotionError(
                f"{self.file}: the load data {self.data.file} cover {lo:g}..{hi:g} s but the motion "
                f"needs {times.min():g}..{times.max():g} s; pass a time range inside the data")


def read_external_loads(path: str | os.PathLike, datafile: str | os.PathLike | None = None) -> ExternalLoads:
    """Read an OpenSim ExternalLoads XML (any format version) and its data file.

    Args:
        path: the XML (a path or data key).
        datafile: the data file, if not the one the XML names (resolved beside the XML).
    """
    from ..data import resolve
    path = str(resolve(path))
    root = parse_xml(path)
    node = root if root.tag == "ExternalLoads" else root.find("ExternalLoads")
    if node is None:
        raise ModelError(f"{path}: no <ExternalLoads> element")
    name = datafile or (node.child_text("datafile") or "").strip()
    if not name:
        raise ModelError(f"{path}: <datafile> is empty; give the data file")
    data_path = name if os.path.isabs(name) or os.path.exists(name) else os.path.join(os.path.dirname(path), name)
    if not os.path.exists(data_path):
        raise MotionError(f"{path}: data file {name!r} not found (looked at {data_path})")
    data = read_storage(data_path)
    forces = []
    objects = node.find("objects")
    for f in ([] if objects is None else objects.children):
        if f.tag != "ExternalForce":
            raise f.error(f"unknown element <{f.tag}> in ExternalLoads (expected ExternalForce)")
        if f.bool("isDisabled", False) or not f.bool("appliesForce", True):
            continue
        where = f.where()
        body = (f.child_text("applied_to_body") or "").strip()
        if not body:
            raise f.error("ExternalForce without <applied_to_body>")
        forces.append(ExternalForceSpec(
            f.name or "", body, (f.child_text("force_expressed_in_body") or "ground").strip(),
            (f.child_text("point_expressed_in_body") or "ground").strip(),
            _columns(data, (f.child_text("force_identifier") or "").strip(), "force", where),
            _columns(data, (f.child_text("point_identifier") or "").strip(), "point", where),
            _columns(data, (f.child_text("torque_identifier") or "").strip(), "torque", where)))
        if forces[-1].force_columns is None:
            raise f.error("ExternalForce without <force_identifier>")
    return ExternalLoads(forces, data, path)
