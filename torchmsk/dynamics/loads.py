"""External point loads as torch modules usable inside optimisation: springs and constant forces.

Each module maps a model's :class:`~torchmsk.model.Kinematics` to
:class:`~torchmsk.dynamics.rnea.BodyLoads`, so inverse dynamics, the ground model and the
converter apply them like measured loads.
"""
from __future__ import annotations

import torch
from torch import nn

from ..errors import ConfigError
from .rnea import BodyLoads

__all__ = ["Spring", "ConstantForce"]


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
