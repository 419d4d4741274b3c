"""Motions: coordinate trajectories from OpenSim ``.mot``/``.sto`` files, as plain numpy records.

This module reads and writes plain records and imports no torch (tests/test_layering.py); the
numeric work on a :class:`Motion` lives in the layers above it:

>>> motion = torchmsk.read_motion("subject01_walk1_ik.mot")
>>> q = torchmsk.motion_coordinates(motion, model)   # (T, n_q) tensor, model order, radians / metres

(:func:`torchmsk.model.coordinates.motion_coordinates`). For learning,
``torchmsk.lowpass_motion(torchmsk.resample_motion(motion, 60), 6)``
(:mod:`torchmsk.dynamics.filtering`) gives the motion on a uniform grid, filtered as OpenSim does,
and :func:`windows` cuts its coordinates into a training batch ``(B, length, n_q)``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..errors import MotionError
from .storage import Storage, read_storage, write_storage

__all__ = ["Motion", "read_motion", "write_motion", "windows"]


@dataclass
class Motion:
    """Coordinate trajectories as read from a file: ``time (T,)``, ``labels``, ``values (T, n)``
    in the file's units (``in_degrees`` says whether rotational columns are degrees)."""
    time: np.ndarray
    labels: list[str]
    values: np.ndarray
    in_degrees: bool
    name: str = ""
    file: str = ""

    @classmethod
    def from_storage(cls, s: Storage) -> "Motion":
        return cls(s.time, list(s.labels), s.data, s.in_degrees, s.name, s.file)

    @property
    def n_frames(self) -> int:
        return len(self.time)

    @property
    def where(self) -> str:
        """The motion's file (or name), for messages."""
        return self.file or self.name or "motion"

    @staticmethod
    def coordinate_of(label: str) -> str | None:
        """The coordinate a column holds: ``knee_angle_r`` or ``/jointset/knee_r/knee_angle_r/value``."""
        if label.startswith("/"):
            if label.endswith("/value"):
                return label[:-len("/value")].rstrip("/").split("/")[-1]
            return None
        return label

    def window(self, start: float | None = None, end: float | None = None) -> "Motion":
        """The frames with start <= time <= end (small tolerance for float time stamps)."""
        lo = -np.inf if start is None else start - 1e-9
        hi = np.inf if end is None else end + 1e-9
        keep = (self.time >= lo) & (self.time <= hi)
        if not keep.any():
            raise MotionError(f"{self.where}: no frames in [{start}, {end}] (motion covers "
                              f"{self.time[0]:g}..{self.time[-1]:g} s)")
        return Motion(self.time[keep], self.labels, self.values[keep], self.in_degrees, self.name,
                      self.file)

    @property
    def fps(self) -> float:
        """Frames per second of a uniformly sampled motion (error if it is not uniform)."""
        if self.n_frames < 2:
            raise MotionError(f"{self.where}: a rate needs at least 2 frames")
        dt = np.diff(self.time)
        if dt.min() <= 0 or dt.max() - dt.min() > 1e-6 * max(dt.mean(), 1e-12) + 1e-9:
            raise MotionError(f"{self.where}: frames are not uniformly spaced (steps "
                              f"{dt.min():.6g}..{dt.max():.6g} s); "
                              f"torchmsk.resample_motion(motion, fps) first")
        return float(1.0 / dt.mean())

    def nearest_frames(self, times) -> np.ndarray:
        """Indices of the frames nearest to ``times``.

        Raises:
            MotionError: a time that is not finite, or outside the motion's span by more than
                one frame step (the nearest frame would not be near), naming it and the span.
        """
        times = np.asarray(times, dtype=float).reshape(-1)
        step = float(np.diff(self.time).max()) if self.n_frames > 1 else 0.0
        lo, hi = float(self.time[0]) - step, float(self.time[-1]) + step
        off = [float(t) for t in times if not lo <= t <= hi]       # NaN is never in range
        if off:
            raise MotionError(f"{self.where}: times {off[:8]} are outside the motion, which covers "
                              f"{self.time[0]:g}..{self.time[-1]:g} s")
        return np.abs(self.time[None, :] - times[:, None]).argmin(axis=1)

    def __getattr__(self, name: str):
        if name in _MOVED:
            raise AttributeError(f"Motion.{name} is gone: io/ holds plain records; use {_MOVED[name]}")
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")


# methods a Motion had before its numeric work moved up the layers (issue #14), and their calls now
_MOVED = {"to_model": "torchmsk.motion_coordinates(motion, model, ...)",
          "resample": "torchmsk.resample_motion(motion, fps)",
          "lowpass": "torchmsk.lowpass_motion(motion, cutoff_hz)"}


def windows(q, length: int, stride: int | None = None):
    """Overlapping windows of a motion: ``q (T, n)`` → ``(B, length, n)``, starting every
    ``stride`` frames (default ``length // 2``); frames after the last whole window are dropped.
    A view (no copy) of ``q``; stack windows of several motions with ``torch.cat``."""
    if q.dim() != 2:
        raise MotionError(f"windows: q must be (T, n_q), got shape {tuple(q.shape)}")
    stride = max(1, length // 2) if stride is None else stride
    if length < 1 or stride < 1:
        raise MotionError(f"windows: length and stride must be positive (got {length}, {stride})")
    if q.shape[0] < length:
        raise MotionError(f"windows: the motion has {q.shape[0]} frames, fewer than one window of {length}")
    return q.unfold(0, length, stride).transpose(-1, -2)


def read_motion(path: str | os.PathLike) -> Motion:
    """Read an OpenSim ``.mot``/``.sto`` motion (a path or a data key, see :func:`torchmsk.resolve`)."""
    from ..data import resolve
    return Motion.from_storage(read_storage(resolve(path)))


def write_motion(path: str | os.PathLike, model, time, q, *, in_degrees: bool = True,
                 name: str | None = None) -> None:
    """Write model coordinates ``q (T, n_q)`` (radians/metres) as an OpenSim ``.mot``.

    With ``in_degrees`` (OpenSim's convention for IK results) rotational coordinates are written
    in degrees.
    """
    q = q.detach().cpu().numpy() if hasattr(q, "detach") else np.asarray(q, float)     # a tensor
    q = np.array(q, dtype=float, copy=True).reshape(-1, model.n_q)
    if in_degrees:
        rot = [i for i, c in enumerate(model.spec.coordinates) if c.motion_type == "rotational"]
        q[:, rot] = np.rad2deg(q[:, rot])
    time = time.detach().cpu().numpy() if hasattr(time, "detach") else np.asarray(time, float)
    write_storage(path, time, model.coordinate_names, q, name=name or "Coordinates",
                  in_degrees=in_degrees)
