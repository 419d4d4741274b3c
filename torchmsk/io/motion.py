"""Motions: coordinate trajectories from OpenSim ``.mot``/``.sto`` files, mapped onto a model.

>>> motion = torchmsk.read_motion("subject01_walk1_ik.mot")
>>> q = motion.to_model(model)            # (T, n_q) tensor, model order, radians / metres

For learning: ``motion.resample(60).lowpass(6).to_model(model)`` gives coordinates on a uniform
grid, and :func:`windows` cuts them into a training batch ``(B, length, n_q)``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import MotionError
from .storage import Storage, read_storage, write_storage

__all__ = ["Motion", "read_motion", "write_motion", "windows"]

# OpenSim 4 state-variable column suffixes that are not coordinate values
_STATE_SUFFIXES = ("/speed", "/activation", "/fiber_length", "/normalized_tendon_force",
                   "/excitation", "/lambda")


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

    def _where(self) -> str:
        return self.file or self.name or "motion"

    @staticmethod
    def coordinate_of(label: str) -> str | None:
        """The coordinate a column holds: ``knee_angle_r`` or ``/jointset/knee_r/knee_angle_r/value``."""
        if label.startswith("/"):
            if label.endswith("/value"):
                return label[:-len("/value")].rstrip("/").split("/")[-1]
            return None
        return label

    def to_model(self, model, *, missing: str = "error", unknown: str = "error",
                 dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
        """Coordinates ``(T, n_q)`` in the model's order, radians and metres.

        Degrees are converted for the model's *rotational* coordinates only, as OpenSim does.
        Dependent (coupled) and locked coordinates the file lacks take the model's constraint or
        default value; any other missing coordinate is an error unless ``missing="default"``.

        Args:
            model: a :class:`torchmsk.Model`.
            missing: ``"error"`` or ``"default"`` (fill missing free coordinates with defaults).
            unknown: ``"error"`` for columns that are not model coordinates (state columns such as
                ``.../speed`` are always ignored), or ``"ignore"``.
        Raises:
            MotionError: NaN values (naming column and time), missing or unknown columns.
        """
        if missing not in ("error", "default") or unknown not in ("error", "ignore"):
            raise MotionError("missing must be 'error'|'default' and unknown 'error'|'ignore'")
        index = model.coordinate_index
        cols: dict[str, int] = {}
        strangers = []
        for j, label in enumerate(self.labels):
            c = self.coordinate_of(label)
            if c is None and label.endswith(_STATE_SUFFIXES):
                continue
            if c in index:
                if c in cols:
                    raise MotionError(f"{self._where()}: coordinate {c!r} appears in two columns")
                cols[c] = j
            else:
                strangers.append(label)
        if strangers and unknown == "error":
            raise MotionError(
                f"{self._where()}: columns {strangers[:8]}{' ...' if len(strangers) > 8 else ''} are "
                f"not coordinates of model {model.spec.name!r}; pass unknown='ignore' "
                f"(CLI: --ignore-unknown-columns) if that is expected")
        spec = {c.name: c for c in model.spec.coordinates}
        dependent = {c.dependent for c in model.spec.couplers}
        absent = [n for n in model.coordinate_names if n not in cols]
        free_absent = [n for n in absent if n not in dependent and not spec[n].locked]
        if free_absent and missing == "error":
            raise MotionError(
                f"{self._where()}: model {model.spec.name!r} coordinates {free_absent} have no column "
                f"in the motion; pass missing='default' to hold them at their default values")
        T = self.n_frames
        q = np.tile(np.array([spec[n].default_value for n in model.coordinate_names]), (T, 1))
        for n, j in cols.items():
            v = self.values[:, j].astype(float)
            bad = ~np.isfinite(v)
            if bad.any():
                k = int(np.argmax(bad))
                raise MotionError(f"{self._where()}: column {self.labels[j]!r} is {v[k]} at "
                                  f"t={self.time[k]:g} (row {k + 1}); fill or cut those frames")
            if self.in_degrees and spec[n].motion_type == "rotational":
                v = np.deg2rad(v)
            q[:, index[n]] = v
        out = torch.as_tensor(q, dtype=dtype or model.dtype, device=device or model.device)
        return model.enforce_couplers(out)

    def window(self, start: float | None = None, end: float | None = None) -> "Motion":
        """The frames with start <= time <= end (small tolerance for float time stamps)."""
        lo = -np.inf if start is None else start - 1e-9
        hi = np.inf if end is None else end + 1e-9
        keep = (self.time >= lo) & (self.time <= hi)
        if not keep.any():
            raise MotionError(f"{self._where()}: no frames in [{start}, {end}] (motion covers "
                              f"{self.time[0]:g}..{self.time[-1]:g} s)")
        return Motion(self.time[keep], self.labels, self.values[keep], self.in_degrees, self.name,
                      self.file)

    @property
    def fps(self) -> float:
        """Frames per second of a uniformly sampled motion (error if it is not uniform)."""
        if self.n_frames < 2:
            raise MotionError(f"{self._where()}: a rate needs at least 2 frames")
        dt = np.diff(self.time)
        if dt.min() <= 0 or dt.max() - dt.min() > 1e-6 * max(dt.mean(), 1e-12) + 1e-9:
            raise MotionError(f"{self._where()}: frames are not uniformly spaced (steps "
                              f"{dt.min():.6g}..{dt.max():.6g} s); resample(fps) first")
        return float(1.0 / dt.mean())

    def resample(self, fps: float) -> "Motion":
        """The motion on a uniform grid from its first frame at ``fps``, evaluated on OpenSim's
        GCV quintic spline of the samples (what InverseDynamicsTool interpolates)."""
        from ..dynamics.filtering import spline_derivatives
        if not fps > 0:
            raise MotionError(f"fps must be positive, got {fps}")
        n = int(np.floor((self.time[-1] - self.time[0]) * fps + 1e-9)) + 1
        grid = self.time[0] + np.arange(n) / fps
        (values,) = spline_derivatives(self.time, self.values.astype(float), orders=(0,), at=grid)
        return Motion(grid, self.labels, values, self.in_degrees, self.name, self.file)

    def lowpass(self, cutoff_hz: float) -> "Motion":
        """The motion low-pass filtered as OpenSim's tools do (zero-lag Butterworth, see
        :func:`torchmsk.dynamics.filtering.lowpass_opensim`)."""
        from ..dynamics.filtering import lowpass_opensim
        return Motion(self.time, self.labels, lowpass_opensim(self.time, self.values.astype(float), cutoff_hz),
                      self.in_degrees, self.name, self.file)

    def nearest_frames(self, times) -> np.ndarray:
        """Indices of the frames nearest to ``times``."""
        times = np.asarray(times, dtype=float).reshape(-1)
        return np.abs(self.time[None, :] - times[:, None]).argmin(axis=1)


def windows(q: torch.Tensor, length: int, stride: int | None = None) -> torch.Tensor:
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
    q = q.detach().cpu().numpy() if isinstance(q, torch.Tensor) else np.asarray(q, float)
    q = np.array(q, dtype=float, copy=True).reshape(-1, model.n_q)
    if in_degrees:
        rot = [i for i, c in enumerate(model.spec.coordinates) if c.motion_type == "rotational"]
        q[:, rot] = np.rad2deg(q[:, rot])
    time = time.detach().cpu().numpy() if isinstance(time, torch.Tensor) else np.asarray(time, float)
    write_storage(path, time, model.coordinate_names, q, name=name or "Coordinates",
                  in_degrees=in_degrees)
