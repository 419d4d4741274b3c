"""OpenSim's InverseDynamicsTool, step by step: prepare the coordinates of a motion (optional
low-pass filter, quintic-spline derivatives) at OpenSim's time stamps, apply external loads, run
the recursive Newton–Euler algorithm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..errors import MotionError
from .filtering import opensim_storage_grid, prepare_coordinates

__all__ = ["PreparedMotion", "prepare_motion", "solve_times"]


@dataclass
class PreparedMotion:
    """Coordinates, speeds and accelerations ``(T, n_q)`` at ``time (T,)`` (numpy)."""
    time: np.ndarray
    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor


def solve_times(times: np.ndarray, lowpass_hz: float | None, time_range) -> np.ndarray:
    """The times OpenSim's ID solves at: the (padded, possibly resampled) storage grid from the
    last grid time <= start to the last <= end; the range is clipped to the data."""
    lo, hi = float(times[0]), float(times[-1])
    start, end = (lo, hi) if time_range is None else (max(lo, time_range[0]), min(hi, time_range[1]))
    if start > end:
        raise MotionError(f"time range {time_range} does not overlap the motion ({lo:g}..{hi:g} s)")
    if lowpass_hz is None:
        return times[(times >= start - 1e-9) & (times <= end + 1e-9)]
    grid = opensim_storage_grid(times, lowpass_hz)
    i0 = int(np.searchsorted(grid, start + 1e-12, side="right")) - 1
    i1 = int(np.searchsorted(grid, end + 1e-12, side="right")) - 1
    return grid[max(i0, 0):i1 + 1]


def prepare_motion(model, motion, *, lowpass_hz: float | None = None, time_range=None,
                   at: np.ndarray | None = None, missing: str = "error", unknown: str = "error"
                   ) -> PreparedMotion:
    """q, q̇, q̈ of a :class:`~torchmsk.Motion` for ``model``, as OpenSim's ID prepares them.

    Independent coordinates are filtered and differentiated (natural quintic spline); coupled
    ones follow by the chain rule inside the dynamics.
    """
    q_all = motion.to_model(model, missing=missing, unknown=unknown)
    times = np.asarray(motion.time, float)
    if len(times) < 6:
        raise MotionError(f"{motion.file}: {len(times)} frames; the quintic spline needs at least 6")
    at = solve_times(times, lowpass_hz, time_range) if at is None else np.asarray(at, float)
    q, qd, qdd = prepare_coordinates(times, q_all.cpu().numpy(), lowpass_hz=lowpass_hz, at=at)

    def t(x):
        return torch.as_tensor(x, dtype=model.dtype, device=model.device)
    return PreparedMotion(at, model.enforce_couplers(t(q)), t(qd), t(qdd))


@dataclass
class InverseDynamicsResult:
    """What :func:`run_inverse_dynamics` computed: generalized forces ``tau (T, n_q)`` at
    ``time (T,)``, and when the ground reactions were estimated, the :class:`Balance`."""
    time: np.ndarray
    tau: torch.Tensor
    balance: object | None = None
    loads: object | None = None


def run_inverse_dynamics(model, prepared: PreparedMotion, *, external_loads=None, gravity=None,
                         contact=None, extra_loads=None) -> InverseDynamicsResult:
    """OpenSim's InverseDynamicsTool on a prepared motion.

    With ``external_loads`` (an :class:`~torchmsk.io.external_loads.ExternalLoads`), the measured
    loads are applied. Without, the ground reactions are estimated by the paper's ground model
    (``contact``: a :class:`~torchmsk.dynamics.contact.GroundContact`, default one fitted to the
    motion: plane height and treadmill speed estimated, phases from height and speed).
    ``extra_loads``: further :class:`BodyLoads` (springs, ...) applied in both cases.
    """
    from .contact import GroundContact
    from .rnea import BodyLoads, body_wrenches, generalized_forces, inverse_dynamics
    g = model.gravity if gravity is None else torch.as_tensor(gravity, dtype=model.dtype, device=model.device)
    if external_loads is not None:
        measured = external_loads.body_loads(model, prepared.time, q=prepared.q)
        loads = BodyLoads.cat([measured, extra_loads])
        tau = inverse_dynamics(model, prepared.q, prepared.qd, prepared.qdd, gravity=g, loads=loads)
        return InverseDynamicsResult(prepared.time, tau, None, measured)
    wrenches = body_wrenches(model, prepared.q, prepared.qd, prepared.qdd, gravity=g)
    kin = wrenches.kinematics()
    force, moment = wrenches.net_wrench(extra_loads)
    if contact is None:
        contact = GroundContact(model).to(dtype=model.dtype, device=model.device)
        x = contact.positions(kin)
        contact.fit_plane_height(x)
    x = contact.positions(kin)
    phases = contact.phases_from_motion(x, prepared.time)
    balance = contact.balance(kin, force, moment, phases, model.center_of_mass(prepared.q, kin=kin), g)
    loads = BodyLoads.cat([balance.loads, extra_loads])
    tau = generalized_forces(model, wrenches, loads=loads)
    return InverseDynamicsResult(prepared.time, tau, balance, balance.loads)
