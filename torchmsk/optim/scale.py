"""Scaling a generic model to a subject (OpenSim's ScaleTool idea: ``ModelScaler`` + ``Model::scale``).

Scale factors are three numbers per body (x, y, z of the body frame). Applying them
(:func:`scale_spec`) does what ``Model::scale`` does to the parts torchmsk uses:

- joint frames: the parent / child offset-frame translations scale with their body's factors
  (``PhysicalOffsetFrame::extendScale``); joint translation functions that are not a plain
  coordinate (``LinearFunction`` 1, 0) are wrapped in a ``MultiplierFunction`` by
  ``|axis| . s_parent`` (``SpatialTransform::scale``);
- markers, mesh frames and scales, muscle path points (moving points' functions per axis) scale
  with their body;
- mass centres scale; masses scale by ``|sx sy sz|`` unless the mass distribution is preserved,
  then all masses are set to the subject's total (``Model::scale``); inertias follow
  ``Body::scaleInertialProperties`` (exactly s^2 for uniform factors, OpenSim's cylinder model
  otherwise);
- wrap objects: frame translations scale; radii / lengths / semi-axes scale by the factors
  across / along them (an approximation of ``WrapCylinder::scale`` etc.).

:func:`scale_model` builds the scaled :class:`Model` and, as ``Muscle::postScale``, scales each
muscle's optimal fibre length and tendon slack length by the ratio of its path length at the
default pose after / before.

:func:`measurement_scale_factors` computes factors from a static trial: for each ScaleTool
``Measurement`` the mean over its marker pairs of (experimental distance, averaged over the
frames) / (model distance at the default pose), applied to the named bodies and axes.
"""
from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import torch

from ..errors import ModelError
from ..model.spec import FrameRef, Linear, ModelSpec, Multiplier

__all__ = ["scale_spec", "scale_model", "replace_markers", "measurement_scale_factors",
           "scale_inertia"]


def _frame(f: FrameRef, s: np.ndarray) -> FrameRef:
    return FrameRef(f.body, f.R, np.asarray(f.p, float) * s)


def _is_dof(function) -> bool:
    return isinstance(function, Linear) and function.slope == 1.0 and function.intercept == 0.0


def _multiply(function, k: float):
    if isinstance(function, Multiplier):
        return Multiplier(function.function, function.scale * k)
    return Multiplier(function, k)


def scale_inertia(inertia, mass_before: float, mass_after: float, s: np.ndarray,
                  scale_mass: bool) -> tuple[float, ...]:
    """OpenSim's ``Body::scaleInertialProperties`` on ``(xx, yy, zz, xy, xz, yz)``."""
    xx, yy, zz, xy, xz, yz = inertia
    I = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]], float)
    k = abs(s[0] * s[1] * s[2])
    if mass_after <= np.finfo(float).eps:
        I = I * 0.0
    elif np.isclose(abs(s[0]), abs(s[1])) and np.isclose(abs(s[1]), abs(s[2])):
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
        mass: the subject's total mass (kg), used with ``preserve_mass_distribution``.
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
    if preserve_mass_distribution and mass is not None and mass > 0:
        total = sum(b.mass for b in out.bodies)
        for b in out.bodies:
            k = mass / total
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
    return out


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
    axes = np.abs(np.asarray(w.frame.R, float)).T @ s          # the factor along each object axis
    return replace(w, frame=_frame(w.frame, s),
                   radius=w.radius * (float(np.mean(axes[:2])) if w.kind == "cylinder"
                                      else float(np.mean(axes))),
                   length=w.length * float(axes[2]),
                   dimensions=tuple(np.asarray(w.dimensions, float) * axes))


def replace_markers(spec: ModelSpec, markers, *, keep_others: bool = True) -> ModelSpec:
    """A copy of ``spec`` with ``markers`` (e.g. a placed marker set from ScaleTool's MarkerPlacer,
    :func:`torchmsk.io.ik_setup.read_marker_set`): same-named markers are replaced and new ones
    added, as OpenSim's ``Model::updateMarkerSet``; ``keep_others=False`` drops the model's other
    markers."""
    out = copy.copy(spec)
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
            ratio = float(a / b) if b > 0 else 1.0
            for key in ("optimal_fiber_length", "tendon_slack_length"):
                if key in m.params:
                    m.params[key] = float(m.params[key]) * ratio
        scaled = Model(spec).to(dtype=model.dtype, device=model.device)
    return scaled


def measurement_scale_factors(model, data, measurements, *, time_range=None
                              ) -> dict[str, tuple[float, float, float]]:
    """Per-body scale factors from a static trial (ScaleTool's measurement-based scaling).

    Args:
        model: the generic :class:`torchmsk.Model` (its markers name the pairs).
        data: :class:`torchmsk.io.trc.MarkerData` of the static trial.
        measurements: :class:`torchmsk.io.ik_setup.Measurement` list.
        time_range: (start, end) s to average over (default: all frames).
    Returns:
        ``{body: (sx, sy, sz)}``; axes a measurement does not name stay 1.
    Raises:
        ModelError / MotionError naming markers missing from the model or the data.
    """
    if time_range is not None:
        data = data.window(*time_range)
    with torch.no_grad():
        x = model.markers(model.default_pose()).cpu().numpy()
    index = {n: i for i, n in enumerate(model.marker_names)}
    factors: dict[str, np.ndarray] = {}
    for meas in measurements:
        ratios = []
        for a, b in meas.pairs:
            missing = [n for n in (a, b) if n not in index]
            if missing:
                raise ModelError(f"measurement {meas.name!r}: model {model.spec.name!r} has no "
                                 f"markers {missing}")
            ia, ib = data.index([a, b])
            exp = np.nanmean(np.linalg.norm(data.xyz[:, ia] - data.xyz[:, ib], axis=-1))
            mod = np.linalg.norm(x[index[a]] - x[index[b]])
            if mod <= 0 or not np.isfinite(exp):
                raise ModelError(f"measurement {meas.name!r}: markers {a}, {b} coincide on the "
                                 f"model or are never both seen in the trial")
            ratios.append(exp / mod)
        if not ratios:
            continue
        k = float(np.mean(ratios))
        for body, axes in meas.bodies.items():
            s = factors.setdefault(body, np.ones(3))
            for c in axes:
                s["XYZ".index(c)] = k
    return {b: tuple(float(v) for v in s) for b, s in factors.items()}
