"""BVH -> model mapping files (``configs/bvh_maps/*.yaml``): which BVH joint centres (or End Sites)
are virtual markers on which model bodies, the BVH's units and up axis, the segments that pick the
units, the bodies scaled by joint pairs, and weak coordinate tasks for what the joints do not
observe. Plain records, no torch; :func:`torchmsk.optim.ik.run_bvh_ik` uses them.

>>> bvh_map = read_bvh_map("cmu_poser_to_gait2392")     # a name under configs/bvh_maps/, or a path
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace

__all__ = ["BVHMap", "BVHMapEntry", "read_bvh_map", "bvh_map_path", "configs_dir"]


@dataclass
class BVHMapEntry:
    joint: str                          # BVH joint, or "J/End" for its End Site
    body: str                           # model body
    location: tuple[float, float, float]  # in the body's frame, metres
    weight: float = 1.0
    offset: tuple[float, float, float] | None = None   # in the BVH joint's frame, BVH units


@dataclass
class BVHMap:
    """A virtual-marker map (``configs/bvh_maps/*.yaml``): BVH joint centres tied to model points."""
    entries: list[BVHMapEntry]
    units: float | str = "auto"         # metres per BVH unit, or "auto"
    up: str = "y"
    segments: list[tuple[str, str]] = field(default_factory=list)
    skeleton: str = ""
    root: str = ""
    model: str = ""
    file: str = ""
    scale: dict[str, tuple[str, str]] = field(default_factory=dict)   # body -> BVH joint pair
    # coordinate -> (value: deg for rotations, m for translations; weight per rad² or m²): weak
    # IK tasks for what the joint centres do not observe (a foot's roll, the toes)
    coordinates: dict[str, tuple[float, float]] = field(default_factory=dict)

    def scaled(self, factors: dict[str, tuple[float, float, float]], units: float | None = None
               ) -> "BVHMap":
        """The map for a model scaled by ``factors`` (``{body: (sx, sy, sz)}``): every model point
        scales with its body (as OpenSim's markers do); ``units`` (metres per BVH unit) replace
        the map's if given."""
        entries = [replace(e, location=tuple(float(v) * f for v, f in
                                             zip(e.location, factors.get(e.body, (1.0, 1.0, 1.0)))))
                   for e in self.entries]
        return replace(self, entries=entries, units=self.units if units is None else float(units))


def configs_dir():
    """torchmsk's ``configs/`` folder (:func:`torchmsk.data.config_dir`)."""
    from ..data import config_dir
    return config_dir()


def bvh_map_path(name: str | os.PathLike):
    """Where the BVH map ``name`` is: an existing path, or a name (with or without ``.yaml``)
    under ``configs/bvh_maps/`` (:func:`configs_dir`).

    Raises:
        DataNotFoundError listing the maps that exist.
    """
    from pathlib import Path
    from ..errors import DataNotFoundError
    p = Path(name)
    if p.is_file():
        return p
    folder = configs_dir() / "bvh_maps"
    for cand in (folder / p.name, folder / f"{p.name}.yaml"):
        if cand.is_file():
            return cand
    have = sorted(x.stem for x in folder.glob("*.yaml")) if folder.is_dir() else []
    raise DataNotFoundError(f"BVH map {str(name)!r} not found as a file nor in {folder} (maps there: "
                            f"{have}); set TORCHMSK_CONFIGS to a folder holding bvh_maps/")


def read_bvh_map(name: str | os.PathLike) -> BVHMap:
    """Read a BVH map YAML file (see ``configs/bvh_maps/cmu_poser_to_gait2392.yaml`` for the
    format) by path or by name (:func:`bvh_map_path`).

    Raises:
        ConfigError naming the file and key for malformed entries.
    """
    import yaml
    from ..errors import ConfigError
    path = bvh_map_path(name)
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("markers"), dict) or not doc["markers"]:
        raise ConfigError(f"{path}: a BVH map needs a 'markers:' mapping of BVH joints to "
                          f"{{body, location, weight}}")
    entries = []
    for joint, e in doc["markers"].items():
        if not isinstance(e, dict) or "body" not in e:
            raise ConfigError(f"{path}: markers.{joint} needs at least 'body' (and 'location')")
        loc = e.get("location", [0, 0, 0])
        off = e.get("offset")
        if len(loc) != 3 or (off is not None and len(off) != 3):
            raise ConfigError(f"{path}: markers.{joint}: location/offset need three numbers")
        entries.append(BVHMapEntry(str(joint), str(e["body"]), tuple(float(v) for v in loc),
                                   float(e.get("weight", 1.0)),
                                   None if off is None else tuple(float(v) for v in off)))
    units = doc.get("units", "auto")
    if not (units == "auto" or isinstance(units, (int, float))):
        raise ConfigError(f"{path}: units must be 'auto' or metres per BVH unit, got {units!r}")
    segs = doc.get("segments") or []
    if any(not isinstance(s, (list, tuple)) or len(s) != 2 for s in segs):
        raise ConfigError(f"{path}: segments must be pairs of BVH joint names")
    scale = doc.get("scale") or {}
    if not isinstance(scale, dict):
        raise ConfigError(f"{path}: scale must map model bodies to a pair of BVH joints")
    joints = {e.joint for e in entries}
    for b, pair in scale.items():
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            raise ConfigError(f"{path}: scale.{b} must be a pair of BVH joints, got {pair!r}")
        unmapped = [j for j in pair if j not in joints]
        if unmapped:
            raise ConfigError(f"{path}: scale.{b} names {unmapped}, which have no marker entry")
    coords = doc.get("coordinates") or {}
    if not isinstance(coords, dict):
        raise ConfigError(f"{path}: coordinates must map coordinate names to {{value, weight}}")
    tasks = {}
    for name, c in coords.items():
        try:
            value, weight = float(c.get("value", 0.0)), float(c["weight"])
        except (AttributeError, KeyError, TypeError, ValueError):
            raise ConfigError(f"{path}: coordinates.{name} needs a numeric weight (and value, "
                              f"default 0), got {c!r}") from None
        if weight < 0:
            raise ConfigError(f"{path}: coordinates.{name}.weight must be >= 0, got {weight}")
        tasks[str(name)] = (value, weight)
    return BVHMap(entries, units, str(doc.get("up", "y")), [tuple(s) for s in segs],
                  str(doc.get("skeleton", "")), str(doc.get("root", "")), str(doc.get("model", "")),
                  str(path), {str(b): (str(p[0]), str(p[1])) for b, p in scale.items()}, tasks)
