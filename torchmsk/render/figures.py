"""Figures of a run directory (matplotlib, no display needed): what a conversion changed.

>>> make_figures("runs/limp", "runs/limp/figures")     # every figure the run has data for

- :func:`plot_coordinates` — each coordinate, original vs converted, over time;
- :func:`plot_activations` — muscle activation heat map (muscles x time);
- :func:`plot_residuals` — |tau_ext| (the torque no muscle can make) and the balance violation
  |tau+| over time (the two terms of the paper's J, eq. 11);
- :func:`plot_objective` — J (and its terms) over optimisation iterations;
- :func:`plot_fatigue` — fatigue per muscle over repetitions (heat map);
- :func:`plot_zmp` — the ZMP path over the support polygons, seen from above.

Figures are drawn on ``matplotlib.figure.Figure`` with the Agg canvas, so importing this module
never changes pyplot's global backend.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..errors import ConfigError
from ..io.rundir import GroundTrack, RunDir, read_run_dir
from ..io.storage import Storage
from ..model.coordinates import motion_coordinates

__all__ = ["plot_coordinates", "plot_activations", "plot_residuals", "plot_objective",
           "plot_fatigue", "plot_zmp", "make_figures", "inside_polygon"]

_ORIGINAL, _CONVERTED = "#555555", "#d62728"


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, out: str | os.PathLike) -> Path:
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp)
    return out


def plot_coordinates(model, original, converted, out: str | os.PathLike, *,
                     labels: tuple[str, str] = ("original", "converted")) -> Path:
    """Every unlocked coordinate, original vs converted, on their own time axes (degrees for
    rotational coordinates, metres otherwise). ``original``/``converted``: :class:`Motion`."""
    q_o = motion_coordinates(original, model).detach().cpu().numpy()
    q_c = motion_coordinates(converted, model).detach().cpu().numpy()
    coords = [i for i, c in enumerate(model.spec.coordinates) if not c.locked]
    n = len(coords)
    cols = 4
    rows = int(np.ceil(n / cols))
    fig = _figure(3.2 * cols, 1.9 * rows)
    for k, i in enumerate(coords):
        ax = fig.add_subplot(rows, cols, k + 1)
        c = model.spec.coordinates[i]
        scale = np.degrees(1.0) if c.motion_type == "rotational" else 1.0
        ax.plot(original.time, q_o[:, i] * scale, color=_ORIGINAL, lw=1.2, label=labels[0])
        ax.plot(converted.time, q_c[:, i] * scale, color=_CONVERTED, lw=1.2, label=labels[1])
        ax.set_title(f"{c.name} ({'deg' if scale != 1.0 else 'm'})", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.ticklabel_format(axis="y", useOffset=False)
        if k == 0:
            ax.legend(fontsize=7, loc="best")
    fig.supxlabel("time (s)", fontsize=8)
    return _save(fig, out)


def plot_activations(activations: Storage, muscle_names: list[str], out: str | os.PathLike, *,
                     title: str = "muscle activation") -> Path:
    """Heat map of activations ``(muscles x time)`` for the model's muscles the file has."""
    cols = [j for j, n in enumerate(activations.labels) if n in muscle_names]
    if not cols:
        raise ConfigError(f"{activations.file}: no column names a model muscle")
    names = [activations.labels[j] for j in cols]
    data = activations.data[:, cols].T
    fig = _figure(9, max(3.0, 0.11 * len(names) + 1.0))
    ax = fig.add_subplot()
    im = ax.imshow(data, aspect="auto", cmap="magma", vmin=0.0, vmax=1.0, interpolation="nearest",
                   extent=[activations.time[0], activations.time[-1], len(names) - 0.5, -0.5])
    ax.set_yticks(range(len(names)), names, fontsize=max(4, min(8, 600 // max(len(names), 1))))
    ax.set_xlabel("time (s)")
    ax.set_title(title)
    fig.colorbar(im, ax=ax, label="activation")
    return _save(fig, out)


def _residual_norms(residuals: Storage) -> tuple[np.ndarray, np.ndarray | None]:
    """|tau_ext| over the coordinate columns and |tau+| over balance_x/y/z (None if absent)."""
    balance = [j for j, n in enumerate(residuals.labels) if n in ("balance_x", "balance_y", "balance_z")]
    torque = [j for j in range(len(residuals.labels)) if j not in balance]
    tau = np.linalg.norm(residuals.data[:, torque], axis=1)
    s = np.linalg.norm(residuals.data[:, balance], axis=1) if balance else None
    return tau, s


def plot_residuals(out: str | os.PathLike, converted: Storage, original: Storage | None = None,
                   *, labels: tuple[str, str] = ("original", "converted")) -> Path:
    """|tau_ext| and the balance violation |tau+| over time (residuals.sto, see rundir)."""
    fig = _figure(8, 4.5)
    ax1, ax2 = fig.subplots(2, 1, sharex=False)
    for storage, color, label in ((original, _ORIGINAL, labels[0]), (converted, _CONVERTED, labels[1])):
        if storage is None:
            continue
        tau, s = _residual_norms(storage)
        ax1.plot(storage.time, tau, color=color, label=label)
        if s is not None:
            ax2.plot(storage.time, s, color=color, label=label)
    ax1.set_ylabel(r"$\|\tau_{ext}\|$ (N m)")
    ax2.set_ylabel(r"balance violation $\|\tau^+\|$ (N m)")
    ax2.set_xlabel("time (s)")
    ax1.legend(fontsize=8)
    return _save(fig, out)


def plot_objective(history: dict[str, np.ndarray], out: str | os.PathLike) -> Path:
    """J and its terms over iterations (history.csv), log scale when all are positive."""
    fig = _figure(6, 3.5)
    ax = fig.add_subplot()
    it = history["iteration"]
    for name, values in history.items():
        if name == "iteration":
            continue
        ax.plot(it, values, lw=2.0 if name == "J" else 1.0, label=name)
    values = np.concatenate([v for k, v in history.items() if k != "iteration"])
    if np.all(values > 0):
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("objective")
    ax.legend(fontsize=8)
    return _save(fig, out)


def plot_fatigue(fatigue: Storage, muscle_names: list[str], out: str | os.PathLike) -> Path:
    """Fatigue per muscle over repetitions (``repetitions/fatigue.sto``), muscles that fatigue
    at all, most fatigued first."""
    cols = [j for j, n in enumerate(fatigue.labels) if n in muscle_names]
    if not cols:
        raise ConfigError(f"{fatigue.file}: no column names a model muscle")
    data = fatigue.data[:, cols]
    order = np.argsort(-np.nanmax(data, axis=0))
    keep = [o for o in order if np.nanmax(data[:, o]) > 1e-3] or list(order[:10])
    names = [fatigue.labels[cols[o]] for o in keep]
    fig = _figure(8, max(3.0, 0.14 * len(names) + 1.2))
    ax = fig.add_subplot()
    reps = fatigue.time
    im = ax.imshow(data[:, keep].T, aspect="auto", cmap="viridis", vmin=0.0, vmax=1.0,
                   interpolation="nearest", extent=[reps[0] - 0.5, reps[-1] + 0.5, len(names) - 0.5, -0.5])
    ax.set_yticks(range(len(names)), names, fontsize=max(4, min(8, 600 // max(len(names), 1))))
    ax.set_xlabel("repetition")
    ax.set_title("fatigue per muscle (1 - F_max / F_max fresh)")
    fig.colorbar(im, ax=ax, label="fatigue")
    return _save(fig, out)


def inside_polygon(point: np.ndarray, polygon: np.ndarray) -> bool:
    """Whether ``point (3,)`` lies in ``polygon (V, 3)`` seen from above (x-z plane, even-odd
    rule; boundary counts as inside within 1e-9 m)."""
    if len(polygon) < 3:
        return False
    x, z = point[0], point[2]
    px, pz = polygon[:, 0], polygon[:, 2]
    qx, qz = np.roll(px, -1), np.roll(pz, -1)
    cross = (qx - px) * (z - pz) - (qz - pz) * (x - px)
    on_edge = (np.abs(cross) < 1e-9) & (np.minimum(px, qx) - 1e-9 <= x) & (x <= np.maximum(px, qx) + 1e-9) \
        & (np.minimum(pz, qz) - 1e-9 <= z) & (z <= np.maximum(pz, qz) + 1e-9)
    if on_edge.any():
        return True
    crosses = ((pz > z) != (qz > z)) & (x < (qx - px) * (z - pz) / np.where(qz != pz, qz - pz, 1.0) + px)
    return bool(crosses.sum() % 2)


def plot_zmp(ground: GroundTrack, out: str | os.PathLike, *, title: str = "ZMP and support polygons") -> Path:
    """The ZMP path over the support polygons, seen from above (x forward, z right); ZMP
    samples inside their frame's polygon in green, outside (balance violated) in red."""
    from matplotlib.patches import Polygon
    fig = _figure(9, 3.6)
    ax = fig.add_subplot()
    step = max(1, len(ground.frames) // 40)
    for f in ground.frames[::step]:
        if len(f.polygon) >= 3:
            ax.add_patch(Polygon(f.polygon[:, [0, 2]], closed=True, fill=True, alpha=0.08,
                                 facecolor="#2ca02c", edgecolor="#2ca02c", lw=0.6))
    zmp = [(i, f.zmp) for i, f in enumerate(ground.frames) if f.zmp is not None]
    if zmp:
        pts = np.array([z for _, z in zmp])
        ok = np.array([inside_polygon(z, ground.frames[i].polygon) for i, z in zmp])
        ax.plot(pts[:, 0], pts[:, 2], color="#999999", lw=0.8)
        ax.scatter(pts[ok, 0], pts[ok, 2], s=8, color="#2ca02c", label="ZMP inside", zorder=3)
        ax.scatter(pts[~ok, 0], pts[~ok, 2], s=8, color="#d62728", label="ZMP outside", zorder=3)
        ax.legend(fontsize=8, loc="best")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(title)
    return _save(fig, out)


def make_figures(run: RunDir | str | os.PathLike, out_dir: str | os.PathLike, *, model=None) -> list[Path]:
    """Every figure the run directory has data for, as PNGs in ``out_dir``; returns their paths."""
    from ..model.model import load_model
    run = run if isinstance(run, RunDir) else read_run_dir(run)
    model = model if model is not None else load_model(run.model_file)
    out_dir = Path(out_dir)
    labels = (run.label("original"), run.label("converted"))
    written = []
    if run.converted is not None:
        written.append(plot_coordinates(model, run.original, run.converted, out_dir / "coordinates.png",
                                        labels=labels))
    if run.activations is not None:
        written.append(plot_activations(run.activations, model.muscle_names, out_dir / "activations.png",
                                        title=f"muscle activation ({labels[1]})"))
    if run.activations_original is not None:
        written.append(plot_activations(run.activations_original, model.muscle_names,
                                        out_dir / "activations_original.png",
                                        title=f"muscle activation ({labels[0]})"))
    if run.residuals is not None:
        written.append(plot_residuals(out_dir / "residuals.png", run.residuals, run.residuals_original,
                                      labels=labels))
    if run.history is not None:
        written.append(plot_objective(run.history, out_dir / "objective.png"))
    if run.fatigue is not None:
        written.append(plot_fatigue(run.fatigue, model.muscle_names, out_dir / "fatigue.png"))
    if run.ground is not None:
        written.append(plot_zmp(run.ground, out_dir / "zmp.png", title=f"ZMP and support polygons ({labels[1]})"))
    if run.ground_original is not None:
        written.append(plot_zmp(run.ground_original, out_dir / "zmp_original.png",
                                title=f"ZMP and support polygons ({labels[0]})"))
    return written
