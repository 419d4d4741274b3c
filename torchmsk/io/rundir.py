"""The run directory: what a conversion leaves behind, and what ``torchmsk render`` draws from.

Contract (the converter writes it; every path is relative to the run directory)::

    RUN_DIR/
      run.json                  required, see below
      motion_original.mot       required: the captured motion (OpenSim .mot, coordinates of the model)
      motion_converted.mot      required unless repetitions/ exists: the converted motion, same model
      activations.sto           optional: time + one column per muscle (model muscle names), 0..1,
                                of the converted motion (columns may be a subset; others are grey-red)
      activations_original.sto  optional: the same for the original motion
      ground.json               optional: contacts, support polygon, ZMP and GRFs per frame of the
                                converted motion (schema below)
      ground_original.json      optional: the same for the original motion
      residuals.sto             optional: time + tau_ext per coordinate (columns = coordinate names,
                                N m or N) + the balance violation tau+ (columns balance_x,
                                balance_y, balance_z, N m) of the converted motion
      residuals_original.sto    optional: the same for the original motion
      history.csv               optional: the optimisation, header ``iteration[,stage],J[,<term>...]``
                                (e.g. J_tau_ext, J_balance), one row per iteration
      repetitions/              optional, fatigue runs:
        rep_001/motion_converted.mot   the motion after repetition 1 (3 digits, from 1); each
        rep_020/...                    rep folder may also hold activations.sto and ground.json
        fatigue.sto             optional: "time" column = repetition number, one column per
                                muscle: fatigue in [0, 1] = 1 - F_max(now) / F_max(fresh)

``run.json``::

    {"model": "<.osim: a path, absolute or relative to RUN_DIR, or a data key>",
     "effect": {"name": "none" | "fatigue" | "injury" | "slope" | "spring" | ..., ...parameters},
     "gravity": [gx, gy, gz],           # m/s^2, ground frame, the world of the converted motion
     "gravity_original": [gx, gy, gz],  # optional; default: the model's gravity
     "title": "...",                    # optional, drawn on videos
     "labels": {"original": "...", "converted": "..."},   # optional panel labels
     "ground_height": 0.0,              # optional: the ground plane is y = ground_height
     "ground_velocity": [vx, vy, vz]}   # optional: the ground surface's velocity (treadmill belt)

``ground.json`` (``version`` 1)::

    {"version": 1,
     "time": [t0, t1, ...],                                  # s, T entries
     "frames": [                                             # T entries, each:
        {"contacts": [[x, y, z], ...],                       # foot points touching the ground (m)
         "support_polygon": [[x, y, z], ...],                # convex, in order; [] in flight
         "zmp": [x, y, z] | null,                            # zero-moment point (m)
         "grf": [{"point": [x, y, z], "force": [fx, fy, fz]}, ...],   # N, applied at point
         "balance_violation": 0.0}, ...],                    # optional: |tau+| (N m)
     "contact_points": ["calcn_r_heel", ...],                # optional: K contact point names
     "contact": [[0, 1, ...], ...]}                          # optional: (T, K) contact labels

All positions are in the model's ground frame (metres), as OpenSim writes them.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..data import resolve
from ..errors import ConfigError, DataNotFoundError, MotionError
from .motion import Motion, read_motion
from .storage import Storage, atomic_write_text, read_storage

__all__ = ["GroundFrame", "GroundTrack", "RunDir", "read_run_dir", "read_ground_json",
           "write_ground_json", "write_run_json", "check_activations", "REQUIRED"]

REQUIRED = ("run.json", "motion_original.mot")


@dataclass
class GroundFrame:
    """One frame of ``ground.json``: contact points ``(K, 3)``, support polygon ``(V, 3)`` in
    order, ZMP ``(3,)`` or None, GRFs ``grf_forces (G, 3)`` at ``grf_points (G, 3)``."""
    contacts: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    polygon: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    zmp: np.ndarray | None = None
    grf_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    grf_forces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    balance_violation: float | None = None


@dataclass
class GroundTrack:
    """``ground.json`` read: ``time (T,)`` and one :class:`GroundFrame` per time."""
    time: np.ndarray
    frames: list[GroundFrame]

    def at(self, times) -> list[GroundFrame]:
        """The frames nearest to ``times`` (lists of points are not interpolated)."""
        times = np.asarray(times, dtype=float).reshape(-1)
        return [self.frames[i] for i in np.abs(self.time[None] - times[:, None]).argmin(1)]


def _points(value, where: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(value if value is not None else [], dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, 3))
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and len(a) != n):
        raise ConfigError(f"{where}: expected a list of [x, y, z] points, got shape {a.shape}")
    return a


def read_ground_json(path: str | os.PathLike) -> GroundTrack:
    """Read a ``ground.json`` (schema in the module doc).

    Raises:
        ConfigError: malformed content, naming the file, frame and key.
    """
    where = str(path)
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ConfigError(f"{where}: not valid JSON ({e})") from e
    if data.get("version", 1) != 1:
        raise ConfigError(f"{where}: version {data.get('version')!r} is not supported (1 is)")
    time = np.asarray(data.get("time", []), dtype=np.float64)
    frames_in = data.get("frames", [])
    if len(time) != len(frames_in) or len(time) == 0:
        raise ConfigError(f"{where}: 'time' ({len(time)}) and 'frames' ({len(frames_in)}) must be "
                          "non-empty lists of the same length")
    frames = []
    for i, f in enumerate(frames_in):
        w = f"{where}: frames[{i}]"
        grf = f.get("grf", []) or []
        try:
            gp = _points([g["point"] for g in grf], f"{w}.grf[].point")
            gf = _points([g["force"] for g in grf], f"{w}.grf[].force")
        except (KeyError, TypeError):
            raise ConfigError(f"{w}.grf: each entry needs 'point' and 'force'") from None
        zmp = f.get("zmp")
        bv = f.get("balance_violation")
        frames.append(GroundFrame(
            contacts=_points(f.get("contacts"), f"{w}.contacts"),
            polygon=_points(f.get("support_polygon"), f"{w}.support_polygon"),
            zmp=None if zmp is None else _points([zmp], f"{w}.zmp")[0],
            grf_points=gp, grf_forces=gf, balance_violation=None if bv is None else float(bv)))
    return GroundTrack(time, frames)


def write_ground_json(path: str | os.PathLike, time, frames: list[GroundFrame], *,
                      contact_points: list[str] | None = None, contact=None) -> None:
    """Write a ``ground.json`` (atomically) from ``time (T,)`` and T :class:`GroundFrame`; with
    ``contact_points`` (K names) and ``contact (T, K)`` bool, also the contact labels used."""
    def pts(a) -> list:
        return np.round(np.asarray(a, dtype=float).reshape(-1, 3), 6).tolist()

    out = []
    for f in frames:
        entry = {"contacts": pts(f.contacts), "support_polygon": pts(f.polygon),
                 "zmp": None if f.zmp is None else pts(f.zmp)[0],
                 "grf": [{"point": p, "force": F} for p, F in zip(pts(f.grf_points), pts(f.grf_forces))]}
        if f.balance_violation is not None:
            entry["balance_violation"] = round(float(f.balance_violation), 6)
        out.append(entry)
    doc = {"version": 1, "time": np.round(np.asarray(time, float), 6).tolist(), "frames": out}
    if contact_points is not None:
        doc["contact_points"] = list(contact_points)
        doc["contact"] = np.asarray(contact, dtype=bool).astype(int).tolist()
    atomic_write_text(path, json.dumps(doc) + "\n")


def write_run_json(run_dir: str | os.PathLike, model: str, *, effect: dict | None = None,
                   gravity=(0.0, -9.80665, 0.0), **extra) -> Path:
    """Write ``RUN_DIR/run.json`` (``extra``: gravity_original, title, labels, ground_height)."""
    path = Path(run_dir) / "run.json"
    info = {"model": str(model), "effect": effect or {"name": "none"},
            "gravity": [float(g) for g in gravity], **extra}
    atomic_write_text(path, json.dumps(info, indent=2) + "\n")
    return path


@dataclass
class RunDir:
    """A run directory, read. Optional parts are None (or empty) when absent."""
    path: Path
    info: dict
    model_file: Path
    original: Motion
    converted: Motion | None
    activations: Storage | None = None
    activations_original: Storage | None = None
    ground: GroundTrack | None = None
    ground_original: GroundTrack | None = None
    residuals: Storage | None = None
    residuals_original: Storage | None = None
    history: dict[str, np.ndarray] | None = None
    repetitions: dict[int, Path] = field(default_factory=dict)
    fatigue: Storage | None = None

    @property
    def gravity(self) -> np.ndarray:
        return np.asarray(self.info["gravity"], dtype=np.float64)

    @property
    def title(self) -> str:
        return str(self.info.get("title", "") or self.path.name)

    def label(self, which: str) -> str:
        return str((self.info.get("labels") or {}).get(which, which))

    def repetition(self, n: int) -> tuple[Motion, Storage | None, GroundTrack | None]:
        """The converted motion after repetition ``n``, with its activations and ground data."""
        if n not in self.repetitions:
            have = ", ".join(map(str, sorted(self.repetitions))) or "none"
            raise ConfigError(f"{self.path}: no repetitions/rep_{n:03d}/ (repetitions present: {have})")
        folder = self.repetitions[n]
        return (read_motion(folder / "motion_converted.mot"), _optional_storage(folder / "activations.sto"),
                read_ground_json(folder / "ground.json") if (folder / "ground.json").is_file() else None)


def _optional_storage(path: Path) -> Storage | None:
    return read_storage(path) if path.is_file() else None


def _read_history(path: Path) -> dict[str, np.ndarray] | None:
    if not path.is_file():
        return None
    lines = [x for x in path.read_text(encoding="utf-8").splitlines() if x.strip()]
    names = [x.strip() for x in lines[0].split(",")]
    if not names or names[0] != "iteration" or "J" not in names:
        raise ConfigError(f"{path}: the header must start with 'iteration' and include 'J', got {lines[0]!r}")
    keep = [i for i, n in enumerate(names) if n != "stage"]     # the optimiser stage's name (text)
    try:
        rows = np.array([[float(v) for i, v in enumerate(line.split(",")) if i in keep] for line in lines[1:]],
                        dtype=np.float64)
    except ValueError as e:
        raise ConfigError(f"{path}: non-numeric value ({e})") from None
    rows = rows.reshape(-1, len(keep))
    return {names[i]: rows[:, j] for j, i in enumerate(keep)}


def _model_file(run: Path, info: dict) -> Path:
    name = info.get("model")
    if not name:
        raise ConfigError(f"{run / 'run.json'}: key 'model' (the .osim path or data key) is missing")
    local = run / name
    if local.is_file():
        return local
    try:
        return resolve(name)
    except DataNotFoundError as e:
        raise DataNotFoundError(f"{run / 'run.json'}: model {name!r}: {e}") from None


def read_run_dir(path: str | os.PathLike) -> RunDir:
    """Read a run directory (contract in the module doc).

    Raises:
        DataNotFoundError: the directory, ``run.json``, a motion or the model is missing.
        ConfigError / MotionError: a file is malformed (the message names it).
    """
    run = Path(path).expanduser()
    if not run.is_dir():
        raise DataNotFoundError(f"run directory {run} does not exist (expected a folder with "
                                f"{', '.join(REQUIRED)} and motion_converted.mot)")
    for name in REQUIRED:
        if not (run / name).is_file():
            raise DataNotFoundError(f"{run}: {name} is missing; a run directory holds "
                                    f"{', '.join(REQUIRED)} and motion_converted.mot "
                                    "(see torchmsk.io.rundir)")
    try:
        info = json.loads((run / "run.json").read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ConfigError(f"{run / 'run.json'}: not valid JSON ({e})") from e
    gravity = info.get("gravity")
    if gravity is None or len(gravity) != 3:
        raise ConfigError(f"{run / 'run.json'}: 'gravity' must be [gx, gy, gz] (m/s^2), got {gravity!r}")
    reps: dict[int, Path] = {}
    rep_root = run / "repetitions"
    if rep_root.is_dir():
        for d in sorted(rep_root.glob("rep_*")):
            if (d / "motion_converted.mot").is_file() and d.name[4:].isdigit():
                reps[int(d.name[4:])] = d
    converted = None
    if (run / "motion_converted.mot").is_file():
        converted = read_motion(run / "motion_converted.mot")
    elif not reps:
        raise DataNotFoundError(f"{run}: motion_converted.mot is missing (and there is no "
                                "repetitions/rep_XXX/motion_converted.mot)")
    ground = lambda name: read_ground_json(run / name) if (run / name).is_file() else None
    return RunDir(
        path=run, info=info, model_file=_model_file(run, info),
        original=read_motion(run / "motion_original.mot"), converted=converted,
        activations=_optional_storage(run / "activations.sto"),
        activations_original=_optional_storage(run / "activations_original.sto"),
        ground=ground("ground.json"), ground_original=ground("ground_original.json"),
        residuals=_optional_storage(run / "residuals.sto"),
        residuals_original=_optional_storage(run / "residuals_original.sto"),
        history=_read_history(run / "history.csv"), repetitions=reps,
        fatigue=_optional_storage(rep_root / "fatigue.sto"))


def check_activations(storage: Storage, muscle_names: list[str]) -> None:
    """Activation columns must name model muscles (other columns, such as reserve actuators, are
    ignored) and lie in [0, 1]."""
    cols = [i for i, x in enumerate(storage.labels) if x in set(muscle_names)]
    if not cols:
        raise MotionError(f"{storage.file}: no column names a muscle of the model (first columns: "
                          f"{storage.labels[:3]}); columns must be muscle names")
    values = storage.data[:, cols]
    finite = values[np.isfinite(values)]
    if finite.size and (finite.min() < -1e-6 or finite.max() > 1 + 1e-6):
        raise MotionError(f"{storage.file}: activations must lie in [0, 1], found "
                          f"{finite.min():.3g}..{finite.max():.3g}")
