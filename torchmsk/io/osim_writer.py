"""Writing a scaled model as an OpenSim ``.osim`` file by editing the generic model's own XML.

:func:`write_scaled_osim` reads the file the model came from (comments, display settings,
controllers, everything torchmsk does not model stays as it was) and writes into it the values of
a scaled :class:`~torchmsk.model.spec.ModelSpec` (passed in; this module imports no model code):
body masses, mass centres and inertias; wrap object translations and sizes; CustomJoint
translation functions and moving path point functions (wrapped in a ``MultiplierFunction`` as
OpenSim's ScaleTool does, or its ``scale`` updated); path point locations; muscle optimal fibre and
tendon slack lengths; coupler scale factors; and the marker set (rebuilt: the spec's markers, on
their original XML where the generic model had them). Offset-frame translations and the scale
factors of attached meshes are multiplied by the factors of their base body (``scales``), as
``OffsetFrame::extendScale`` and ``Frame::scaleAttachedGeometry``.
"""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..errors import ConfigError, ModelError
from .storage import atomic_write_text

__all__ = ["write_scaled_osim", "write_scale_set"]

_AXES = ("rotation1", "rotation2", "rotation3", "translation1", "translation2", "translation3")
_MUSCLE_LENGTHS = ("optimal_fiber_length", "tendon_slack_length")
_WRAP_TYPES = ("WrapCylinder", "WrapSphere", "WrapEllipsoid")


def _num(x) -> str:
    return repr(float(x))


def _vec(values) -> str:
    return " ".join(_num(v) for v in values)


def _set(parent: ET.Element, tag: str, text: str) -> None:
    """Set the text of ``parent``'s child ``tag``, appending it where missing (OpenSim reads
    properties in any order)."""
    child = parent.find(tag)
    if child is None:
        last = parent[-1] if len(parent) else None
        child = ET.SubElement(parent, tag)
        if last is not None:
            child.tail, last.tail = last.tail, parent.text
    child.text = text


def _objects(parent: ET.Element | None, tag: str) -> list[ET.Element]:
    """Members of an OpenSim Set child ``tag`` of ``parent``."""
    node = parent.find(tag) if parent is not None else None
    objs = node.find("objects") if node is not None else None
    return [] if objs is None else list(objs)


def _join(base: str, rel: str) -> str:
    parts = [] if rel.startswith("/") else [p for p in base.split("/") if p]
    for seg in rel.strip("/").split("/"):
        if seg == "..":
            if parts:
                parts.pop()
        elif seg not in ("", "."):
            parts.append(seg)
    return "/" + "/".join(parts)


class _Frames:
    """Component paths of the model's PhysicalOffsetFrames and their base bodies."""

    def __init__(self, model: ET.Element):
        self.parent: dict[str, str] = {}
        self.nodes: dict[str, ET.Element] = {}
        ground = model.find("Ground")
        self._components(ground, "/ground")
        for b in _objects(model, "BodySet"):
            self._components(b, f"/bodyset/{b.get('name')}")
        for j in _objects(model, "JointSet"):
            owner = f"/jointset/{j.get('name')}"
            frames = j.find("frames")
            for f in ([] if frames is None else frames):
                if f.tag == "PhysicalOffsetFrame":
                    self._add(f, owner)
            self._components(j, owner)
        for c in _objects(model, "ComponentSet"):
            if c.tag == "PhysicalOffsetFrame":
                self._add(c, "/componentset")

    def _components(self, node: ET.Element | None, owner: str) -> None:
        comps = node.find("components") if node is not None else None
        for c in ([] if comps is None else comps):
            if c.tag == "PhysicalOffsetFrame":
                self._add(c, owner)

    def _add(self, node: ET.Element, owner: str) -> None:
        here = _join(owner, node.get("name", ""))
        self.parent[here] = _join(here, (node.findtext("socket_parent") or "").strip())
        self.nodes[here] = node
        self._components(node, here)

    def base_body(self, path: str, depth: int = 0) -> str:
        if path == "/ground":
            return "ground"
        if path.startswith("/bodyset/") and path.count("/") == 2:
            return path.split("/")[2]
        if path in self.parent and depth < 32:
            return self.base_body(self.parent[path], depth + 1)
        raise ModelError(f"frame {path!r} not found (no such body or PhysicalOffsetFrame)")


def _scale_meshes(frame: ET.Element, s) -> None:
    geometry = frame.find("attached_geometry")
    for g in ([] if geometry is None else geometry):
        sf = g.find("scale_factors")
        old = [float(v) for v in sf.text.split()] if sf is not None and sf.text else [1.0, 1.0, 1.0]
        _set(g, "scale_factors", _vec(a * b for a, b in zip(old, s)))


def _write_function(holder: ET.Element, function) -> ET.Element | None:
    """Write a spec ``Multiplier`` into the one function element inside ``holder``: update the
    scale of a ``MultiplierFunction``, or wrap the original function in a new one (returned)."""
    if type(function).__name__ != "Multiplier":
        return None
    current = [c for c in holder if isinstance(c.tag, str) and c.tag not in ("coordinates", "axis")]
    if len(current) != 1:
        raise ModelError(f"<{holder.tag} name={holder.get('name')!r}>: expected one function "
                         f"to scale, found {[c.tag for c in current]}")
    element = current[0]
    if element.tag == "MultiplierFunction":
        _set(element, "scale", _num(function.scale))
        return None
    index = list(holder).index(element)
    wrapper = ET.Element("MultiplierFunction", {"name": element.get("name", "")} if element.get("name") else {})
    wrapper.text, wrapper.tail = element.text, element.tail
    inner = ET.SubElement(wrapper, "function")
    element.tail = None
    inner.append(element)
    scale = ET.SubElement(wrapper, "scale")
    scale.text = _num(function.scale)
    holder.remove(element)
    holder.insert(index, wrapper)
    return wrapper


def _marker_element(name: str, frame_path: str, location, fixed: bool) -> ET.Element:
    m = ET.Element("Marker", {"name": name})
    for tag, text in (("socket_parent_frame", frame_path), ("location", _vec(location)),
                      ("fixed", "true" if fixed else "false")):
        ET.SubElement(m, tag).text = text
    return m


def _write_markers(model: ET.Element, spec, frames: _Frames) -> ET.Element:
    """Rebuild the MarkerSet from ``spec.markers``; returns its ``<objects>``."""
    marker_set = model.find("MarkerSet")
    if marker_set is None:
        marker_set = ET.SubElement(model, "MarkerSet", {"name": "markerset"})
    objects = marker_set.find("objects")
    if objects is None:
        objects = ET.Element("objects")
        marker_set.insert(0, objects)
    original = {m.get("name"): m for m in objects if m.tag == "Marker"}
    for m in list(objects):
        objects.remove(m)
    for marker in spec.markers:
        node = original.get(marker.name)
        frame = (node.findtext("socket_parent_frame") or "").strip() if node is not None else ""
        path = _join(f"/markerset/{marker.name}", frame) if frame else ""
        if node is not None and path and frames.base_body(path) == marker.frame.body and \
                _is_identity_or_same(frames, path, marker):
            _set(node, "location", _vec(marker.location))
            _set(node, "fixed", "true" if marker.fixed else "false")
        else:   # a marker from a marker set file: on its body, location in the body frame
            location = marker.frame.R @ np.asarray(marker.location, float) + marker.frame.p
            body = "/ground" if marker.frame.body == "ground" else f"/bodyset/{marker.frame.body}"
            node = _marker_element(marker.name, body, location, marker.fixed)
        objects.append(node)
    return objects


def _indent(root: ET.Element, fresh: list[ET.Element]) -> None:
    """Indent the elements made here (tabs, as OpenSim writes) at their depth in the tree."""
    depth, stack = {}, [(root, 0)]
    while stack:
        node, d = stack.pop()
        depth[node] = d
        stack.extend((c, d + 1) for c in node)
    for e in fresh:
        ET.indent(e, "\t", level=depth[e])


def _is_identity_or_same(frames: _Frames, path: str, marker) -> bool:
    """A marker kept on its original XML must sit on the frame the spec says (a body frame, or an
    offset frame: the spec's frame then is not the identity, and the location is in it)."""
    direct = path == "/ground" or (path.startswith("/bodyset/") and path.count("/") == 2)
    identity = np.allclose(marker.frame.R, np.eye(3)) and np.allclose(marker.frame.p, 0.0)
    return direct == identity


_SCALED_PARTS = {"GeometryPath", "PathPointSet", "PhysicalOffsetFrame", "WrapObjectSet",
                 "attached_geometry"}


def _check_skipped(model: ET.Element, skipped: list[str]) -> None:
    """Elements left out when the model was read (``"TAG NAME at FILE:LINE (...)"`` entries) may
    stay as they are only if OpenSim's scaling would not change them either."""
    for entry in skipped:
        tag, _, rest = entry.partition(" ")
        name = "" if rest.startswith("at ") else rest.split(" at ", 1)[0]
        for element in model.iter(tag):
            if (element.get("name") or "") != name:
                continue
            parts = sorted({d.tag for d in element.iter() if isinstance(d.tag, str)} & _SCALED_PARTS)
            if parts:
                raise ConfigError(f"{entry}: the model was read without this element, and it has "
                                  f"{parts}, which scaling changes; a scaled copy would keep it "
                                  f"unscaled. Remove it from the model or read it without skip")


def write_scaled_osim(spec, path: str | os.PathLike, *, scales: dict, source: str | None = None,
                      name: str | None = None) -> None:
    """Write ``spec`` (a scaled :class:`~torchmsk.model.spec.ModelSpec`) as an ``.osim`` file.

    Args:
        spec: the scaled model description; its bodies, joints, muscles, couplers and wrap
            objects must be the source file's (same names).
        path: the file to write (atomically).
        scales: ``{body: (sx, sy, sz)}`` the spec was scaled by (bodies not named: 1, 1, 1), for
            offset frames and attached meshes.
        source: the generic model file the spec was read from (default ``spec.file``).
        name: the model's new name (OpenSim's ScaleTool names it after the subject).
    Raises:
        ConfigError when an element the spec left out (``spec.skipped``) holds what OpenSim would
        scale (a path, a frame, wrap objects, geometry): it would be written unscaled (others,
        such as contact forces, are written as they were, as OpenSim leaves them); ModelError
        when the spec and the file disagree on an element.
    """
    source = Path(source or spec.file)
    parser = ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))
    tree = ET.parse(source, parser=parser)
    model = tree.getroot().find("Model")
    if model is None:
        raise ModelError(f"{source}: no <Model> element")
    _check_skipped(model, spec.skipped)
    if name:
        model.set("name", name)
    unit = (1.0, 1.0, 1.0)

    def factors(body: str):
        return tuple(scales.get(body, unit))

    frames = _Frames(model)
    fresh: list[ET.Element | None] = []        # new elements, indented at the end
    for fpath, node in frames.nodes.items():
        s = factors(frames.base_body(frames.parent[fpath]))
        t = [float(v) for v in (node.findtext("translation") or "0 0 0").split()]
        _set(node, "translation", _vec(a * b for a, b in zip(t, s)))
        _scale_meshes(node, factors(frames.base_body(fpath)))

    bodies = {b.get("name"): b for b in _objects(model, "BodySet")}
    wrap_nodes = {(b_name, w.get("name")): w for b_name, b in bodies.items()
                  for w in _objects(b, "WrapObjectSet")}
    ground = model.find("Ground")
    wrap_nodes.update({("ground", w.get("name")): w for w in _objects(ground, "WrapObjectSet")})
    for body in spec.bodies:
        node = bodies.get(body.name)
        if node is None:
            raise ModelError(f"{source}: no body {body.name!r} in the BodySet")
        _set(node, "mass", _num(body.mass))
        _set(node, "mass_center", _vec(body.mass_center))
        _set(node, "inertia", _vec(body.inertia))
        _scale_meshes(node, factors(body.name))
    for body, wraps in [(b.name, b.wrap_objects) for b in spec.bodies] + [("ground", spec.ground_wrap_objects)]:
        for w in wraps:
            node = wrap_nodes.get((body, w.name))
            if node is None or node.tag not in _WRAP_TYPES:
                raise ModelError(f"{source}: no wrap object {w.name!r} on {body!r}")
            _set(node, "translation", _vec(w.frame.p))
            if w.kind in ("cylinder", "sphere"):
                _set(node, "radius", _num(w.radius))
            if w.kind == "cylinder":
                _set(node, "length", _num(w.length))
            if w.kind == "ellipsoid":
                _set(node, "dimensions", _vec(w.dimensions))

    joints = {j.get("name"): j for j in _objects(model, "JointSet")}
    for joint in spec.joints:
        node = joints.get(joint.name)
        transform = node.find("SpatialTransform") if node is not None else None
        if transform is None:
            continue
        axes = {a.get("name"): a for a in transform.findall("TransformAxis")}
        for k in range(3, 6):
            if _AXES[k] in axes:
                fresh.append(_write_function(axes[_AXES[k]], joint.axes[k].function))

    constraints = {c.get("name"): c for c in _objects(model, "ConstraintSet")}
    for c in spec.couplers:
        node = constraints.get(c.name)
        if node is not None and (node.find("scale_factor") is not None or c.scale_factor != 1.0):
            _set(node, "scale_factor", _num(c.scale_factor))

    forces = {f.get("name"): f for f in _objects(model, "ForceSet")}
    for muscle in spec.muscles:
        node = forces.get(muscle.name)
        if node is None:
            raise ModelError(f"{source}: no force {muscle.name!r} in the ForceSet")
        for key in _MUSCLE_LENGTHS:
            _set(node, key, _num(muscle.params[key]))
        points = _objects(node.find("GeometryPath"), "PathPointSet")
        if len(points) != len(muscle.path):
            raise ModelError(f"{source}: muscle {muscle.name!r} has {len(points)} path points, the "
                             f"model {len(muscle.path)}")
        for xml_point, point in zip(points, muscle.path):
            if xml_point.find("location") is not None or point.kind != "moving":
                _set(xml_point, "location", _vec(point.location))
            if point.kind == "moving":
                for i, axis in enumerate("xyz"):
                    holder = xml_point.find(f"{axis}_location")
                    if holder is not None:
                        fresh.append(_write_function(holder, point.functions[i]))

    fresh.append(_write_markers(model, spec, frames))
    _indent(tree.getroot(), [e for e in fresh if e is not None])
    text = ET.tostring(tree.getroot(), encoding="unicode")
    atomic_write_text(path, '<?xml version="1.0" encoding="UTF-8" ?>\n' + text + "\n")


def write_scale_set(path: str | os.PathLike, factors: dict, *, name: str = "scale_set") -> None:
    """Write scale factors ``{body: (sx, sy, sz)}`` as an OpenSim ``ScaleSet`` file (what
    ScaleTool's ``output_scale_file`` holds; :func:`torchmsk.io.ik_setup.read_scale_set` and
    ``torchmsk ik --scale-set`` read it)."""
    root = ET.Element("OpenSimDocument", {"Version": "40000"})
    scale_set = ET.SubElement(root, "ScaleSet", {"name": name})
    objects = ET.SubElement(scale_set, "objects")
    for body, f in factors.items():
        scale = ET.SubElement(objects, "Scale", {"name": ""})
        ET.SubElement(scale, "scales").text = _vec(f)
        ET.SubElement(scale, "segment").text = body
        ET.SubElement(scale, "apply").text = "true"
    ET.SubElement(scale_set, "groups")
    ET.indent(root, "\t")
    atomic_write_text(path, '<?xml version="1.0" encoding="UTF-8" ?>\n'
                      + ET.tostring(root, encoding="unicode") + "\n")
