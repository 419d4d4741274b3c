"""What a run writes (writing only; the static optimisation comes from the stages). Every file
is written atomically; :mod:`torchmsk.io.rundir` holds the contract the renderer reads."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..dynamics.labels import coordinate_force_labels
from ..io.grf import write_ground_reactions
from ..io.motion import write_motion
from ..io.rundir import GroundFrame, write_ground_json
from ..io.storage import atomic_write_text, write_storage
from ..metrics.grf import grf_realizability
from ..optim.converter import Conversion
from ..optim.feasibility import actuated_coordinates
from .problem import Problem

__all__ = ["write_conversion", "write_repetitions", "ground_reactions_report"]


def _ground_frames(problem: Problem, conv: Conversion) -> list[GroundFrame]:
    from scipy.spatial import ConvexHull
    b = conv.terms.balance
    frames = []
    contact = b.contact.cpu().numpy()
    pts = b.points.detach().cpu().numpy()
    zmp = b.zmp.detach().cpu().numpy()
    lp, lf = b.loads.point.detach().cpu().numpy(), b.loads.force.detach().cpu().numpy()
    s = b.s.detach().norm(dim=-1).cpu().numpy()
    plane = problem.contact.plane
    for t in range(len(contact)):
        c = pts[t][contact[t]]
        poly = c
        if len(c) >= 3:
            uv = plane.to_plane(torch.as_tensor(c)).numpy()
            try:
                poly = c[ConvexHull(uv).vertices]
            except Exception:  # collinear points: the segment itself
                poly = c
        frames.append(GroundFrame(c, poly, zmp[t] if contact[t].any() else None, lp[t], lf[t], float(s[t])))
    return frames


def ground_reactions_report(problem: Problem, conv: Conversion) -> dict:
    """:func:`~torchmsk.metrics.grf.grf_realizability` of the ground reactions a conversion
    writes (``grf.mot``), each foot against its own points in contact."""
    b = conv.terms.balance
    feet = torch.unique(problem.contact.foot)          # the loads' order (right, left)
    support = b.contact[:, None, :] & (problem.contact.foot[None, None, :] == feet[None, :, None])
    return grf_realizability(b.loads, problem.contact.plane, b.points, support,
                             names=[("right", "left")[int(f)] for f in feet])


def write_conversion(folder: Path, problem: Problem, conv: Conversion, so, *, name: str = "converted") -> dict:
    """The converted motion and what it needs: motion, activations/forces (``so``, its static
    optimisation), ground reactions, ground.json, torques, residuals, history. Returns
    :func:`ground_reactions_report` of the ground reactions written (for ``report.json``)."""
    model = problem.model
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    times = conv.times.detach().cpu().numpy()
    write_motion(folder / f"motion_{name}.mot", model, times, conv.q)
    labels = so.muscle_names + so.actuator_names
    write_storage(folder / "activations.sto", times, labels,
                  torch.cat([so.activation, so.controls], -1).cpu().numpy(), name="Activations")
    write_storage(folder / "forces.sto", times, labels,
                  torch.cat([so.force, so.actuator_force], -1).cpu().numpy(), name="Forces")
    write_ground_reactions(folder / "grf.mot", folder / "grf.xml", times, model,
                           conv.terms.balance.loads, ["right", "left"])
    write_ground_json(folder / "ground.json", times, _ground_frames(problem, conv),
                      contact_points=problem.contact.names, contact=conv.terms.balance.contact.cpu().numpy())
    write_storage(folder / "torques.sto", times, coordinate_force_labels(model),
                  conv.terms.tau.detach().cpu().numpy(), name="Inverse Dynamics Generalized Forces")
    act = actuated_coordinates(model)
    cols = [model.coordinate_names[i] for i in act] + ["balance_x", "balance_y", "balance_z"]
    write_storage(folder / "residuals.sto", times, cols,
                  torch.cat([conv.terms.tau_ext.detach(), conv.terms.balance.s.detach()], -1).cpu().numpy(),
                  name="Residuals")
    keys = ["objective", "J", "tau_ext_rms", "balance_rms", "zmp_inside_fraction"]
    lines = ["iteration,stage," + ",".join(keys)]
    lines += [f"{h['iteration']},{h['stage']}," + ",".join(f"{h[k]:.6g}" for k in keys) for h in conv.history]
    atomic_write_text(folder / "history.csv", "\n".join(lines) + "\n")
    return ground_reactions_report(problem, conv)


def write_repetitions(folder: Path, muscle_names: list[str], rows: list[dict]) -> None:
    """A fatigue run's ``repetitions.csv`` (every repetition's numbers) and ``fatigue.sto`` (each
    muscle's fatigue, 1 − force scale, per repetition)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    keys = [k for k in rows[-1] if k not in ("repetition", "fatigue")]
    lines = ["repetition," + ",".join(keys)]
    lines += [f"{r['repetition']}," + ",".join(str(r[k]) for k in keys) for r in rows]
    atomic_write_text(folder / "repetitions.csv", "\n".join(lines) + "\n")
    write_storage(folder / "fatigue.sto", [r["repetition"] for r in rows], muscle_names,
                  np.array([r["fatigue"] for r in rows]), name="Fatigue")
