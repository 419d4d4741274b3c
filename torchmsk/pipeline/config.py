"""The run configuration as typed records, validated once at the edge.

``torchmsk convert`` composes a Hydra config from ``configs/`` (struct mode: a typo'd key is
Hydra's error); :func:`parse_config` turns it — or any plain mapping of the same shape, merged over
the shipped defaults — into a :class:`RunConfig`. Every value is checked here (type, range,
finiteness, known options) with its dotted key in the message (``effect.strength=-1: must be in
[0, 1]``); :meth:`RunConfig.check` then checks the names (muscles, bodies) against the loaded model,
before any optimisation starts.

Defaults live in one place, the YAML files of ``configs/`` (``convert.yaml`` and the group options
it selects; an effect's in ``configs/effect/<name>.yaml``): the records have none. The ranges and
choices of each field are its dataclass metadata (``ge``, ``gt``, ``le``, ``lt``, ``choices``,
``parse``); fields marked ``hash=False`` (threads, progress, checkpoint interval, ...) do not
change the result and stay out of :func:`config_hash`.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import json
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field

from ..data import config_dir
from ..effects import Effect, effect_class
from ..errors import ConfigError
from ..optim.converter import ConvertSettings

__all__ = ["RunConfig", "ModelConfig", "ActuatorConfig", "ContactPointConfig", "MuscleConfig", "MotionConfig",
           "ContactConfig", "OptimConfig",
           "EffectContactConfig", "parse_config", "parse_effects", "shipped_defaults", "default_settings",
           "config_hash", "config_changes", "plain"]


@dataclass(frozen=True)
class MuscleConfig:
    family: str = field(metadata={"choices": ("degroote2016", "thelen2003", "millard2012")})
    tendon: str = field(metadata={"choices": ("elastic", "rigid")})
    passive: bool


@dataclass(frozen=True)
class ActuatorConfig:
    """``model.actuators``: the ideal actuators that share the feasibility QP with the muscles
    (:func:`torchmsk.pipeline.problem.load_actuators`)."""
    own: bool                                # the model's own Coordinate/Point/Torque actuators
    files: tuple[str, ...]                   # OpenSim actuator (<ForceSet>) XML files
    # N·m: a CoordinateActuator of this bound on each actuated coordinate no muscle crosses and
    # no actuator drives (null: none)
    unmuscled: float | None = field(metadata={"gt": 0.0})
    max_torque: float = field(metadata={"gt": 0.0})   # N·m (N): the bound of an infinite control


@dataclass(frozen=True)
class ModelConfig:
    file: str
    skip: tuple[str, ...]
    muscle: MuscleConfig
    actuators: ActuatorConfig
    # an OpenSim ScaleSet (ScaleTool's applied factors) scaling ``file``, and an OpenSim MarkerSet
    # replacing / adding its markers (a lab's marker set on a generic model), as ``torchmsk ik
    # --scale-set/--marker-set``
    scaleset: str | None
    markerset: str | None


@dataclass(frozen=True)
class MotionConfig:
    """``motion``: one source — an OpenSim ``.mot``/``.sto`` (``file``), a BVH brought onto the model
    by IK (``bvh`` + ``map``), or captured markers brought onto the model by OpenSim-style IK
    (``markers`` and/or ``ik_setup``; optionally after ``scale_setup`` scales the model)."""
    file: str | None
    bvh: str | None
    map: str | None
    markers: str | None                      # .trc/.c3d (default: the IK setup's <marker_file>)
    ik_setup: str | None                     # InverseKinematicsTool setup: its task set and time range
    scale_setup: str | None                  # ScaleTool setup run on model.file first
    start: float | None                      # s
    end: float | None                        # s
    fps: float | None = field(metadata={"gt": 0.0})
    lowpass: float | None = field(metadata={"gt": 0.0})     # Hz
    # the trial's force plates (an OpenSim ExternalLoads .xml naming its GRF .mot): contact from them
    external_loads: str | None
    # what the motion is (which naturalness measures and literature bands report.json gets)
    kind: str | None = field(metadata={"choices": ("walk", "kick", None), "hash": False})


def _ground_height(value, key):
    if value in (None, "auto"):
        return None
    return _number(value, key, float)


@dataclass(frozen=True)
class ContactPointConfig:
    """One of ``contact.points``: a point fixed on ``body`` (``location`` in its frame, m)."""
    body: str
    location: tuple[float, float, float]
    foot: str = field(metadata={"choices": ("right", "left")})


@dataclass(frozen=True)
class ContactConfig:
    split: str = field(metadata={"choices": ("zmp", "com")})
    margin: float = field(metadata={"ge": 0.0})              # m
    height_threshold: float = field(metadata={"gt": 0.0})    # m
    speed_threshold: float = field(metadata={"gt": 0.0})     # m/s
    force_threshold: float = field(metadata={"gt": 0.0})     # N: a foot is down on its plate (motion.external_loads)
    ground_height: float | None = field(metadata={"parse": _ground_height})   # None: auto
    points: tuple[ContactPointConfig, ...] | None   # None: the model's Delp-style feet


def _shortenings(value, key: str) -> tuple[float, ...]:
    """A non-empty list of distinct stance shortenings (s, each >= 0)."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)) or not value:
        raise ConfigError(f"{key}={_show(value)}: must be a non-empty list of seconds, e.g. [0, 0.03]")
    out = tuple(_number(v, f"{key}[{i}]", float, {"ge": 0.0}) for i, v in enumerate(value))
    if len(set(out)) != len(out):
        raise ConfigError(f"{key}={_show(value)}: candidates must be distinct")
    return out


@dataclass(frozen=True)
class EffectContactConfig:
    double_support_extension: float = field(metadata={"ge": 0.0})   # s
    extension_points: str = field(metadata={"choices": ("last", "all")})
    heel_stance_fraction: float = field(metadata={"ge": 0.0, "le": 1.0})
    stance_shortening: tuple[float, ...] = field(metadata={"parse": _shortenings})   # s: candidates
    stance_side: str = field(metadata={"choices": ("right", "left")})

    @property
    def identity(self) -> bool:
        return (self.double_support_extension == 0.0 and self.heel_stance_fraction == 1.0
                and self.stance_shortening == (0.0,))


@dataclass(frozen=True)
class OptimConfig:
    """The ``optim`` group: the converter's settings for the retarget (``settings``), for the
    conversion after an effect (``effect``: ``optim.effect.*`` over ``settings``) and for each
    fatigue repetition (``repetition``), and the pipeline's own keys."""
    settings: ConvertSettings = field(metadata={"flat": True})    # its keys are optim.<key>
    effect: ConvertSettings
    repetition: ConvertSettings
    knot_spacing: float = field(metadata={"gt": 0.0})        # s
    paths: str = field(metadata={"choices": ("exact", "polynomial")})
    effect_stages: int = field(metadata={"ge": 1})
    effect_contact: EffectContactConfig
    checkpoint_every: int = field(metadata={"ge": 0, "hash": False})   # iterations (0: stage ends only)


@dataclass(frozen=True)
class RunConfig:
    model: ModelConfig
    motion: MotionConfig
    contact: ContactConfig
    optim: OptimConfig
    effects: tuple[Effect, ...]              # the effect and those it combines (``with``), 'none' left out
    effect: dict                             # the effect node as given (defaults filled), for run.json
    dtype: str = field(metadata={"choices": ("float64", "float32")})
    resume: bool = field(metadata={"hash": False})
    threads: int | None = field(metadata={"ge": 1, "hash": False})
    render: dict = field(metadata={"hash": False})
    extra: dict                              # other top-level keys of the shipped config (other tools')

    def check(self, model) -> None:
        """Names against the loaded model: each effect's muscles and bodies (before any
        optimisation starts)."""
        for key, e in zip(_effect_keys(self.effect), self.effects):
            e.check(model, key)

    @property
    def fatigue(self):
        return next((e for e in self.effects if e.name == "fatigue"), None)


# ---- values --------------------------------------------------------------------------------------
def _show(value) -> str:
    return json.dumps(value, default=str) if not isinstance(value, float) else f"{value:g}"


def _number(value, key: str, kind=float, meta: Mapping | None = None):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        if isinstance(value, str):           # Hydra leaves "1e-3"-like strings as they are
            try:
                value = float(value)
            except ValueError:
                raise ConfigError(f"{key}={value!r}: must be a number") from None
        else:
            raise ConfigError(f"{key}={_show(value)}: must be a number")
    if not math.isfinite(value):
        raise ConfigError(f"{key}={value}: must be a finite number")
    if kind is int:
        if float(value) != int(value):
            raise ConfigError(f"{key}={_show(value)}: must be a whole number")
        value = int(value)
    else:
        value = float(value)
    meta = meta or {}
    lo = meta.get("ge", meta.get("gt"))
    hi = meta.get("le", meta.get("lt"))
    bad = (("ge" in meta and value < meta["ge"]) or ("gt" in meta and value <= meta["gt"])
           or ("le" in meta and value > meta["le"]) or ("lt" in meta and value >= meta["lt"]))
    if bad:
        if lo is not None and hi is not None:
            what = f"in {'[' if 'ge' in meta else '('}{lo:g}, {hi:g}{']' if 'le' in meta else ')'}"
        elif lo is not None:
            what = f"{'>=' if 'ge' in meta else '>'} {lo:g}"
        else:
            what = f"{'<=' if 'le' in meta else '<'} {hi:g}"
        raise ConfigError(f"{key}={_show(value)}: must be {what}")
    return value


def _value(tp, value, key: str, meta: Mapping):
    """``value`` as the annotated type ``tp`` (validated)."""
    if "parse" in meta:
        return meta["parse"](value, key)
    if "choices" in meta:
        if value not in meta["choices"]:
            raise ConfigError(f"{key}={_show(value)}: choose one of "
                              f"{', '.join('null' if c is None else str(c) for c in meta['choices'])}")
        return value
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (tp,) = [a for a in args if a is not type(None)]
        return _value(tp, value, key, meta)
    if dataclasses.is_dataclass(tp):
        return build(tp, value, key)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}={_show(value)}: must be true or false")
        return value
    if tp in (int, float):
        return _number(value, key, tp, meta)
    if tp is str:
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{key}={_show(value)}: must be a (non-empty) string")
        return value
    if tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}={_show(value)}: must be a mapping")
        return dict(value)
    if origin is tuple:
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}={_show(value)}: must be a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_value(args[0], v, f"{key}[{i}]", {}) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}={_show(value)}: must be {len(args)} numbers")
        return tuple(_value(a, v, f"{key}[{i}]", {}) for i, (a, v) in enumerate(zip(args, value)))
    raise TypeError(f"{key}: no parser for the annotation {tp!r}")  # a programming error, not the user's


@functools.cache
def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def build(cls, mapping, key: str):
    """A typed record ``cls`` from ``mapping`` (every field required, unknown keys refused)."""
    if not isinstance(mapping, Mapping):
        raise ConfigError(f"{key}={_show(mapping)}: must be a mapping")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise ConfigError(f"{key} has no key(s) {unknown}; it takes {', '.join(fields)}")
    missing = [n for n in fields if n not in mapping]
    if missing:
        raise ConfigError(f"{key} lacks {missing}")
    hints = _hints(cls)
    out = cls(**{n: _value(hints[n], mapping[n], f"{key}.{n}", f.metadata) for n, f in fields.items()})
    if hasattr(out, "validate"):
        out.validate(key)
    return out


# ---- the shipped defaults ------------------------------------------------------------------------
def _load_yaml(path) -> dict:
    from omegaconf import OmegaConf
    try:
        return OmegaConf.to_container(OmegaConf.load(path), resolve=False) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None


@functools.cache
def _shipped(folder) -> dict:
    top = _load_yaml(folder / "convert.yaml")
    out = {k: v for k, v in top.items() if k not in ("defaults", "hydra")}
    for entry in top.get("defaults", []):
        if not isinstance(entry, Mapping):
            continue                          # _self_
        for group, option in entry.items():
            group = group.removeprefix("optional ").strip()
            if group.startswith("override ") or "/" in group or option is None:
                continue                      # hydra/..., optional experiments
            out[group] = _load_yaml(folder / group / f"{option}.yaml")
    return out


def shipped_defaults() -> dict:
    """The config ``torchmsk convert`` composes with no overrides (plain containers)."""
    return copy.deepcopy(_shipped(config_dir()))


def _effect_defaults(cls) -> dict:
    return copy.deepcopy(_effect_file(cls.config_file()))


@functools.cache
def _effect_file(path) -> dict:
    return {k: v for k, v in _load_yaml(path).items() if k not in ("name", "with")}


def _merge(base: dict, over: Mapping) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def plain(cfg) -> dict:
    """A Hydra/OmegaConf node (or mapping) as plain Python containers."""
    from omegaconf import OmegaConf
    if OmegaConf.is_config(cfg):
        return OmegaConf.to_container(cfg, resolve=True)
    return copy.deepcopy(dict(cfg))


# ---- effects -------------------------------------------------------------------------------------
def _effect_keys(node: Mapping) -> list[str]:
    keys = [] if node.get("name") == "none" else ["effect"]
    return keys + [f"effect.with[{i}]" for i, e in enumerate(node.get("with") or [])
                   if not (isinstance(e, Mapping) and e.get("name") == "none")]


def _effect_node(node) -> dict:
    """The effect node with each effect's defaults filled in from its YAML file."""
    if not isinstance(node, Mapping):
        raise ConfigError(f"effect={_show(node)}: must be a mapping with a name")
    node = dict(node)
    out = []
    for key, e in [("effect", node)] + [(f"effect.with[{i}]", e) for i, e in enumerate(node.get("with") or [])]:
        if not isinstance(e, Mapping):
            raise ConfigError(f"{key}={_show(e)}: must be a mapping with a name")
        if key != "effect" and "with" in e:
            raise ConfigError(f"{key}.with: effects combine one level deep (list them all in effect.with)")
        name = e.get("name", "none")
        params = {k: v for k, v in e.items() if k not in ("name", "with")}
        if name != "none":
            params = _merge(_effect_defaults(effect_class(name, f"{key}.name")), params)
        elif params:
            raise ConfigError(f"{key}: the effect none takes no parameters, got {sorted(params)}")
        out.append({"name": name, **params})
    if not isinstance(node.get("with", []), (list, tuple)):
        raise ConfigError(f"effect.with={_show(node.get('with'))}: must be a list of effects")
    return {**out[0], "with": out[1:]}


def parse_effects(node: Mapping) -> tuple[Effect, ...]:
    """The effect node's effects (``with`` included, ``none`` left out), typed and validated."""
    node = _effect_node(node)
    entries = [node] + list(node["with"])
    keys = ["effect"] + [f"effect.with[{i}]" for i in range(len(node["with"]))]
    effects = tuple(build(effect_class(e["name"], f"{k}.name"), {n: v for n, v in e.items() if n not in ("name", "with")}, k)
                    for k, e in zip(keys, entries) if e["name"] != "none")
    if sum(e.name == "fatigue" for e in effects) > 1:
        raise ConfigError("effect: only one fatigue effect can be combined")
    return effects


# ---- the run -------------------------------------------------------------------------------------
_SETTINGS = {f.name for f in dataclasses.fields(ConvertSettings)}
_STAGES = ("effect", "repetition")


def _optim(node, key="optim") -> OptimConfig:
    if not isinstance(node, Mapping):
        raise ConfigError(f"{key}={_show(node)}: must be a mapping")
    own = {f.name for f in dataclasses.fields(OptimConfig)} - {"settings"}
    unknown = sorted(set(node) - _SETTINGS - own)
    if unknown:
        raise ConfigError(f"{key} has no key(s) {unknown}")
    settings = build(ConvertSettings, {k: node[k] for k in _SETTINGS & set(node)}, key)
    stages = {}
    for stage in _STAGES:
        over = node.get(stage) or {}
        if not isinstance(over, Mapping):
            raise ConfigError(f"{key}.{stage}={_show(over)}: must be a mapping of optim settings")
        bad = sorted(set(over) - _SETTINGS)
        if bad:
            raise ConfigError(f"{key}.{stage} has no key(s) {bad}; it takes the optim settings "
                              f"({', '.join(sorted(_SETTINGS))})")
        values = {**dataclasses.asdict(settings), **{k: v for k, v in over.items() if v is not None}}
        stages[stage] = build(ConvertSettings, values, f"{key}.{stage}")
    rest = {k: node[k] for k in own - set(_STAGES) if k in node}
    fields = {f.name: f for f in dataclasses.fields(OptimConfig)}
    missing = sorted(own - set(_STAGES) - set(rest))
    if missing:
        raise ConfigError(f"{key} lacks {missing}")
    hints = _hints(OptimConfig)
    return OptimConfig(settings=settings, **stages,
                       **{k: _value(hints[k], v, f"{key}.{k}", fields[k].metadata) for k, v in rest.items()})


def parse_config(cfg) -> RunConfig:
    """The typed, validated run config of a Hydra config or a plain mapping (merged over
    :func:`shipped_defaults`: a partial mapping takes the shipped value of every key it lacks;
    an effect's parameters default to its ``configs/effect/<name>.yaml``)."""
    cfg = plain(cfg)
    defaults = shipped_defaults()
    unknown = sorted(set(cfg) - set(defaults) - {"hydra"})
    if unknown:
        raise ConfigError(f"the config has no top-level key(s) {unknown}; it takes {', '.join(defaults)}")
    effect_given = cfg.pop("effect", None)
    merged = _merge(defaults, cfg)
    effect = _effect_node(effect_given if effect_given is not None else defaults["effect"])
    motion = build(MotionConfig, merged["motion"], "motion")
    model = build(ModelConfig, merged["model"], "model")
    _check_sources(motion, model)
    top = {f.name: f for f in dataclasses.fields(RunConfig)}
    hints = _hints(RunConfig)
    scalars = {k: _value(hints[k], merged.get(k), k, top[k].metadata) for k in ("dtype", "resume", "threads")}
    return RunConfig(model=model, motion=motion,
                     contact=build(ContactConfig, merged["contact"], "contact"),
                     optim=_optim(merged["optim"]), effects=parse_effects(effect), effect=effect,
                     render=dict(merged.get("render") or {}),
                     extra={k: v for k, v in merged.items() if k not in top and k != "hydra"}, **scalars)


def _check_sources(motion: MotionConfig, model: ModelConfig) -> None:
    """Exactly one motion source, and the keys each needs or refuses."""
    markers = motion.markers or motion.ik_setup
    given = {k: v for k, v in (("motion.file", motion.file), ("motion.bvh", motion.bvh),
                               ("motion.markers", motion.markers), ("motion.ik_setup", motion.ik_setup)) if v}
    if bool(motion.file) + bool(motion.bvh) + bool(markers) != 1:
        shown = ", ".join(f"{k}={_show(v)}" for k, v in given.items()) or "motion.file=null, motion.bvh=null"
        raise ConfigError(f"{shown}: give exactly one motion source (an OpenSim .mot/.sto as motion.file, a BVH "
                          f"as motion.bvh with motion.map, or markers as motion.markers=FILE.trc|.c3d "
                          f"and/or motion.ik_setup=IK_SETUP.xml)")
    if motion.bvh and not motion.map:
        raise ConfigError("motion.map=null: motion.bvh needs a BVH map name (e.g. cmu_poser_to_gait2392)")
    if motion.scale_setup and not markers:
        raise ConfigError(f"motion.scale_setup={_show(motion.scale_setup)}: scaling needs a marker motion "
                          f"(motion.markers / motion.ik_setup); a .mot or BVH motion was solved on its own model")
    if motion.scale_setup and (model.scaleset or model.markerset):
        keys = [k for k, v in (("model.scaleset", model.scaleset), ("model.markerset", model.markerset)) if v]
        raise ConfigError(f"{', '.join(keys)} with motion.scale_setup={_show(motion.scale_setup)}: the scale "
                          f"setup scales model.file itself (its <GenericModelMaker><marker_set_file> sets the "
                          f"markers); give one or the other")
    if motion.start is not None and motion.end is not None and not motion.start < motion.end:
        raise ConfigError(f"motion.start={motion.start:g}, motion.end={motion.end:g}: start must be before end")


def default_settings(**changes) -> ConvertSettings:
    """The shipped optim settings (``configs/optim/default.yaml``), with ``changes``."""
    return dataclasses.replace(parse_config({}).optim.settings, **changes)


# ---- the config hash -----------------------------------------------------------------------------
def _leaves(record, prefix: str = "") -> dict:
    """Dotted key -> value of every result-defining leaf (fields marked ``hash=False`` left out)."""
    if isinstance(record, Effect):
        return {f"{prefix}.{k}": v for k, v in _leaves_of(record).items()} | {f"{prefix}.name": record.name}
    if dataclasses.is_dataclass(record):
        out = {}
        for f in dataclasses.fields(record):
            if f.metadata.get("hash", True):
                key = prefix if f.metadata.get("flat") else f"{prefix}.{f.name}" if prefix else f.name
                out.update(_leaves(getattr(record, f.name), key))
        return out
    if isinstance(record, dict):
        out = {}
        for k, v in record.items():
            out.update(_leaves(v, f"{prefix}.{k}"))
        return out
    return {prefix: list(record) if isinstance(record, tuple) else record}


def _leaves_of(effect: Effect) -> dict:
    out = {}
    for f in dataclasses.fields(effect):
        v = getattr(effect, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def config_changes(cfg: RunConfig) -> dict:
    """The result-defining keys whose values differ from the shipped defaults (an effect's from
    its own defaults): dotted key -> value."""
    base = _leaves(dataclasses.replace(parse_config({}), effects=(), effect={}))
    leaves = _leaves(dataclasses.replace(cfg, effects=(), effect={}))
    out = {k: v for k, v in leaves.items() if k not in base or base[k] != v}
    for i, e in enumerate(cfg.effects):
        defaults = _leaves_of(build(type(e), _effect_defaults(type(e)), "effect"))
        out[f"effects[{i}].name"] = e.name
        out.update({f"effects[{i}].{k}": v for k, v in _leaves_of(e).items() if defaults.get(k) != v})
    return out


def config_hash(cfg: RunConfig) -> str:
    """A hash of what defines the run's result: the keys that differ from their defaults (so a
    new option at its default, or a key spelled out at its default, leaves it unchanged)."""
    return hashlib.sha256(json.dumps(config_changes(cfg), sort_keys=True, default=str).encode()).hexdigest()[:16]
