"""Ideal actuators (OpenSim's CoordinateActuator, PointActuator, TorqueActuator) as generalized-force
columns: what each unit of control contributes to every coordinate's generalized force.

Used for static optimisation's residual and reserve actuators. They come from the model's own
ForceSet or from actuator files (``<ForceSet>`` XML of any format version, like OpenSim's
``force_set_files``); :func:`default_reserves` makes OpenSim's usual set — weak residual forces and
moments on the root body and a reserve torque on every other coordinate.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import torch

from ..errors import ConfigError, ModelError
from ..io.xmltree import parse_xml

__all__ = ["Actuator", "read_actuators", "from_model", "default_reserves", "generalized_columns"]


@dataclass
class Actuator:
    """An ideal actuator: generalized force = control × optimal_force × its unit direction."""
    name: str
    type: str                   # CoordinateActuator | PointActuator | TorqueActuator
    optimal_force: float = 1.0
    min_control: float = -math.inf
    max_control: float = math.inf
    coordinate: str = ""
    body: str = ""
    point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    point_is_global: bool = False
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    force_is_global: bool = False
    body_b: str = "ground"
    where: str = field(default="", repr=False)


def _num(value, default):
    if value is None or value == "":
        return default
    if isinstance(value, (int, float)):
        return float(value)
    text = str(value).strip().lower()
    if text in ("inf", "infinity", "+inf"):
        return math.inf
    if text in ("-inf", "-infinity"):
        return -math.inf
    return float(text)


def _vec(value, default):
    if value is None or value == "":
        return default
    if isinstance(value, (list, tuple)):
        return tuple(float(v) for v in value)
    return tuple(float(v) for v in str(value).split())


def _from_params(name: str, kind: str, p: dict, where: str) -> Actuator:
    if kind not in ("CoordinateActuator", "PointActuator", "TorqueActuator", "ActivationCoordinateActuator"):
        raise ModelError(f"{where}: unsupported actuator type {kind!r}")
    a = Actuator(name, "CoordinateActuator" if kind == "ActivationCoordinateActuator" else kind,
                 _num(p.get("optimal_force"), 1.0), _num(p.get("min_control"), -math.inf),
                 _num(p.get("max_control"), math.inf), where=where)
    if a.type == "CoordinateActuator":
        a.coordinate = str(p.get("coordinate", "")).strip()
    elif a.type == "PointActuator":
        a.body = str(p.get("body", "")).strip()
        a.point = _vec(p.get("point"), (0.0, 0.0, 0.0))
        a.point_is_global = str(p.get("point_is_global", "false")).strip().lower() == "true"
        a.direction = _vec(p.get("direction"), (1.0, 0.0, 0.0))
        a.force_is_global = str(p.get("force_is_global", "false")).strip().lower() == "true"
    else:
        a.body = str(p.get("bodyA", "")).strip()
        a.body_b = str(p.get("bodyB", "") or "ground").strip() or "ground"
        a.direction = _vec(p.get("axis"), (1.0, 0.0, 0.0))
        a.force_is_global = str(p.get("torque_is_global", "true")).strip().lower() == "true"
    if a.min_control > a.max_control:
        raise ModelError(f"{where}: actuator {name!r} has min_control > max_control")
    return a


def from_model(model) -> list[Actuator]:
    """The model's own ideal actuators (its ForceSet's Coordinate/Point/Torque actuators)."""
    return [_from_params(a.name, a.type, a.params, a.where) for a in model.spec.actuators]


def read_actuators(path: str | os.PathLike) -> list[Actuator]:
    """Actuators of an OpenSim ``ForceSet`` XML file (e.g. residual or reserve actuators)."""
    from ..data import resolve
    path = str(resolve(path))
    root = parse_xml(path)
    fs = root if root.tag == "ForceSet" else root.find("ForceSet")
    if fs is None:
        raise ModelError(f"{path}: no <ForceSet> element")
    objects = fs.find("objects")
    out = []
    for node in ([] if objects is None else objects.children):
        if node.bool("isDisabled", False) or not node.bool("appliesForce", True):
            continue
        params = {c.tag: c.text for c in node.children if not c.children}
        out.append(_from_params(node.name or "", node.tag, params, node.where()))
    return out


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
                                direction=d, force_is_global=True))
        root_coords |= set(j.coordinates)
    dependent = {c.dependent for c in model.spec.couplers}
    for c in model.spec.coordinates:
        if c.name in root_coords or c.name in dependent or c.locked:
            continue
        out.append(Actuator(f"reserve_{c.name}", "CoordinateActuator", reserve_torque, -bound, bound,
                            coordinate=c.name))
    return out


def generalized_columns(model, actuators: list[Actuator], kin) -> torch.Tensor:
    """Generalized force per unit control of each actuator, ``(..., n_q, n_actuators)``; ``kin``
    must carry Jacobians (:meth:`Model.kinematics` with ``jacobians=True``)."""
    lead = kin.q.shape[:-1]
    cols = []
    for a in actuators:
        col = kin.q.new_zeros(lead + (model.n_q,))
        if a.type == "CoordinateActuator":
            if a.coordinate not in model.coordinate_index:
                raise ConfigError(f"{a.where or a.name}: actuator {a.name!r} names coordinate "
                                  f"{a.coordinate!r}, which the model does not have")
            col[..., model.coordinate_index[a.coordinate]] = a.optimal_force
        else:
            for b in (a.body, a.body_b):
                if b not in model.body_index:
                    raise ConfigError(f"{a.where or a.name}: actuator {a.name!r} names body {b!r}, "
                                      f"which the model does not have")
            i = model.body_index[a.body]
            d = torch.as_tensor(a.direction, dtype=kin.q.dtype, device=kin.q.device)
            d = d / d.norm()
            if not a.force_is_global:
                d = (kin.R[..., i, :, :] @ d[..., None])[..., 0]
            if a.type == "PointActuator":
                pt = torch.as_tensor(a.point, dtype=kin.q.dtype, device=kin.q.device)
                x = pt if a.point_is_global else (kin.R[..., i, :, :] @ pt[..., None])[..., 0] + kin.p[..., i, :]
                J = model.point_jacobians(kin, torch.tensor([i], device=kin.q.device), x[..., None, :])[..., 0, :, :]
                col = (J.transpose(-1, -2) @ d[..., None])[..., 0] * a.optimal_force
            else:
                j = model.body_index[a.body_b]
                Jw = kin.Jw[..., i, :, :] - kin.Jw[..., j, :, :]
                col = (Jw.transpose(-1, -2) @ d[..., None])[..., 0] * a.optimal_force
        cols.append(col)
    if not cols:
        return kin.q.new_zeros(lead + (model.n_q, 0))
    return torch.stack(cols, -1)
