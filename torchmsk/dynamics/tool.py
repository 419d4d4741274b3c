"""OpenSim's InverseDynamicsTool, step by step: prepare the coordinates of a motion (optional
low-pass filter, quintic-spline derivatives) at OpenSim's time stamps, apply external loads, run
the recursive Newton–Euler algorithm.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ConfigError, MotionError
from ..model.coordinates import motion_coordinates
from .filtering import opensim_storage_grid, prepare_coordinates
from .rnea import BodyLoads

__all__ = ["PreparedMotion", "prepare_motion", "solve_times", "run_inverse_dynamics", "contact_positions",
           "InverseDynamicsResult", "CHUNK"]

# Frames per inverse-dynamics solve: a long motion's Newton–Euler intermediates (a few kB per
# frame and body) would not fit in memory at once.
CHUNK = 4096


@dataclass
class PreparedMotion:
    """Coordinates, speeds and accelerations ``(T, n_q)`` at ``time (T,)`` (numpy)."""
    time: np.ndarray
    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor


def solve_times(times: np.ndarray, lowpass_hz: float | None, time_range) -> np.ndarray:
    """The times OpenSim's ID solves at: the (padded, possibly resampled) storage grid from the
    last grid time <= start to the last <= end.

    Raises:
        MotionError: a ``time_range`` that is not two finite numbers with start <= end, or that
            reaches outside the motion (OpenSim clips it silently; we say what the motion covers).
    """
    lo, hi = float(times[0]), float(times[-1])
    if time_range is None:
        start, end = lo, hi
    else:
        start, end = (float(x) for x in time_range)
        if not (np.isfinite(start) and np.isfinite(end) and start <= end):
            raise MotionError(f"time range {list(time_range)} must be two finite times, start <= end")
        eps = 1e-6
        if start < lo - eps or end > hi + eps:
            raise MotionError(f"time range {start:g}..{end:g} s reaches outside the motion, which "
                              f"covers {lo:g}..{hi:g} s; give a range inside it")
        start, end = max(start, lo), min(end, hi)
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
    q_all = motion_coordinates(motion, model, missing=missing, unknown=unknown)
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


def _frames(x, s: slice):
    """Frames ``s`` of a per-frame result: tensors ``(T, ...)`` and dataclasses of them
    (:class:`BodyLoads` keeps its ``body (n,)``; loads without a frame dim apply to all)."""
    if x is None:
        return None
    if isinstance(x, torch.Tensor):
        return x[s]
    if isinstance(x, BodyLoads):
        return x if x.force.dim() < 3 else BodyLoads(x.body, x.force[s], x.point[s], x.torque[s])
    return type(x)(**{f.name: _frames(getattr(x, f.name), s) for f in dataclasses.fields(x)})


def _cat(parts: list):
    """The per-frame results of consecutive chunks joined along the frames (inverse of :func:`_frames`)."""
    first = parts[0]
    if first is None or len(parts) == 1:
        return first
    if isinstance(first, torch.Tensor):
        return torch.cat(parts)
    if isinstance(first, BodyLoads):
        return BodyLoads(first.body, *(torch.cat([getattr(p, k) for p in parts]) for k in ("force", "point", "torque")))
    return type(first)(**{f.name: _cat([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(first)})


def contact_positions(model, contact, q: torch.Tensor, chunk: int = CHUNK) -> torch.Tensor:
    """The contact points ``(T, K, 3)`` of ``contact`` over the coordinates ``q (T, n_q)``,
    ``chunk`` frames at a time (the kinematics of a long motion would not fit in memory)."""
    return torch.cat([contact.positions(model.kinematics(q[i:i + chunk])) for i in range(0, len(q), chunk)])


def run_inverse_dynamics(model, prepared: PreparedMotion, *, external_loads=None, gravity=None,
                         contact=None, extra_loads=None, fit_plane: bool = False,
                         chunk: int = CHUNK) -> InverseDynamicsResult:
    """OpenSim's InverseDynamicsTool on a prepared motion.

    With ``external_loads`` (an :class:`~torchmsk.io.external_loads.ExternalLoads`), the measured
    loads are applied. Without, the ground reactions are estimated by the paper's ground model
    (``contact``: a :class:`~torchmsk.dynamics.contact.GroundContact`, default one fitted to the
    motion: plane height and treadmill speed estimated, phases from height and speed;
    ``fit_plane``: fit a given ``contact``'s plane height to the motion too).
    ``extra_loads``: further :class:`BodyLoads` (springs, ...) applied in both cases.
    The frames are solved ``chunk`` at a time (memory stays bounded on long motions; every frame
    is independent once the contact phases are known, so the result is the same).
    """
    from .contact import GroundContact
    from .loads import measured_body_loads
    from .rnea import body_wrenches, generalized_forces, inverse_dynamics
    if chunk < 1:
        raise ConfigError(f"run_inverse_dynamics: chunk must be >= 1 frame, got {chunk}")
    g = model.gravity if gravity is None else torch.as_tensor(gravity, dtype=model.dtype, device=model.device)
    T = len(prepared.time)
    chunks = [slice(i, min(i + chunk, T)) for i in range(0, T, chunk)]
    if external_loads is not None:
        external_loads.check_covers(np.asarray(prepared.time, float))
        taus, measured = [], []
        for s in chunks:
            m = measured_body_loads(model, external_loads, prepared.time[s], q=prepared.q[s])
            taus.append(inverse_dynamics(model, prepared.q[s], prepared.qd[s], prepared.qdd[s], gravity=g,
                                         loads=BodyLoads.cat([m, _frames(extra_loads, s)])))
            measured.append(m)
        return InverseDynamicsResult(prepared.time, torch.cat(taus), None, _cat(measured))
    if contact is None:
        contact = GroundContact(model).to(dtype=model.dtype, device=model.device)
        fit_plane = True
    x = contact_positions(model, contact, prepared.q, chunk)
    if fit_plane:
        contact.fit_plane_height(x)
    phases = contact.phases_from_motion(x, prepared.time)        # over the whole motion (speeds, gaps)
    taus, balances = [], []
    for s in chunks:
        wrenches = body_wrenches(model, prepared.q[s], prepared.qd[s], prepared.qdd[s], gravity=g)
        kin = wrenches.kinematics()
        extra = _frames(extra_loads, s)
        force, moment = wrenches.net_wrench(extra)
        balance = contact.balance(kin, force, moment, phases[s], model.center_of_mass(prepared.q[s], kin=kin), g)
        taus.append(generalized_forces(model, wrenches, loads=BodyLoads.cat([balance.loads, extra])))
        balances.append(balance)
    balance = _cat(balances)
    return InverseDynamicsResult(prepared.time, torch.cat(taus), balance, balance.loads)
