"""Ideal actuators (OpenSim's CoordinateActuator, PointActuator, TorqueActuator) as generalized-force
columns: what each unit of control contributes to every coordinate's generalized force.

Used for static optimisation's residual and reserve actuators. They come from the model's own
ForceSet or from actuator files (:func:`torchmsk.io.actuators.read_actuators`, like OpenSim's
``force_set_files``); :func:`default_reserves` makes OpenSim's usual set — weak residual forces and
moments on the root body and a reserve torque on every other coordinate. By virtual work a
PointActuator's column is J_pᵀ f̂ (J_p the Jacobian of its point), a TorqueActuator's
(J_ω,A − J_ω,B)ᵀ τ̂, a CoordinateActuator's the unit vector of its coordinate — each folded through
the model's coordinate couplers onto the independent coordinates.
"""
from __future__ import annotations

from collections import Counter

import torch

from ..errors import ConfigError
from ..io.actuators import Actuator, actuator_from_params, read_actuators

__all__ = ["Actuator", "read_actuators", "from_model", "default_reserves", "check_actuators",
           "describe", "generalized_columns"]


def from_model(model) -> list[Actuator]:
    """The model's own ideal actuators (its ForceSet's Coordinate/Point/Torque actuators)."""
    return [actuator_from_params(a.name, a.type, a.params, a.where) for a in model.spec.actuators]


def default_reserves(model, residual_force: float = 1.0, reserve_torque: float = 1.0,
                     bound: float = 1000.0) -> list[Actuator]:
    """OpenSim's usual SO actuators: on a free root body, residual forces FX/FY/FZ at its centre of
    mass and moments MX/MY/MZ (global axes), and a reserve CoordinateActuator on every other
    unlocked, independent coordinate; optimal force 1 and controls in ±``bound``."""
    out = []
    root_joints = [j for j in model.spec.joints if j.parent.body == "ground" and len(j.coordinates) == 6]
    root_coords = set()
    for j in root_joints:
        body = j.child.body
        com = model.spec.body(body).mass_center
        for k, axis in enumerate("XYZ"):
            d = tuple(-1.0 if i == k else 0.0 for i in range(3))  # OpenSim's files use -x, -y, -z
            out.append(Actuator(f"F{axis}", "PointActuator", residual_force, -bound, bound, body=body,
                                point=tuple(com), direction=d, force_is_global=True))
        for k, axis in enumerate("XYZ"):
            d = tuple(-1.0 if i == k else 0.0 for i in range(3))
            out.append(Actuator(f"M{axis}", "TorqueActuator", residual_force, -bound, bound, body=body,
                                direction=d, force_is_global=True, body_b="ground"))
        root_coords |= set(j.coordinates)
    dependent = {c.dependent for c in model.spec.couplers}
    for c in model.spec.coordinates:
        if c.name in root_coords or c.name in dependent or c.locked:
            continue
        out.append(Actuator(f"reserve_{c.name}", "CoordinateActuator", reserve_torque, -bound, bound,
                            coordinate=c.name))
    return out


def check_actuators(model, actuators: list[Actuator]) -> None:
    """ConfigError naming the actuator (and its file and line) for a body or coordinate the model
    lacks, or for two actuators of one name; call it before long work."""
    seen = Counter(a.name for a in actuators)
    dup = sorted(n for n, k in seen.items() if k > 1)
    if dup:
        raise ConfigError(f"actuator names must be unique; repeated: {dup} (the model's own ForceSet "
                          f"and the actuator files together)")
    for a in actuators:
        where = f"{a.where}: " if a.where else ""
        if a.type == "CoordinateActuator":
            if a.coordinate not in model.coordinate_index:
                raise ConfigError(f"{where}{a.type} {a.name!r} names coordinate {a.coordinate!r}, which "
                                  f"model {model.spec.name!r} does not have (its coordinates: "
                                  f"{', '.join(model.coordinate_names)})")
            continue
        for role, body in (("body", a.body), ("bodyB", a.body_b)):
            if body and body not in model.body_index:
                raise ConfigError(f"{where}{a.type} {a.name!r} names {role} {body!r}, which model "
                                  f"{model.spec.name!r} does not have (its bodies: "
                                  f"{', '.join(model.body_names)})")


def describe(actuators: list[Actuator]) -> str:
    """``"3 PointActuator, 3 TorqueActuator"`` — the count by type, in first-seen order."""
    counts = Counter(a.type for a in actuators)
    return ", ".join(f"{k} {t}" for t, k in counts.items()) or "none"


def _unit(vectors, like: torch.Tensor) -> torch.Tensor:
    d = torch.as_tensor(vectors, dtype=like.dtype, device=like.device).reshape(-1, 3)
    return d / d.norm(dim=-1, keepdim=True)


def _in_ground(kin, body: torch.Tensor, v: torch.Tensor, is_global: torch.Tensor) -> torch.Tensor:
    """Vectors ``v (n, 3)`` given in ground where ``is_global`` else in their bodies' frames:
    ``(..., n, 3)`` in ground."""
    rotated = (kin.R.index_select(-3, body) @ v[..., None])[..., 0]
    return torch.where(is_global[:, None], v.expand_as(rotated), rotated)


def generalized_columns(model, actuators: list[Actuator], kin) -> torch.Tensor:
    """Generalized force per unit control of each actuator, ``(..., n_q, n_actuators)`` (control ×
    optimal force), zero on dependent coordinates; ``kin`` must carry Jacobians
    (:meth:`Model.kinematics` with ``jacobians=True``)."""
    check_actuators(model, actuators)
    q = kin.q
    lead, dev = q.shape[:-1], q.device
    cols = q.new_zeros(lead + (len(actuators), model.n_q))
    kinds = {t: [k for k, a in enumerate(actuators) if a.type == t]
             for t in ("CoordinateActuator", "PointActuator", "TorqueActuator")}
    if kinds["CoordinateActuator"]:
        k = torch.tensor(kinds["CoordinateActuator"], device=dev)
        c = torch.tensor([model.coordinate_index[actuators[i].coordinate] for i in k.tolist()], device=dev)
        cols[..., k, c] = 1.0
    if kinds["PointActuator"]:
        acts = [actuators[i] for i in kinds["PointActuator"]]
        body = torch.tensor([model.body_index[a.body] for a in acts], device=dev)
        point = torch.tensor([a.point for a in acts], dtype=q.dtype, device=dev)
        local_point = torch.tensor([not a.point_is_global for a in acts], device=dev)
        x = torch.where(local_point[:, None], (kin.R.index_select(-3, body) @ point[..., None])[..., 0]
                        + kin.p.index_select(-2, body), point.expand(lead + point.shape))
        f = _in_ground(kin, body, _unit([a.direction for a in acts], q),
                       torch.tensor([a.force_is_global for a in acts], device=dev))
        J = model.point_jacobians(kin, body, x)                               # (..., n, 3, n_q)
        cols[..., kinds["PointActuator"], :] = (f[..., None, :] @ J)[..., 0, :]
    if kinds["TorqueActuator"]:
        acts = [actuators[i] for i in kinds["TorqueActuator"]]
        body_a = torch.tensor([model.body_index[a.body] for a in acts], device=dev)
        body_b = torch.tensor([model.body_index[a.body_b or "ground"] for a in acts], device=dev)
        t = _in_ground(kin, body_a, _unit([a.direction for a in acts], q),
                       torch.tensor([a.force_is_global for a in acts], device=dev))
        Jw = kin.Jw.index_select(-3, body_a) - kin.Jw.index_select(-3, body_b)   # ground's Jw is 0
        cols[..., kinds["TorqueActuator"], :] = (t[..., None, :] @ Jw)[..., 0, :]
    scale = torch.tensor([a.optimal_force for a in actuators], dtype=q.dtype, device=dev)
    cols = model.fold_couplers(q, cols * scale[:, None])
    return cols.transpose(-1, -2)
