"""OpenSim Storage files (``.mot`` / ``.sto``): a header, ``endheader``, column labels, numbers.

:func:`read_storage` reads both the OpenSim 3 (``name`` line, ``nRows=``, ``nColumns=``) and
OpenSim 4 (``version=``, ``DataType=``) headers; :func:`write_storage` writes files that OpenSim's
``Storage`` and ``TimeSeriesTable`` read back, atomically (a temporary file renamed into place).
"""
from __future__ import annotations

import os
import tempfile
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..errors import MotionError

__all__ = ["Storage", "read_storage", "write_storage", "atomic_write_text"]


@dataclass
class Storage:
    """A table of time series: ``time (T,)``, ``labels`` (n) and ``data (T, n)`` without the time column."""
    name: str
    time: np.ndarray
    labels: list[str]
    data: np.ndarray
    header: dict[str, str] = field(default_factory=dict)
    file: str = ""

    @property
    def in_degrees(self) -> bool:
        return self.header.get("inDegrees", "no").strip().lower() in ("yes", "true", "1")

    def column(self, label: str) -> np.ndarray:
        try:
            return self.data[:, self.labels.index(label)]
        except ValueError:
            raise MotionError(f"{self.file or self.name}: no column {label!r}") from None


def read_storage(path: str | os.PathLike) -> Storage:
    """Read an OpenSim ``.mot``/``.sto`` file.

    Raises MotionError naming the file and line for a missing ``endheader``, a row with the wrong
    number of values, non-numeric values or a non-increasing time column. NaN values are kept
    (callers decide; :func:`torchmsk.motion_coordinates` rejects them). A header ``nRows`` that
    disagrees with the data (a known defect of some shipped files) is a warning.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            lines = f.read().splitlines()
    except OSError as e:
        raise MotionError(f"cannot read motion file {path}: {e}") from None
    header: dict[str, str] = {}
    name = os.path.splitext(os.path.basename(path))[0]
    end = None
    for i, line in enumerate(lines):
        s = line.strip()
        if s.lower() == "endheader":
            end = i
            break
        if "=" in s:
            k, _, v = s.partition("=")
            header[k.strip()] = v.strip()
        elif s and i == 0:
            name = s
    if end is None:
        raise MotionError(f"{path}: no 'endheader' line; not an OpenSim .mot/.sto file")
    rows = [(i, l) for i, l in enumerate(lines[end + 1:], start=end + 2) if l.strip()]
    if not rows:
        raise MotionError(f"{path}: no column labels after 'endheader'")
    label_line = rows[0][1]
    labels = [x.strip() for x in label_line.split("\t")] if "\t" in label_line else label_line.split()
    labels = [x for x in labels if x != ""]
    if not labels or labels[0].lower() != "time":
        raise MotionError(f"{path}:{rows[0][0]}: the first column must be 'time', got {labels[:1]}")
    n = len(labels)
    if len(rows) < 2:
        raise MotionError(f"{path}:{rows[0][0]}: no data rows after the column labels")
    values = np.empty((len(rows) - 1, n))
    for r, (lineno, line) in enumerate(rows[1:]):
        parts = line.split()
        if len(parts) != n:
            raise MotionError(f"{path}:{lineno}: {len(parts)} values but {n} column labels")
        try:
            values[r] = [float(x) for x in parts]
        except ValueError:
            raise MotionError(f"{path}:{lineno}: non-numeric value in row {line[:80]!r}") from None
    time = values[:, 0].copy()
    if not np.all(np.isfinite(time)):
        k = int(np.argmax(~np.isfinite(time)))
        raise MotionError(f"{path}:{rows[k + 1][0]}: time is {time[k]}; every row needs a finite time")
    if len(time) > 1 and not np.all(np.diff(time) > 0):
        k = int(np.argmax(~(np.diff(time) > 0)))
        raise MotionError(f"{path}: time does not increase at row {k + 2} (t={time[k + 1]} after {time[k]})")
    declared = header.get("nRows")
    if declared is not None and declared.isdigit() and int(declared) != len(time):
        warnings.warn(f"{path}: header says nRows={declared} but the file holds {len(time)} rows; "
                      f"using the rows present", stacklevel=2)
    return Storage(name, time, labels[1:], values[:, 1:], header, path)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically: a reader never sees a partial file."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=os.path.basename(path) + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)       # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_storage(path: str | os.PathLike, time, labels: list[str], data, *, name: str | None = None,
                  in_degrees: bool = False, header: dict[str, str] | None = None) -> None:
    """Write an OpenSim Storage file (``.mot`` or ``.sto``).

    Args:
        time: ``(T,)`` seconds; data: ``(T, n)``; labels: the ``n`` column names (without time).
        in_degrees: what the header's ``inDegrees`` says about rotational columns.
        header: extra ``key=value`` header lines.
    """
    time = np.asarray(time, dtype=float).reshape(-1)
    data = np.asarray(data, dtype=float).reshape(len(time), -1)
    if data.shape[1] != len(labels):
        raise MotionError(f"{path}: {data.shape[1]} data columns but {len(labels)} labels")
    lines = [name or os.path.splitext(os.path.basename(os.fspath(path)))[0], "version=1",
             f"nRows={len(time)}", f"nColumns={len(labels) + 1}",
             f"inDegrees={'yes' if in_degrees else 'no'}"]
    lines += [f"{k}={v}" for k, v in (header or {}).items()]
    lines += ["endheader", "\t".join(["time", *labels])]
    table = np.column_stack([time, data])
    lines += ["\t".join(f"{v:.12g}" for v in row) for row in table]
    atomic_write_text(path, "\n".join(lines) + "\n")
