"""Captured marker trajectories: OpenSim ``.trc`` files in and out, units and vertical axis.

A :class:`MarkerData` holds ``xyz (T, M, 3)`` in **metres**, in OpenSim's axes (**Y up**), with NaN
where a marker was not seen in a frame (OpenSim's IK skips such markers frame by frame).

>>> data = read_trc("subject01_walk1.trc")            # Units from the header (mm, cm, m)
>>> data = read_trc("capture.trc", units="mm", up="z")  # or given explicitly

TRC files in the wild differ from the format's description; the reader copes with the defects
seen in OpenSim's shipped examples: doubled tabs in the header (Rajagopal's ``motion_capture_*``),
blank lines before the data, trailing tabs, and empty fields for missing markers.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from ..errors import MotionError
from .storage import atomic_write_text

__all__ = ["MarkerData", "read_markers", "read_trc", "write_trc", "UNIT_SCALE", "unit_scale", "to_y_up", "detect_up_axis"]

# metres per unit
UNIT_SCALE = {"m": 1.0, "meter": 1.0, "meters": 1.0, "metre": 1.0, "metres": 1.0,
              "cm": 0.01, "centimeters": 0.01, "mm": 0.001, "millimeters": 0.001,
              "in": 0.0254, "inch": 0.0254, "inches": 0.0254}


@dataclass
class MarkerData:
    """Marker trajectories: ``time (T,)`` s, ``names`` (M), ``xyz (T, M, 3)`` m, Y up, NaN = missing."""
    time: np.ndarray
    names: list[str]
    xyz: np.ndarray
    rate: float
    units: str = "m"            # the units of the file it came from
    up: str = "y"               # the vertical axis of the file it came from
    file: str = ""
    header: dict[str, str] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.time)

    def index(self, names) -> list[int]:
        """Column indices of ``names``; a name the data lacks raises MotionError."""
        where = {n: i for i, n in enumerate(self.names)}
        missing = [n for n in names if n not in where]
        if missing:
            raise MotionError(f"{self.file or 'marker data'}: no markers {missing}; it has "
                              f"{self.names}")
        return [where[n] for n in names]

    def window(self, start: float | None = None, end: float | None = None) -> "MarkerData":
        """The frames nearest to ``start`` .. ``end`` (as OpenSim's tools pick their rows)."""
        i0 = 0 if start is None else int(np.abs(self.time - start).argmin())
        i1 = len(self.time) - 1 if end is None else int(np.abs(self.time - end).argmin())
        if i1 < i0:
            raise MotionError(f"{self.file}: time range [{start}, {end}] is empty (data covers "
                              f"{self.time[0]:g}..{self.time[-1]:g} s)")
        return MarkerData(self.time[i0:i1 + 1], list(self.names), self.xyz[i0:i1 + 1], self.rate,
                          self.units, self.up, self.file, dict(self.header))

    def select(self, names) -> "MarkerData":
        idx = self.index(names)
        return MarkerData(self.time, list(names), self.xyz[:, idx], self.rate, self.units, self.up,
                          self.file, dict(self.header))


def unit_scale(units: str, where: str = "") -> float:
    """Metres per ``units`` (m, cm, mm, in); unknown units raise MotionError."""
    key = units.strip().lower()
    if key not in UNIT_SCALE:
        raise MotionError(f"{where}: unknown length units {units!r}; expected one of "
                          f"m, cm, mm, in — pass units=... (CLI: --units) to say which")
    return UNIT_SCALE[key]


def to_y_up(xyz: np.ndarray, up: str) -> np.ndarray:
    """Rotate ``(..., 3)`` points from a frame with vertical axis ``up`` ('x','y','z', optionally
    with a '-' sign) to OpenSim's Y-up frame, keeping the frame right-handed.

    Z up (most C3D labs) becomes Y up by a -90 deg rotation about X: ``(x, y, z) -> (x, z, -y)``.
    """
    up = up.strip().lower()
    sign = -1.0 if up.startswith("-") else 1.0
    axis = up.lstrip("+-")
    xyz = np.asarray(xyz, dtype=float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    if axis == "y":
        out = np.stack([x, y, z], -1) if sign > 0 else np.stack([x, -y, -z], -1)
    elif axis == "z":
        out = np.stack([x, z, -y], -1) if sign > 0 else np.stack([x, -z, y], -1)
    elif axis == "x":
        out = np.stack([-y, x, z], -1) if sign > 0 else np.stack([y, -x, z], -1)
    else:
        raise MotionError(f"unknown vertical axis {up!r}; expected x, y or z (optionally -x ...)")
    return out


def detect_up_axis(xyz: np.ndarray) -> str:
    """The vertical axis of marker data ``(T, M, 3)``: the axis along which the markers of one frame
    spread most (a standing or walking body is taller than it is wide or deep), taken as the
    median over frames; its sign puts the markers above the floor (lab origins lie on the floor,
    so the highest marker is farther from 0 than the lowest). Returns 'x', 'y', 'z' or with a
    leading '-'."""
    seen = np.isfinite(xyz).all(-1)                                      # (T, M)
    if seen.sum(1).max(initial=0) < 2:
        raise MotionError("cannot detect the vertical axis: no frame has two markers seen; "
                          "give it (up='y', 'z', ...; CLI: --up)")
    xyz = xyz[seen.sum(1) >= 2]
    spread = np.nanmax(xyz, axis=1) - np.nanmin(xyz, axis=1)          # (T, 3)
    axis = int(np.nanargmax(np.nanmedian(spread, axis=0)))
    v = xyz[..., axis]
    lo, hi = np.nanmin(v, axis=1), np.nanmax(v, axis=1)
    sign = "" if np.nanmedian(hi + lo) >= 0 else "-"
    return sign + "xyz"[axis]


def _fields(line: str) -> list[str]:
    return [x.strip() for x in line.rstrip("\r\n").split("\t")]


def read_trc(path: str | os.PathLike, *, units: str | None = None, up: str | None = "y"
             ) -> MarkerData:
    """Read an OpenSim ``.trc`` marker file (a path or a data key, see :func:`torchmsk.resolve`).

    Args:
        units: the file's length units when its header lacks them or is wrong ('m', 'cm', 'mm',
            'in'); default: the header's ``Units``.
        up: the file's vertical axis ('y' — OpenSim's convention and the default —, 'z', 'x',
            '-y' ...), or None to detect it from the data (:func:`detect_up_axis`).
    Returns:
        :class:`MarkerData` in metres, Y up; missing samples (empty fields, NaN) are NaN.
    Raises:
        MotionError naming the file and line for a malformed header or row, unknown units.
    """
    from ..data import resolve
    path = os.fspath(resolve(path))
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            lines = f.read().splitlines()
    except OSError as e:
        raise MotionError(f"cannot read marker file {path}: {e}") from None
    if len(lines) < 5 or not lines[0].lower().startswith("pathfiletype"):
        raise MotionError(f"{path}:1: not a .trc file (the first line must start with "
                          f"'PathFileType')")
    keys = lines[1].split()
    values = lines[2].split()
    if len(values) < len(keys):
        # the Units field may be empty; keep the keys we can pair
        values = values + [""] * (len(keys) - len(values))
    header = dict(zip(keys, values))
    names_line = _fields(lines[3])
    if len(names_line) < 2 or names_line[0].lower().rstrip("#") != "frame":
        raise MotionError(f"{path}:4: expected 'Frame#<TAB>Time<TAB>marker names', got "
                          f"{lines[3][:60]!r}")
    names = [n for n in names_line[2:] if n]
    n_markers = len(names)
    declared = header.get("NumMarkers", "")
    if declared.isdigit() and int(declared) != n_markers:
        raise MotionError(f"{path}:4: header says NumMarkers={declared} but line 4 names "
                          f"{n_markers} markers")
    n_cols = 2 + 3 * n_markers
    rows, frame_lines = [], []
    for lineno, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        parts = _fields(line)
        while len(parts) > n_cols and parts[-1] == "":
            parts.pop()
        if len(parts) != n_cols:
            ws = line.split()
            if len(ws) != n_cols:
                raise MotionError(f"{path}:{lineno}: {len(parts)} fields but Frame#, Time and 3 x "
                                  f"{n_markers} coordinates make {n_cols}")
            parts = ws
        try:
            rows.append([float(x) if x not in ("", "nan", "NaN") else np.nan for x in parts])
        except ValueError:
            raise MotionError(f"{path}:{lineno}: non-numeric field in {line[:80]!r}") from None
        frame_lines.append(lineno)
    if not rows:
        raise MotionError(f"{path}: no data rows after the two header lines of column labels")
    table = np.asarray(rows, dtype=float)
    time = table[:, 1].copy()
    try:
        rate = float(header.get("DataRate", "nan") or "nan")
    except ValueError:
        raise MotionError(f"{path}:3: DataRate {header['DataRate']!r} is not a number") from None
    if not rate > 0:
        rate = float("nan")           # unusable: the rate then comes from the Time column
    if not np.all(np.isfinite(time)):
        if not np.isfinite(rate):
            raise MotionError(f"{path}: the Time column has gaps and the header gives no DataRate")
        time = (table[:, 0] - table[0, 0]) / rate
    if len(time) > 1 and not np.all(np.diff(time) > 0):
        k = int(np.argmax(~(np.diff(time) > 0)))
        raise MotionError(f"{path}:{frame_lines[k + 1]}: time does not increase "
                          f"({time[k + 1]} after {time[k]})")
    if not np.isfinite(rate) and len(time) > 1:
        rate = float(1.0 / np.median(np.diff(time)))
    file_units = units or header.get("Units", "")
    if not file_units:
        raise MotionError(f"{path}:3: the header gives no Units; pass units='mm' (or 'm', 'cm')")
    scale = unit_scale(file_units, f"{path}:3")
    xyz = table[:, 2:].reshape(len(time), n_markers, 3) * scale
    if up is None:
        up = detect_up_axis(xyz)
    xyz = to_y_up(xyz, up)
    return MarkerData(time, names, xyz, rate, file_units, up, path, header)


def write_trc(path: str | os.PathLike, data: MarkerData, *, units: str = "mm") -> None:
    """Write ``data`` (metres, Y up) as an OpenSim ``.trc`` in ``units``; NaN samples are written as
    empty fields, as motion-capture software does. Atomic."""
    scale = unit_scale(units, os.fspath(path))
    T, M = data.xyz.shape[:2]
    rate = data.rate if np.isfinite(data.rate) else (1.0 / np.median(np.diff(data.time))
                                                      if T > 1 else 1.0)
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{os.path.basename(os.fspath(path))}",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
             "OrigDataStartFrame\tOrigNumFrames",
             f"{rate:g}\t{rate:g}\t{T}\t{M}\t{units}\t{rate:g}\t1\t{T}",
             "Frame#\tTime\t" + "\t".join(f"{n}\t\t" for n in data.names).rstrip("\t"),
             "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(M)),
             ""]
    values = data.xyz.reshape(T, 3 * M) / scale
    for k in range(T):
        cells = ["" if not np.isfinite(v) else f"{v:.6f}" for v in values[k]]
        lines.append(f"{k + 1}\t{data.time[k]:.6f}\t" + "\t".join(cells))
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_markers(path: str | os.PathLike, *, units: str | None = None, up: str | None = None) -> "MarkerData":
    """A marker file by its extension: ``.trc`` (:func:`read_trc`) or ``.c3d``
    (:func:`~torchmsk.io.c3d.read_c3d`, needs ezc3d). ``up``: None takes each format's default
    (TRC: OpenSim's Y up; C3D: detected from the data), ``"auto"`` detects it for both, an axis
    is taken as given; ``units`` as the readers take it."""
    name = os.fspath(path)
    c3d = name.lower().endswith(".c3d")
    if not (c3d or name.lower().endswith(".trc")):
        raise MotionError(f"{name}: expected a .trc or .c3d marker file")
    axis = None if up == "auto" else (up if up is not None else (None if c3d else "y"))
    if c3d:
        from .c3d import read_c3d
        return read_c3d(name, units=units, up=axis)
    return read_trc(name, units=units, up=axis)
