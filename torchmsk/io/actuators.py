"""OpenSim actuator files (``<ForceSet>`` XML, e.g. residual and reserve actuators) read into plain
records; :mod:`torchmsk.dynamics.actuators` turns them into generalized-force columns.

Ideal actuators as OpenSim defines them (``CoordinateActuator``, ``PointActuator``,
``TorqueActuator``; ``ActivationCoordinateActuator`` reads as a CoordinateActuator): force =
control × ``optimal_force``, control in ``[min_control, max_control]``.

- PointActuator: force along ``direction`` (normalised; in ground if ``force_is_global``, else in
  ``body``'s frame) applied at ``point`` (in ground if ``point_is_global``, else in ``body``'s
  frame; it moves with the body either way).
- TorqueActuator: torque about ``axis`` (normalised; in ground if ``torque_is_global``, else in
  ``bodyA``'s frame) on ``bodyA``, and its reaction on ``bodyB`` (none if ``bodyB`` is empty).

Property names are the same in OpenSim 3 (file versions 20302–30000) and 4 (40000+); the file's
``<defaults>`` supply properties an object leaves out (OpenSim's default objects), then OpenSim's
own defaults. Disabled actuators (``isDisabled`` true in OpenSim 3, ``appliesForce`` false in 4) are
skipped. No torch here.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

from ..errors import ModelError
from .xmltree import Node, parse_xml

__all__ = ["Actuator", "ACTUATOR_TYPES", "actuator_from_params", "read_actuators"]

ACTUATOR_TYPES = ("CoordinateActuator", "PointActuator", "TorqueActuator", "ActivationCoordinateActuator")


@dataclass
class Actuator:
    """An ideal actuator: generalized force = control × optimal_force × its unit direction."""
    name: str
    type: str                   # CoordinateActuator | PointActuator | TorqueActuator
    optimal_force: float = 1.0
    min_control: float = -math.inf
    max_control: float = math.inf
    coordinate: str = ""
    body: str = ""              # PointActuator's body; TorqueActuator's bodyA
    point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    point_is_global: bool = False
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)   # PointActuator direction / TorqueActuator axis
    force_is_global: bool = False                              # force_is_global / torque_is_global
    body_b: str = ""            # TorqueActuator's bodyB ("" = no reaction body)
    where: str = field(default="", repr=False)


def _num(value, default: float, key: str, where: str) -> float:
    if value is None or value == "":
        return default
    if isinstance(value, bool):
        raise ModelError(f"{where}: <{key}> must be a number, got {value!r}")
    try:
        out = float(str(value).strip().lower().replace("infinity", "inf"))
    except ValueError:
        raise ModelError(f"{where}: <{key}> must be a number, got {value!r}") from None
    if math.isnan(out):
        raise ModelError(f"{where}: <{key}> is NaN")
    return out


def _vec(value, default: tuple, key: str, where: str) -> tuple[float, float, float]:
    if value is None or value == "":
        return default
    parts = value if isinstance(value, (list, tuple)) else str(value).split()
    try:
        out = tuple(float(v) for v in parts)
    except (TypeError, ValueError):
        raise ModelError(f"{where}: <{key}> must be 3 finite numbers, got {value!r}") from None
    if len(out) != 3 or not all(math.isfinite(v) for v in out):
        raise ModelError(f"{where}: <{key}> must be 3 finite numbers, got {value!r}")
    return out


def _flag(value, default: bool, key: str, where: str) -> bool:
    if value is None or value == "":
        return default
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text not in ("true", "false", "1", "0"):
        raise ModelError(f"{where}: <{key}> must be true or false, got {value!r}")
    return text in ("true", "1")


def _name(value) -> str:
    return "" if value is None else str(value).strip()


def actuator_from_params(name: str, kind: str, p: dict, where: str) -> Actuator:
    """An :class:`Actuator` from an element's tag and scalar properties (text or parsed values)."""
    if kind not in ACTUATOR_TYPES:
        raise ModelError(f"{where}: unsupported actuator type {kind!r} (supported: {', '.join(ACTUATOR_TYPES)})")
    a = Actuator(name, "CoordinateActuator" if kind == "ActivationCoordinateActuator" else kind,
                 _num(p.get("optimal_force"), 1.0, "optimal_force", where),
                 _num(p.get("min_control"), -math.inf, "min_control", where),
                 _num(p.get("max_control"), math.inf, "max_control", where), where=where)
    if a.type == "CoordinateActuator":
        a.coordinate = _name(p.get("coordinate"))
        if not a.coordinate:
            raise ModelError(f"{where}: CoordinateActuator {name!r} names no <coordinate>")
    elif a.type == "PointActuator":
        a.body = _name(p.get("body"))
        a.point = _vec(p.get("point"), (0.0, 0.0, 0.0), "point", where)
        a.point_is_global = _flag(p.get("point_is_global"), False, "point_is_global", where)
        a.direction = _vec(p.get("direction"), (1.0, 0.0, 0.0), "direction", where)
        a.force_is_global = _flag(p.get("force_is_global"), False, "force_is_global", where)
        if not a.body:
            raise ModelError(f"{where}: PointActuator {name!r} names no <body>")
    else:
        a.body = _name(p.get("bodyA"))
        a.body_b = _name(p.get("bodyB"))
        a.direction = _vec(p.get("axis"), (0.0, 0.0, 1.0), "axis", where)
        a.force_is_global = _flag(p.get("torque_is_global"), True, "torque_is_global", where)
        if not a.body:
            raise ModelError(f"{where}: TorqueActuator {name!r} names no <bodyA>")
    if a.type != "CoordinateActuator" and math.hypot(*a.direction) == 0.0:
        raise ModelError(f"{where}: {a.type} {name!r} has a zero direction/axis")
    if not a.optimal_force > 0.0:
        raise ModelError(f"{where}: actuator {name!r} has optimal_force {a.optimal_force} (must be > 0)")
    if a.min_control > a.max_control:
        raise ModelError(f"{where}: actuator {name!r} has min_control {a.min_control} > "
                         f"max_control {a.max_control}")
    return a


def _leaves(node: Node) -> dict[str, str]:
    return {c.tag: c.text for c in node.children if not c.children}


def _enabled(params: dict[str, str], where: str) -> bool:
    return (not _flag(params.get("isDisabled"), False, "isDisabled", where)
            and _flag(params.get("appliesForce"), True, "appliesForce", where))


def read_actuators(path: str | os.PathLike) -> list[Actuator]:
    """Actuators of an OpenSim ``ForceSet`` XML file (e.g. residual or reserve actuators), in file
    order; ``path`` resolves against the data root like every torchmsk input. Elements other than
    the ideal actuators raise ModelError naming the element (SO would otherwise ignore them)."""
    from ..data import resolve
    path = str(resolve(path))
    root = parse_xml(path)
    fs = root if root.tag == "ForceSet" else root.find("ForceSet")
    if fs is None:
        raise ModelError(f"{path}: no <ForceSet> element (an OpenSim actuator file has "
                         f"<OpenSimDocument><ForceSet><objects>...)")
    defaults_node = fs.find("defaults")
    defaults = {d.tag: _leaves(d) for d in ([] if defaults_node is None else defaults_node.children)}
    objects = fs.find("objects")
    out = []
    for node in ([] if objects is None else objects.children):
        if node.tag not in ACTUATOR_TYPES:
            raise node.error(f"unsupported element <{node.tag}> in an actuator file "
                             f"(supported: {', '.join(ACTUATOR_TYPES)})")
        params = {**defaults.get(node.tag, {}), **_leaves(node)}
        if _enabled(params, node.where()):
            out.append(actuator_from_params(node.name or "", node.tag, params, node.where()))
    names = [a.name for a in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ModelError(f"{path}: actuator names must be unique; repeated: {dup}")
    return out
