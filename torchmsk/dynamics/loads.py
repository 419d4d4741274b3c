"""External loads as body loads: measured ones (an OpenSim ExternalLoads file) and torch modules
usable inside optimisation (springs and constant forces).

:func:`measured_body_loads` turns a read :class:`~torchmsk.io.external_loads.ExternalLoads` into
:class:`~torchmsk.dynamics.rnea.BodyLoads` in ground; each module maps a model's
:class:`~torchmsk.model.Kinematics` to ``BodyLoads``, so inverse dynamics, the ground model and
the converter apply them like measured loads.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, ModelError, MotionError
from .rnea import BodyLoads

__all__ = ["Spring", "ConstantForce", "measured_body_loads"]


def _check_bodies(model, loads) -> None:
    for f in loads.forces:
        for frame in (f.body, f.force_frame, f.point_frame):
            if frame not in model.body_index:
                raise ModelError(f"{loads.file}: ExternalForce {f.name!r} names body {frame!r}, "
                                 f"which model {model.spec.name!r} does not have")


def _check_units(loads, f, F, P, origin, reach: float = 3.0) -> None:
    """A loaded point metres away from the body it acts on means wrong units (e.g. mm)."""
    loaded = F.norm(dim=-1) > 10.0
    if not loaded.any():
        return
    far = (P - origin).norm(dim=-1)[loaded].max()
    if far > reach:
        raise MotionError(
            f"{loads.file}: ExternalForce {f.name!r} acts {float(far):.1f} m from body "
            f"{f.body!r} (columns {f.point_columns} of {loads.data.file}); point data must be "
            f"in metres in the frame {f.point_frame!r} — are they millimetres?")


def measured_body_loads(model, loads, times, kin=None, *, q=None, dtype=None, device=None) -> BodyLoads:
    """The loads of an :class:`~torchmsk.io.external_loads.ExternalLoads` at ``times (T,)`` as
    :class:`BodyLoads` in ground: force, point, torque ``(T, n_loads, 3)``.

    ``kin``: the model's :class:`~torchmsk.model.Kinematics` at those times — or ``q (T, n_q)`` to
    compute it — needed when a force or point is expressed in a body frame, and used to check
    that loaded points lie near their bodies (units).

    Raises:
        ModelError: a force on a body the model lacks. MotionError: times outside the data, a
        loaded point metres from its body (millimetres?).
    """
    if kin is None and q is not None:
        in_bodies = any(f.force_frame != "ground" or f.point_frame != "ground" for f in loads.forces)
        kin = model.kinematics(q) if in_bodies else None
        if kin is None:  # everything in ground: a twelfth of the frames suffices for the unit check
            stride = max(1, len(times) // 12)
            measured_body_loads(model, loads, np.asarray(times, float)[::stride],
                                model.kinematics(q[::stride]), dtype=dtype, device=device)
    _check_bodies(model, loads)
    times = np.asarray(times, dtype=float)
    loads.check_covers(times)
    dtype = dtype or model.dtype
    device = device or model.device

    def t(x):
        return torch.as_tensor(x, dtype=dtype, device=device)
    forces, points, torques = [], [], []
    for f in loads.forces:
        labels = list(f.force_columns) + list(f.point_columns or []) + list(f.torque_columns or [])
        cols = t(loads.sample(labels, times))                # one spline through all of them
        F = cols[:, :3]
        P = cols[:, 3:6] if f.point_columns else torch.zeros_like(F)
        M = cols[:, -3:] if f.torque_columns else torch.zeros_like(F)
        body = model.body_index[f.body]
        for frame, which in ((f.force_frame, "force"), (f.point_frame, "point")):
            if frame != "ground" and kin is None:
                raise MotionError(f"{loads.file}: {f.name} {which} is expressed in {frame!r}; "
                                  f"kinematics are needed")
        if f.force_frame != "ground":
            Rf = kin.R[..., model.body_index[f.force_frame], :, :]
            F, M = (Rf @ F[..., None])[..., 0], (Rf @ M[..., None])[..., 0]
        if not f.point_columns:
            P = kin.p[..., body, :] if kin is not None else P
        elif f.point_frame != "ground":
            i = model.body_index[f.point_frame]
            P = (kin.R[..., i, :, :] @ P[..., None])[..., 0] + kin.p[..., i, :]
        if kin is not None and f.point_columns:
            _check_units(loads, f, F, P, kin.p[..., body, :])
        forces.append(F)
        points.append(P)
        torques.append(M)
    body = torch.tensor([model.body_index[f.body] for f in loads.forces], device=device)
    return BodyLoads(body, torch.stack(forces, -2), torch.stack(points, -2), torch.stack(torques, -2))


def _body(model, name: str) -> int:
    if name not in model.body_index:
        raise ConfigError(f"body {name!r} not in model {model.spec.name!r} (bodies: "
                          f"{', '.join(model.body_names[1:])})")
    if name == "ground":
        raise ConfigError("a load must act on a body, not on ground")
    return model.body_index[name]


class Spring(nn.Module):
    """A linear spring from a point fixed on a body to an anchor fixed in ground:
    F = −k (‖p − p_anchor‖ − L0) · (p − p_anchor)/‖p − p_anchor‖ (F = −k (p − p_anchor) for L0 = 0).

    Args:
        model: the model; body: the body's name; point: the attachment on the body (body frame, m);
        anchor: the ground anchor (m); stiffness: k (N/m); rest_length: L0 (m).
    """

    def __init__(self, model, body: str, point=(0.0, 0.0, 0.0), anchor=(0.0, 0.0, 0.0),
                 stiffness: float = 100.0, rest_length: float = 0.0):
        super().__init__()
        if stiffness < 0 or rest_length < 0:
            raise ConfigError(f"spring stiffness and rest length must be >= 0, got {stiffness}, {rest_length}")
        self.body = _body(model, body)
        kw = dict(dtype=model.dtype, device=model.device)
        self.register_buffer("point", torch.as_tensor(point, **kw).reshape(3))
        self.register_buffer("anchor", torch.as_tensor(anchor, **kw).reshape(3))
        self.stiffness, self.rest_length = float(stiffness), float(rest_length)

    def position(self, kin) -> torch.Tensor:
        """The attachment point in ground ``(..., 3)``."""
        R, p = kin.R[..., self.body, :, :], kin.p[..., self.body, :]
        return (R @ self.point[..., None])[..., 0] + p

    def forward(self, kin) -> BodyLoads:
        x = self.position(kin)
        d = x - self.anchor
        if self.rest_length > 0:
            length = d.norm(dim=-1, keepdim=True).clamp(min=1e-9)
            force = -self.stiffness * (length - self.rest_length) * d / length
        else:
            force = -self.stiffness * d
        body = torch.tensor([self.body], device=x.device)
        return BodyLoads(body, force[..., None, :], x[..., None, :], torch.zeros_like(force)[..., None, :])


class ConstantForce(nn.Module):
    """A constant force (ground frame) at a point fixed on a body."""

    def __init__(self, model, body: str, force, point=(0.0, 0.0, 0.0)):
        super().__init__()
        self.body = _body(model, body)
        kw = dict(dtype=model.dtype, device=model.device)
        self.register_buffer("force", torch.as_tensor(force, **kw).reshape(3))
        self.register_buffer("point", torch.as_tensor(point, **kw).reshape(3))

    def forward(self, kin) -> BodyLoads:
        R, p = kin.R[..., self.body, :, :], kin.p[..., self.body, :]
        x = (R @ self.point[..., None])[..., 0] + p
        f = self.force.expand_as(x)
        body = torch.tensor([self.body], device=x.device)
        return BodyLoads(body, f[..., None, :], x[..., None, :], torch.zeros_like(f)[..., None, :])
