"""OpenSim ScaleTool setup files (``<ScaleTool>`` XML) into plain records (no torch).

A ScaleTool setup has three parts, run in this order by ``ScaleTool::run``:

- ``GenericModelMaker``: the generic ``model_file`` and a ``marker_set_file`` whose markers
  replace or join the model's (``Model::updateMarkerSet``);
- ``ModelScaler``: ``scaling_order`` (``measurements`` and/or ``manualScale``, in that sequence),
  a ``MeasurementSet`` (marker pairs and the bodies / axes they scale), a manual ``ScaleSet``,
  the static trial ``marker_file`` and its ``time_range``, ``preserve_mass_distribution``;
- ``MarkerPlacer``: an ``IKTaskSet``, the static trial ``marker_file``, ``time_range``, an
  optional ``coordinate_file`` and the ``output_model_file``.

As OpenSim, a part that is absent from the file is not run, and ``<apply>false</apply>`` turns a
part off; relative file names are resolved against the setup file's folder; a set given as
``<MeasurementSet file="...">`` (``ScaleSet``, ``IKTaskSet``) is read from that file.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ConfigError
from .ik_setup import IKSetup, Measurement, _float, _path, _tasks, read_measurements, read_scale_set
from .xmltree import Node, parse_xml

__all__ = ["ScaleSetup", "ModelScalerSetup", "MarkerPlacerSetup", "read_scale_setup"]

SCALING_STEPS = ("measurements", "manualScale")


@dataclass
class ModelScalerSetup:
    """What ``<ModelScaler>`` says (files absolute or None)."""
    scaling_order: list[str] = field(default_factory=list)
    measurements: list[Measurement] = field(default_factory=list)   # the applied ones
    scales: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # manual, applied
    marker_file: str | None = None
    time_range: tuple[float, float] = (-math.inf, math.inf)
    preserve_mass_distribution: bool = False
    output_model_file: str | None = None
    output_scale_file: str | None = None
    where: str = ""                     # file:line of the element, for messages


@dataclass
class MarkerPlacerSetup:
    """What ``<MarkerPlacer>`` says; ``tasks`` holds its IKTaskSet as an :class:`IKSetup`
    (``marker_weights``, ``coordinate_tasks``)."""
    tasks: IKSetup
    marker_file: str | None = None
    coordinate_file: str | None = None
    time_range: tuple[float, float] = (-math.inf, math.inf)
    output_model_file: str | None = None
    output_motion_file: str | None = None
    output_marker_file: str | None = None
    max_marker_movement: float = -1.0
    where: str = ""


@dataclass
class ScaleSetup:
    """A ScaleTool setup: the subject (``name``, ``mass`` kg; <= 0 means keep the model's), the
    generic model and marker set files, and the parts that run (None: absent or not applied)."""
    name: str
    mass: float
    model_file: str | None
    marker_set_file: str | None
    scaler: ModelScalerSetup | None
    placer: MarkerPlacerSetup | None
    file: str


def _time_range(node: Node) -> tuple[float, float]:
    if node.find("time_range") is None:
        return (-math.inf, math.inf)
    tr = node.floats("time_range")
    if len(tr) != 2:
        raise node.find("time_range").error(f"<time_range> needs two numbers, got {tr}")
    return (tr[0], tr[1])


def _set_file(node: Node, tag: str, base: Path) -> tuple[Node | None, Path | None]:
    """The ``<tag>`` child and, when it says ``file="..."``, the file holding its content."""
    child = node.find(tag)
    if child is None or not child.attrib.get("file"):
        return child, None
    ref = Path(child.attrib["file"].replace("\\", "/"))
    ref = ref if ref.is_absolute() else base / ref
    if not ref.is_file():
        raise child.error(f"<{tag} file=...> names {ref}, which does not exist")
    return child, ref


def _scaler(node: Node, base: Path, setup_file: Path) -> ModelScalerSetup:
    out = ModelScalerSetup(where=node.where())
    out.scaling_order = (node.child_text("scaling_order") or "").split()
    unknown = [s for s in out.scaling_order if s not in SCALING_STEPS]
    if unknown:
        raise node.find("scaling_order").error(f"unknown scaling step(s) {unknown}; expected "
                                                f"'measurements' and/or 'manualScale'")
    meas_node, meas_file = _set_file(node, "MeasurementSet", base)
    if meas_node is not None:
        out.measurements = read_measurements(meas_file or setup_file)
    for m in out.measurements:
        for body, axes in m.bodies.items():
            if not axes or set(axes) - set("XYZ"):
                raise ConfigError(f"{meas_file or setup_file}: Measurement {m.name!r} BodyScale "
                                  f"{body!r}: <axes> must name X, Y and/or Z, got {axes!r}")
    scale_node, scale_file = _set_file(node, "ScaleSet", base)
    if scale_node is not None and (scale_file or scale_node.find("objects") is not None):
        out.scales = read_scale_set(scale_file or setup_file)
    out.marker_file = _path(node, "marker_file", base)
    out.time_range = _time_range(node)
    out.preserve_mass_distribution = node.bool("preserve_mass_distribution", False)
    out.output_model_file = _path(node, "output_model_file", base)
    out.output_scale_file = _path(node, "output_scale_file", base)
    return out


def _placer(node: Node, base: Path) -> MarkerPlacerSetup:
    tasks = IKSetup(file=node.file)
    task_node, _ = _set_file(node, "IKTaskSet", base)       # a missing file: named here
    if task_node is not None:
        _tasks(task_node, base, tasks)
    return MarkerPlacerSetup(
        tasks=tasks, marker_file=_path(node, "marker_file", base),
        coordinate_file=_path(node, "coordinate_file", base), time_range=_time_range(node),
        output_model_file=_path(node, "output_model_file", base),
        output_motion_file=_path(node, "output_motion_file", base),
        output_marker_file=_path(node, "output_marker_file", base),
        max_marker_movement=_float(node, "max_marker_movement", -1.0), where=node.where())


def read_scale_setup(path: str | os.PathLike) -> ScaleSetup:
    """Read an OpenSim ``ScaleTool`` setup file (a path or a data key).

    Raises:
        ConfigError when the file is not a ScaleTool setup; ModelError naming the file and line
        for malformed content.
    """
    from ..data import resolve
    path = Path(resolve(path)).resolve()
    root = parse_xml(path)
    tool = root if root.tag == "ScaleTool" else root.find("ScaleTool")
    if tool is None:
        raise ConfigError(f"{path}: not an OpenSim ScaleTool setup (no <ScaleTool>; the root is "
                          f"<{root.tag}>)")
    base = path.parent
    maker = tool.find("GenericModelMaker")
    scaler = tool.find("ModelScaler")
    placer = tool.find("MarkerPlacer")
    return ScaleSetup(
        name=tool.name or path.stem,
        mass=_float(tool, "mass", -1.0),
        model_file=_path(maker, "model_file", base) if maker is not None else None,
        marker_set_file=_path(maker, "marker_set_file", base) if maker is not None else None,
        scaler=(_scaler(scaler, base, path) if scaler is not None and scaler.bool("apply", True)
                else None),
        placer=(_placer(placer, base) if placer is not None and placer.bool("apply", True)
                else None),
        file=str(path))
