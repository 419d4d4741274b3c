"""Scaling a generic model to a subject (OpenSim's ``ModelScaler`` + ``Model::scale``).

Scale factors are three numbers per body (x, y, z of the body frame). Applying them
(:func:`scale_spec`) does what ``Model::scale`` (OpenSim 4.6) does to the parts torchmsk uses,
each component by the factors of the body its frame is fixed on:

- joint frames: the parent / child offset-frame translations scale (``OffsetFrame::extendScale``);
  joint translation functions that are not a plain coordinate (``LinearFunction`` 1, 0) are
  wrapped in a ``MultiplierFunction`` by ``|axis| . s_parent`` (``SpatialTransform::scale``);
- markers, mesh frames and scales, muscle path points (moving points' functions per axis) scale;
- a ``CoordinateCouplerConstraint`` whose dependent coordinate is a translation scales its
  ``scale_factor`` by its joint's parent factor (uniform factors only, as OpenSim);
- mass centres scale; masses scale by ``|sx sy sz|`` unless the mass distribution is preserved;
  inertias follow ``Body::scaleInertialProperties`` (exactly s^2 for uniform factors, OpenSim's
  cylinder model otherwise); then, given a subject ``mass > 0``, every body's mass and inertia is
  multiplied by one factor so that the total is that mass (``Body::scaleMass``);
- wrap objects: frame translations scale; a cylinder's radius by the mean of ``|s * x|`` and
  ``|s * y|`` over its axes x, y in the body, its length by ``|s * z|``; an ellipsoid's semi-axes
  by ``|s * axis|``; a sphere's radius by the mean of the three factors (``Wrap*::extendScale``).

:func:`scale_model` builds the scaled :class:`Model` and, as ``Muscle::postScale``, scales each
muscle's optimal fibre length and tendon slack length by the ratio of its path length at the
default pose after / before (every muscle class but ``RigidTendonMuscle``, as OpenSim). The
lengths are torchmsk's consistent path lengths; OpenSim takes ``GeometryPath::getLength``, which
differs for paths over two or more active wrap objects (issue 17); at the default poses of
gait2392, Rajagopal2016 and Hamner2010 the lengths agree with OpenSim 4.6's within 1e-10.

:func:`measurement_scale_factors` computes factors from a static trial: for each ScaleTool
``Measurement`` the mean over its marker pairs of (experimental distance, averaged over the
frames) / (model distance at the default pose), applied to the named bodies and axes.
"""
from __future__ import annotations

import copy
import warnings
from dataclasses import replace

import numpy as np
import torch

from ..errors import ConfigError, ModelError, MotionError
from ..io.ik_setup import MarkerRecord
from ..model.spec import FrameRef, Linear, MarkerSpec, ModelSpec, Multiplier

__all__ = ["scale_spec", "scale_model", "replace_markers", "marker_spec", "measurement_scale_factors",
           "scale_inertia", "frame_range"]


#: muscle classes whose ``postScale`` leaves the fibre and tendon lengths alone (OpenSim 4.6)
_NOT_POST_SCALED = ("RigidTendonMuscle",)


def _frame(f: FrameRef, s: np.ndarray) -> FrameRef:
    return FrameRef(f.body, f.R, np.asarray(f.p, float) * s)


def _is_dof(function) -> bool:
    return isinstance(function, Linear) and function.slope == 1.0 and function.intercept == 0.0


def _multiply(function, k: float):
    if isinstance(function, Multiplier):
        return Multiplier(function.function, function.scale * k)
    return Multiplier(function, k)


def _numerically_equal(a: float, b: float, tol: float = np.finfo(float).eps ** 0.875) -> bool:
    """SimTK::isNumericallyEqual: equal to SignificantReal, relative to the larger magnitude."""
    scale = max(abs(a), abs(b))
    return abs(a - b) <= (tol * scale if scale > 1 else tol)


def scale_inertia(inertia, mass_before: float, mass_after: float, s: np.ndarray,
                  scale_mass: bool) -> tuple[float, ...]:
    """OpenSim's ``Body::scaleInertialProperties`` on ``(xx, yy, zz, xy, xz, yz)``."""
    xx, yy, zz, xy, xz, yz = inertia
    I = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]], float)
    k = abs(s[0] * s[1] * s[2])
    if mass_after <= np.finfo(float).eps:
        I = I * 0.0
    elif _numerically_equal(s[0], s[1]) and _numerically_equal(s[1], s[2]):
        I = I * (k if scale_mass else 1.0) * s[0] * s[0]
    else:
        # a cylinder about its smallest principal diagonal component
        axis = int(np.argmin([I[0, 0], I[1, 1], I[2, 2]]))
        radius = np.sqrt(max(2.0 * I[axis, axis] / mass_before, 0.0))
        oa = 1 if axis == 0 else 0
        length = np.sqrt(max(12.0 * (I[oa, oa] - 0.25 * mass_before * radius ** 2) / mass_before, 0.0))
        length *= s[axis]
        others = [i for i in range(3) if i != axis]
        r2 = radius * s[others[0]] * radius * s[others[1]]
        diag = np.full(3, mass_after * (length ** 2 / 12.0 + 0.25 * r2))
        diag[axis] = 0.5 * mass_after * r2
        off = I.copy()
        np.fill_diagonal(off, 0.0)
        off = off * np.outer(s, s) * (k if scale_mass else 1.0)
        I = off + np.diag(diag)
    return (I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2])


def scale_spec(spec: ModelSpec, factors: dict[str, tuple[float, float, float]], *,
               preserve_mass_distribution: bool = False, mass: float | None = None,
               unknown: str = "ignore") -> ModelSpec:
    """A copy of ``spec`` scaled by per-body ``factors`` (bodies not named keep 1, 1, 1).

    Args:
        factors: ``{body: (sx, sy, sz)}``; entries for frames that are not bodies (ScaleSets
            written by OpenSim list ``*_offset`` frames too) are skipped unless ``unknown="error"``.
        preserve_mass_distribution: keep every body's mass (then ``mass`` rescales them all to
            that total), as ScaleTool's flag; otherwise masses scale with volume.
        mass: the subject's total mass (kg): when given and > 0 the scaled masses (and
            inertias) are all multiplied by one factor to reach it, whether or not the mass
            distribution is preserved (``Model::scale``'s ``finalMass``).
    Raises:
        ModelError for non-uniform factors on the parent of a translational coupled coordinate
        (OpenSim cannot scale that either).
    """
    bodies = {b.name for b in spec.bodies} | {"ground"}
    strangers = [k for k in factors if k not in bodies]
    if strangers and unknown == "error":
        raise ModelError(f"scale factors for {strangers}, which are not bodies of {spec.name!r}")
    S = {b: np.asarray(factors.get(b, (1.0, 1.0, 1.0)), float) for b in bodies}
    out = copy.deepcopy(spec)
    for b in out.bodies:
        s = S[b.name]
        before = b.mass
        scale_mass = not preserve_mass_distribution
        b.mass = before * abs(s[0] * s[1] * s[2]) if scale_mass else before
        b.inertia = scale_inertia(b.inertia, before, b.mass, s, scale_mass)
        b.mass_center = tuple(np.asarray(b.mass_center, float) * s)
        b.meshes = [replace(m, frame=_frame(m.frame, S[m.frame.body]),
                            scale=tuple(np.asarray(m.scale, float) * S[m.frame.body]))
                    for m in b.meshes]
        b.wrap_objects = [_scale_wrap(w, S[w.frame.body]) for w in b.wrap_objects]
    out.ground_wrap_objects = [_scale_wrap(w, S["ground"]) for w in out.ground_wrap_objects]
    total = sum(b.mass for b in out.bodies)
    if mass is not None and mass > 0 and total > 0:
        k = mass / total
        for b in out.bodies:
            b.mass *= k
            b.inertia = tuple(np.asarray(b.inertia) * k)
    for j in out.joints:
        sp = S[j.parent.body]
        j.parent = _frame(j.parent, sp)
        j.child = _frame(j.child, S[j.child.body])
        for k in range(3, 6):
            ax = j.axes[k]
            if _is_dof(ax.function) or (ax.coordinate is None and _is_zero(ax.function)):
                continue
            j.axes[k] = replace(ax, function=_multiply(ax.function, float(np.abs(ax.axis) @ sp)))
    out.markers = [replace(m, frame=_frame(m.frame, S[m.frame.body]),
                           location=tuple(np.asarray(m.location, float) * S[m.frame.body]))
                   for m in out.markers]
    for mus in out.muscles:
        mus.path = [_scale_point(p, S[p.frame.body]) for p in mus.path]
    out.couplers = [_scale_coupler(c, out, S) for c in out.couplers]
    return out


def _scale_coupler(c, spec: ModelSpec, S: dict[str, np.ndarray]):
    """``CoordinateCouplerConstraint::extendScale``: a translational dependent coordinate's
    ``scale_factor`` scales with its joint's parent body (uniform factors only)."""
    dep = next(k for k in spec.coordinates if k.name == c.dependent)
    if dep.motion_type != "translational":
        return c
    joint = next(j for j in spec.joints if j.name == dep.joint)
    s = S[joint.parent.body]
    if not (_numerically_equal(s[0], s[1]) and _numerically_equal(s[1], s[2])):
        raise ModelError(f"coupler {c.name!r} drives the translation {dep.name!r}, and body "
                         f"{joint.parent.body!r} has non-uniform scale factors {tuple(s)}; OpenSim "
                         f"cannot scale that either: scale {joint.parent.body!r} uniformly")
    return replace(c, scale_factor=c.scale_factor * float(s[0]))


def _is_zero(function) -> bool:
    from ..model.spec import Constant
    return isinstance(function, Constant) and function.value == 0.0


def _scale_point(p, s):
    p = replace(p, frame=_frame(p.frame, s), location=tuple(np.asarray(p.location, float) * s))
    if p.kind == "moving" and p.functions is not None:
        p = replace(p, functions=tuple(f if f is None else _multiply(f, float(s[i]))
                                       for i, f in enumerate(p.functions)))
    return p


def _scale_wrap(w, s):
    # |s * axis| for each of the object's axes (the columns of R, in the body)
    axes = np.linalg.norm(np.asarray(w.frame.R, float) * s[:, None], axis=0)
    return replace(w, frame=_frame(w.frame, s),
                   radius=w.radius * (float(np.mean(axes[:2])) if w.kind == "cylinder"
                                      else float(np.mean(s))),
                   length=w.length * float(axes[2]),
                   dimensions=tuple(np.asarray(w.dimensions, float) * axes))


def marker_spec(marker: MarkerRecord | MarkerSpec) -> MarkerSpec:
    """A marker as the model holds it: a :class:`~torchmsk.io.ik_setup.MarkerRecord` (as read from
    a MarkerSet file) on its body's frame; a :class:`~torchmsk.model.spec.MarkerSpec` unchanged.

    Raises:
        ModelError: anything else, naming its type.
    """
    if isinstance(marker, MarkerSpec):
        return marker
    if isinstance(marker, MarkerRecord):
        return MarkerSpec(marker.name, FrameRef.identity(marker.body), tuple(marker.location), marker.fixed)
    raise ModelError(f"a marker must be a MarkerRecord (read_marker_set) or a MarkerSpec, got "
                     f"{type(marker).__name__}: {marker!r}")


def replace_markers(spec: ModelSpec, markers, *, keep_others: bool = True) -> ModelSpec:
    """A copy of ``spec`` with ``markers`` (:class:`~torchmsk.io.ik_setup.MarkerRecord` from
    :func:`torchmsk.io.ik_setup.read_marker_set`, or :class:`~torchmsk.model.spec.MarkerSpec`, e.g.
    a placed marker set from ScaleTool's MarkerPlacer; see :func:`marker_spec`): same-named markers
    are replaced and new ones added, as OpenSim's ``Model::updateMarkerSet``; ``keep_others=False``
    drops the model's other markers."""
    out = copy.copy(spec)
    markers = [marker_spec(m) for m in markers]
    new = {m.name: m for m in markers}
    kept = [new.pop(m.name, m) for m in spec.markers] if keep_others else []
    if not keep_others:
        new = {m.name: m for m in markers}
    out.markers = kept + list(new.values())
    return out


def scale_model(model, factors: dict[str, tuple[float, float, float]], *, markers=None,
                preserve_mass_distribution: bool = False, mass: float | None = None):
    """The scaled :class:`torchmsk.Model` (see :func:`scale_spec`), with muscle optimal fibre and
    tendon slack lengths scaled by each path's default-pose length ratio (``Muscle::postScale``),
    and its markers replaced by ``markers`` if given."""
    from ..model.model import Model
    spec = scale_spec(model.spec, factors, preserve_mass_distribution=preserve_mass_distribution,
                      mass=mass)
    if markers is not None:
        spec = replace_markers(spec, markers)
    scaled = Model(spec).to(dtype=model.dtype, device=model.device)
    if spec.muscles:
        with torch.no_grad():
            before = model.muscle_lengths(model.default_pose()).cpu().numpy()
            after = scaled.muscle_lengths(scaled.default_pose()).cpu().numpy()
        for m, a, b in zip(spec.muscles, after, before):
            if m.type in _NOT_POST_SCALED:
                continue
            ratio = float(a / b) if b > 0 else 1.0
            for key in ("optimal_fiber_length", "tendon_slack_length"):
                if key in m.params:
                    m.params[key] = float(m.params[key]) * ratio
        scaled = Model(spec).to(dtype=model.dtype, device=model.device)
    return scaled


def frame_range(time: np.ndarray, start: float, end: float) -> tuple[int, int]:
    """First and last frame of ``start`` .. ``end`` as OpenSim's ``MarkerData::findFrameRange``:
    the last frame at or before ``start`` and the first at or after ``end`` (the data's ends
    where there are none)."""
    if start > end:
        raise MotionError(f"time range start {start} is after its end {end}")
    before = np.nonzero(time <= start)[0]
    i0 = int(before[-1]) if len(before) else 0
    after = np.nonzero(time[i0:] >= end)[0]
    i1 = i0 + int(after[0]) if len(after) else len(time) - 1
    return i0, i1


def measurement_scale_factors(model, data, measurements, *, time_range=None, where: str = "",
                              initial: dict | None = None) -> dict[str, tuple[float, float, float]]:
    """Per-body scale factors from a static trial (``ModelScaler::computeMeasurementScaleFactor``).

    For each measurement: the mean over its marker pairs of (the pair's distance in the trial,
    averaged over the frames of ``time_range``) / (the distance of the model's markers at the
    default pose); it replaces the factors of the named bodies along the named axes, measurement
    after measurement.

    Args:
        model: the generic :class:`torchmsk.Model` (its markers name the pairs).
        data: :class:`torchmsk.io.trc.MarkerData` of the static trial.
        measurements: :class:`torchmsk.io.ik_setup.Measurement` list (the applied ones).
        time_range: (start, end) s, frames picked as :func:`frame_range` (default: all frames).
        where: prefix for error messages (the setup file).
        initial: factors to start from (an earlier ``manualScale`` step); default all 1.
    Returns:
        ``{body: (sx, sy, sz)}``: ``initial`` with the named axes of the named bodies replaced.
    Raises:
        ConfigError for a measurement without marker pairs; ModelError naming the measurement
        and the markers the model lacks (bodies it lacks are skipped with a warning, as OpenSim); MotionError naming the markers the trial lacks
        or the frames where a pair's marker is missing (OpenSim would drop the whole measurement
        and leave those bodies unscaled).
    """
    prefix = f"{where}: " if where else ""
    i0, i1 = (0, data.n_frames - 1) if time_range is None else frame_range(data.time, *time_range)
    xyz, time = data.xyz[i0:i1 + 1], data.time[i0:i1 + 1]
    with torch.no_grad():
        x = model.markers(model.default_pose()).cpu().numpy()
    index = {n: i for i, n in enumerate(model.marker_names)}
    bodies = set(model.body_names)
    factors = {b: np.asarray(f, float).copy() for b, f in (initial or {}).items()}
    for meas in measurements:
        what = f"{prefix}Measurement {meas.name!r}"
        if not meas.pairs:
            raise ConfigError(f"{what} has no marker pairs; add a MarkerPair or set its <apply> "
                              f"to false")
        names = [n for pair in meas.pairs for n in pair]
        lacking = sorted({n for n in names if n not in index})
        if lacking:
            raise ModelError(f"{what}: model {model.spec.name!r} ({model.spec.file}) has no "
                             f"markers {lacking}; add them to the marker set or remove the pair")
        strangers = sorted(b for b in meas.bodies if b not in bodies)
        if strangers:   # OpenSim's own subject01 setup scales gait2392's absent patellae
            warnings.warn(f"{what} scales {strangers}, which are not bodies of model "
                          f"{model.spec.name!r}; they are skipped, as in OpenSim", stacklevel=2)
        absent = sorted({n for n in names if n not in data.names})
        if absent:
            raise MotionError(f"{what}: the static trial {data.file} has no markers {absent}")
        ratios = []
        for a, b in meas.pairs:
            ia, ib = data.index([a, b])
            d = np.linalg.norm(xyz[:, ia] - xyz[:, ib], axis=-1)
            if not np.isfinite(d).all():
                bad = time[~np.isfinite(d)]
                raise MotionError(f"{what}: marker {a} or {b} is missing (NaN) in {len(bad)} frames "
                                  f"of {data.file} between {time[0]:g} and {time[-1]:g} s (first at "
                                  f"{bad[0]:g} s); choose a <time_range> where both are seen")
            model_distance = float(np.linalg.norm(x[index[a]] - x[index[b]]))
            if model_distance <= 0:
                raise ModelError(f"{what}: markers {a} and {b} coincide on the model")
            ratios.append(float(d.mean()) / model_distance)
        k = float(np.mean(ratios))
        for body, axes in meas.bodies.items():
            if body not in bodies:
                continue
            s = factors.setdefault(body, np.ones(3))
            for c in axes:
                s["XYZ".index(c)] = k
    return {b: tuple(float(v) for v in s) for b, s in factors.items()}
