"""OpenSim Inverse Kinematics setup files (``InverseKinematicsTool`` XML) and IK task sets.

:func:`read_ik_setup` reads what torchmsk's IK uses from a setup file: the model and marker files,
the time range, and the ``IKTaskSet`` — ``IKMarkerTask`` (marker, weight) and ``IKCoordinateTask``
(coordinate, weight, ``value_type`` default_value / manual_value / from_file). As in OpenSim's
``InverseKinematicsTool::populateReferences``, only tasks with ``apply`` true count, and a marker
is tracked only if it has an applied task (markers in the model and the file without one are
ignored). Relative file names are resolved against the setup file's folder (OpenSim changes to
that folder before it reads them).

Format versions: OpenSim 3/4 setups (``<InverseKinematicsTool>``), task sets in a separate file
(``<IKTaskSet file="Tasks_IK.xml"/>`` or a bare ``<IKTaskSet>`` document), the pre-2.3 layout
(``<IKTool>`` with its ``IKTrialSet``) and the old ``<from_file>`` flag of coordinate tasks.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ConfigError, ModelError
from .xmltree import Node, parse_xml

__all__ = ["IKSetup", "CoordinateTask", "read_ik_setup", "read_ik_tasks", "check_against_model",
           "MarkerRecord", "read_marker_set", "read_scale_set", "read_measurements", "Measurement"]

_VALUE_TYPES = ("default_value", "manual_value", "from_file")


@dataclass
class CoordinateTask:
    """An applied ``IKCoordinateTask``: hold ``name`` near a value with ``weight``."""
    name: str
    weight: float
    value_type: str = "default_value"        # default_value | manual_value | from_file
    value: float = 0.0                       # for manual_value (model units: rad or m)


@dataclass
class IKSetup:
    """What an OpenSim IK setup file says. File paths are absolute (resolved against the setup's
    folder) or None where the file says ``Unassigned`` / nothing."""
    name: str = ""
    model_file: str | None = None
    marker_file: str | None = None
    coordinate_file: str | None = None
    output_motion_file: str | None = None
    results_directory: str | None = None
    time_range: tuple[float, float] = (-math.inf, math.inf)
    constraint_weight: float = math.inf
    accuracy: float = 1e-5
    marker_weights: dict[str, float] = field(default_factory=dict)   # applied marker tasks
    coordinate_tasks: list[CoordinateTask] = field(default_factory=list)
    ignored_markers: list[str] = field(default_factory=list)        # tasks with apply false
    file: str = ""


def _path(node: Node, tag: str, base: Path) -> str | None:
    value = node.child_text(tag)
    if value is None:
        return None
    value = value.strip()
    if value in ("", "Unassigned"):
        return None
    p = Path(value.replace("\\", "/"))
    return str(p if p.is_absolute() else (base / p).resolve())


def _float(node: Node, tag: str, default: float) -> float:
    text = node.child_text(tag)
    if text is None or text.strip() == "":
        return default
    t = text.strip().lower()
    if t in ("inf", "infinity", "+inf"):
        return math.inf
    try:
        return float(t)
    except ValueError:
        raise node.find(tag).error(f"expected a number in <{tag}>, got {text!r}") from None


def _tasks(task_set: Node, base: Path, setup: IKSetup) -> None:
    ref = task_set.attrib.get("file")
    if ref:
        other = Path(ref) if Path(ref).is_absolute() else base / ref
        _tasks(_task_root(parse_xml(other)), other.parent, setup)
        return
    objects = task_set.find("objects") or task_set
    for t in objects.children:
        if t.tag not in ("IKMarkerTask", "IKCoordinateTask"):
            continue
        if not t.name:
            raise t.error("an IK task needs a name attribute (the marker or coordinate)")
        apply = t.bool("apply", True)
        weight = _float(t, "weight", 0.0)
        if t.tag == "IKMarkerTask":
            if apply:
                setup.marker_weights[t.name] = weight
            else:
                setup.ignored_markers.append(t.name)
            continue
        if not apply:
            continue
        if t.find("value_type") is not None:
            value_type = t.child_text("value_type").strip()
        else:  # OpenSim < 3: <from_file>true</from_file>, otherwise the value (or default)
            value_type = ("from_file" if t.bool("from_file", False) else
                          "manual_value" if t.find("value") is not None else "default_value")
        if value_type not in _VALUE_TYPES:
            raise t.find("value_type").error(f"value_type must be one of {_VALUE_TYPES}, got "
                                             f"{value_type!r}")
        setup.coordinate_tasks.append(CoordinateTask(t.name, weight, value_type,
                                                     _float(t, "value", 0.0)))


def _task_root(root: Node) -> Node:
    node = root if root.tag == "IKTaskSet" else root.find("IKTaskSet")
    if node is None:
        raise root.error("no <IKTaskSet> in this file")
    return node


def read_ik_tasks(path: str | os.PathLike) -> IKSetup:
    """Read a stand-alone ``IKTaskSet`` file (such as Hamner's ``Tasks_IK.xml``) into an
    :class:`IKSetup` holding only the tasks."""
    path = Path(path)
    setup = IKSetup(file=str(path))
    _tasks(_task_root(parse_xml(path)), path.parent, setup)
    return setup


def read_ik_setup(path: str | os.PathLike) -> IKSetup:
    """Read an OpenSim ``InverseKinematicsTool`` setup file (a path or a data key).

    Raises:
        ModelError naming the file and line for malformed content; ConfigError when the file is
        not an IK setup at all.
    """
    from ..data import resolve
    path = Path(resolve(path))
    root = parse_xml(path)
    tool = root if root.tag in ("InverseKinematicsTool", "IKTool") else (
        root.find("InverseKinematicsTool") or root.find("IKTool"))
    if tool is None:
        raise ConfigError(f"{path}: not an OpenSim IK setup (no <InverseKinematicsTool>; the root "
                          f"is <{root.tag}>)")
    base = path.parent
    setup = IKSetup(name=tool.name or path.stem, file=str(path))
    setup.model_file = _path(tool, "model_file", base)
    trial = tool
    if tool.tag == "IKTool":  # OpenSim < 2.3: one IKTrial inside an IKTrialSet
        trials = tool.find("IKTrialSet")
        objects = trials.find("objects") if trials is not None else None
        found = objects.findall("IKTrial") if objects is not None else []
        if not found:
            raise tool.error("an old-format <IKTool> needs an <IKTrialSet> with an <IKTrial>")
        trial = found[0]
        setup.constraint_weight, setup.accuracy = 20.0, 1e-5   # what OpenSim's converter inserts
    setup.marker_file = _path(trial, "marker_file", base)
    setup.coordinate_file = _path(trial, "coordinate_file", base)
    setup.output_motion_file = _path(trial, "output_motion_file", base)
    setup.results_directory = _path(tool, "results_directory", base)
    if trial.find("time_range") is not None:
        tr = trial.floats("time_range")
        if len(tr) != 2:
            raise trial.find("time_range").error(f"<time_range> needs two numbers, got {tr}")
        setup.time_range = (tr[0], tr[1])
    setup.constraint_weight = _float(tool, "constraint_weight", setup.constraint_weight)
    setup.accuracy = _float(tool, "accuracy", setup.accuracy)
    task_set = tool.find("IKTaskSet")
    if task_set is not None:
        _tasks(task_set, base, setup)
    return setup


def check_against_model(setup: IKSetup, model) -> None:
    """Raise ModelError naming the applied marker tasks / coordinate tasks the model lacks."""
    markers = [m for m in setup.marker_weights if m not in model.marker_names]
    coords = [c.name for c in setup.coordinate_tasks if c.name not in model.coordinate_index]
    if markers or coords:
        what = []
        if markers:
            what.append(f"markers {markers}")
        if coords:
            what.append(f"coordinates {coords}")
        raise ModelError(f"{setup.file}: IK tasks name {' and '.join(what)} that model "
                         f"{model.spec.name!r} ({model.spec.file}) does not have; set their "
                         f"<apply> to false or use the model the setup was written for")


# ---- ScaleTool companions: marker sets, scale sets, measurement sets ---------------------------------
@dataclass
class MarkerRecord:
    """A ``Marker`` of a ``MarkerSet`` file: fixed on ``body`` (``ground`` for ``/ground``) at
    ``location`` (3 floats, metres, in the body's frame); ``fixed`` is OpenSim's flag that the
    MarkerPlacer leaves it where it is."""
    name: str
    body: str
    location: tuple[float, float, float]
    fixed: bool = False


def read_marker_set(path: str | os.PathLike, body_names) -> list[MarkerRecord]:
    """Markers of an OpenSim ``MarkerSet`` file (4.x ``socket_parent_frame`` ``/bodyset/NAME`` or
    3.x ``<body>``) on bodies of ``body_names``, as :class:`MarkerRecord` (put them on a model
    with :func:`torchmsk.optim.scale.replace_markers`).

    Raises:
        ModelError naming the marker and line when its frame is not a body of the model.
    """
    root = parse_xml(path)
    node = root if root.tag == "MarkerSet" else next(iter(_all(root, "MarkerSet")), None)
    if node is None:
        raise ModelError(f"{path}: no <MarkerSet>")
    objects = node.find("objects") or node
    bodies = set(body_names)
    out = []
    for m in objects.findall("Marker"):
        frame = (m.child_text("socket_parent_frame") or m.child_text("body") or "").strip()
        body = frame.split("/")[-1] if frame.startswith("/bodyset/") or "/" not in frame else None
        if frame == "/ground":
            body = "ground"
        if body not in bodies:
            raise m.error(f"marker {m.name!r} is on frame {frame!r}, which is not a body of the "
                          f"model (bodies: {sorted(bodies)})")
        out.append(MarkerRecord(m.name or "", body, tuple(m.floats("location", 3)), m.bool("fixed", False)))
    return out


def read_scale_set(path: str | os.PathLike) -> dict[str, tuple[float, float, float]]:
    """Scale factors by segment from an OpenSim ``ScaleSet`` file (``<Scale>`` with ``scales``,
    ``segment``, ``apply``); entries with ``apply`` false are left out."""
    root = parse_xml(path)
    node = root if root.tag == "ScaleSet" else next(iter(_all(root, "ScaleSet")), None)
    if node is None:
        raise ModelError(f"{path}: no <ScaleSet>")
    objects = node.find("objects") or node
    out: dict[str, tuple[float, float, float]] = {}
    for s in objects.findall("Scale"):
        if not s.bool("apply", True):
            continue
        seg = (s.child_text("segment") or "").strip()
        if not seg:
            raise s.error("a <Scale> needs a <segment>")
        out.setdefault(seg, tuple(s.floats("scales", 3)))
    return out


@dataclass
class Measurement:
    """A ScaleTool ``Measurement``: marker ``pairs`` whose distances, experimental over model,
    give one scale factor, applied to ``bodies`` along ``axes`` (e.g. ``{"femur_r": "XYZ"}``)."""
    name: str
    pairs: list[tuple[str, str]]
    bodies: dict[str, str]


def read_measurements(path: str | os.PathLike) -> list[Measurement]:
    """The applied measurements of a ScaleTool setup's ``ModelScaler/MeasurementSet``."""
    root = parse_xml(path)
    found: list[Measurement] = []

    def walk(node: Node):
        for c in node.children:
            if c.tag == "Measurement":
                if not c.bool("apply", True):
                    continue
                pairs = []
                for mp in _all(c, "MarkerPair"):
                    names = (mp.child_text("markers") or "").split()
                    if len(names) != 2:
                        raise mp.error(f"a MarkerPair needs two marker names, got {names}")
                    pairs.append((names[0], names[1]))
                bodies = {}
                for bs in _all(c, "BodyScale"):
                    bodies[bs.name] = "".join((bs.child_text("axes") or "X Y Z").split()).upper()
                found.append(Measurement(c.name or "", pairs, bodies))
            else:
                walk(c)
    walk(root)
    return found


def _all(node: Node, tag: str) -> list[Node]:
    out = []
    for c in node.children:
        if c.tag == tag:
            out.append(c)
        else:
            out.extend(_all(c, tag))
    return out
