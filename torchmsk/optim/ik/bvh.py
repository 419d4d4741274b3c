"""BVH motions through IK: virtual markers at joint centres, scaling to a BVH skeleton, and the
model-to-BVH exporter used for round trips."""
from __future__ import annotations

import math

import numpy as np
import torch

from ...errors import ConfigError, ModelError, MotionError
from .core import CoordinateTargets, IKResult
from .solver import solve_ik
from .tasks import coordinate_targets


# ---- BVH: virtual markers at joint centres --------------------------------------------------------------
def bvh_targets(model, bvh, bvh_map) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                               torch.Tensor, list[str], float]:
    """Virtual-marker targets of a BVH motion for :func:`solve_ik`.

    The mapped BVH points (:class:`torchmsk.io.bvh.BVHMap`) are computed by BVH forward
    kinematics, converted to metres — ``bvh_map.units`` or, with ``"auto"``, the unit that makes
    the map's ``segments`` closest to the model's lengths between the mapped points at the default
    pose (:func:`torchmsk.io.bvh.bvh_unit_scale`) — and turned Y up.

    Returns:
        targets ``(T, M, 3)``, body ``(M,)``, local ``(M, 3)``, weights ``(M,)``, the point names,
        and the metres per BVH unit used.
    Raises:
        ModelError naming mapped bodies the model lacks; MotionError for joints the BVH lacks or
        units that fit no candidate.
    """
    from ...io.bvh import bvh_global, bvh_points, bvh_unit_scale
    from ...io.trc import to_y_up
    lacking = sorted({e.body for e in bvh_map.entries if e.body not in model.body_index})
    if lacking:
        raise ModelError(f"{bvh_map.file}: bodies {lacking} are not in model {model.spec.name!r} "
                         f"(bodies: {model.body_names}); use the map written for this model")
    dtype, device = model.dtype, model.device
    body = torch.tensor([model.body_index[e.body] for e in bvh_map.entries], dtype=torch.long,
                        device=device)
    local = torch.tensor([e.location for e in bvh_map.entries], dtype=dtype, device=device)
    if bvh_map.units == "auto":
        if not bvh_map.segments:
            raise ConfigError(f"{bvh_map.file}: units: auto needs 'segments' to compare")
        where = {e.joint: k for k, e in enumerate(bvh_map.entries)}
        missing = [j for s in bvh_map.segments for j in s if j not in where]
        if missing:
            raise ConfigError(f"{bvh_map.file}: segments name {missing}, which have no marker entry")
        with torch.no_grad():
            kin = model.kinematics(model.default_pose())
            x = model.points_in_ground(kin.R, kin.p, body, local).cpu().numpy()
        lengths = [float(np.linalg.norm(x[where[a]] - x[where[b]])) for a, b in bvh_map.segments]
        _, scale = bvh_unit_scale(bvh, bvh_map.segments, lengths)
    else:
        scale = float(bvh_map.units)
    R, p = bvh_global(bvh)
    pts = bvh_points(bvh, [(e.joint, e.offset) for e in bvh_map.entries], R, p) * scale
    pts = to_y_up(pts, bvh_map.up)
    weights = torch.tensor([e.weight for e in bvh_map.entries], dtype=dtype, device=device)
    return (torch.as_tensor(pts, dtype=dtype, device=device), body, local, weights,
            [e.joint for e in bvh_map.entries], scale)


def bvh_scale_factors(model, bvh, bvh_map) -> tuple[dict[str, tuple[float, float, float]], float]:
    """Scale factors that give ``model`` the BVH skeleton's segment lengths (the map's ``scale``).

    For each ``body: [joint_a, joint_b]`` of ``bvh_map.scale``: the BVH distance between the two
    joints' mapped points (metres, the median over frames) over the model's distance between
    their model points at the default pose, applied uniformly to the body (x, y, z). The idea
    of OpenSim's ScaleTool measurements, with BVH joint centres for the marker pairs.

    Returns:
        (``{body: (s, s, s)}``, metres per BVH unit).
    Raises:
        ModelError for a body the model lacks; MotionError where a distance is zero or unseen.
    """
    if not bvh_map.scale:
        raise ConfigError(f"{bvh_map.file}: the map has no 'scale:' section (body: [joint, joint])")
    lacking = sorted(b for b in bvh_map.scale if b not in model.body_index)
    if lacking:
        raise ModelError(f"{bvh_map.file}: scale names bodies {lacking} that model "
                         f"{model.spec.name!r} lacks")
    targets, body, local, _, names, unit = bvh_targets(model, bvh, bvh_map)
    first = {}
    for k, (n, e) in enumerate(zip(names, bvh_map.entries)):   # the joint centre itself if mapped
        if n not in first or (e.offset is None and bvh_map.entries[first[n]].offset is not None):
            first[n] = k
    with torch.no_grad():
        kin = model.kinematics(model.default_pose())
        x0 = model.points_in_ground(kin.R, kin.p, body, local)
    factors = {}
    for b, (ja, jb) in bvh_map.scale.items():
        a, c = first[ja], first[jb]
        d_bvh = (targets[:, a] - targets[:, c]).norm(dim=-1)
        d_bvh = float(d_bvh[torch.isfinite(d_bvh)].median()) if bool(torch.isfinite(d_bvh).any()) else math.nan
        d_model = float((x0[a] - x0[c]).norm())
        if not (d_bvh > 0 and d_model > 0):
            raise MotionError(f"{bvh_map.file}: scale.{b}: the distance {ja}-{jb} is {d_bvh:.4g} m in "
                              f"the BVH and {d_model:.4g} m on the model; both must be positive")
        f = d_bvh / d_model
        factors[b] = (f, f, f)
    return factors, unit


def scale_to_bvh(model, bvh, bvh_map):
    """``model`` scaled to the BVH skeleton (:func:`bvh_scale_factors`,
    :func:`torchmsk.optim.scale.scale_model`: muscle fibre and tendon slack lengths follow), and
    the map for it (model points scaled with their bodies, units fixed).

    Returns:
        (scaled model, scaled :class:`~torchmsk.io.bvh.BVHMap`, ``{body: (s, s, s)}``).
    """
    from ..scale import scale_model
    factors, unit = bvh_scale_factors(model, bvh, bvh_map)
    return scale_model(model, factors), bvh_map.scaled(factors, unit), factors


def bvh_coordinate_targets(model, bvh_map) -> CoordinateTargets | None:
    """The map's ``coordinates:`` section as IK coordinate tasks (values in degrees for
    rotational coordinates, metres otherwise; weights per rad² or m²), through
    :func:`coordinate_targets` (unknown names are an error, locked coordinates dropped)."""
    from ...io.ik_setup import CoordinateTask
    kinds = {c.name: c.motion_type for c in model.spec.coordinates}
    tasks = [CoordinateTask(n, w, "manual_value", math.radians(v) if kinds.get(n) == "rotational" else v)
             for n, (v, w) in bvh_map.coordinates.items()]
    t = coordinate_targets(model, tasks, np.zeros(1))        # constant values: one row, kept (K,)
    return None if t is None else CoordinateTargets(t.index, t.value[0], t.weight)


def run_bvh_ik(model, bvh, bvh_map, **options) -> IKResult:
    """IK of a BVH motion through a virtual-marker map (:func:`bvh_targets`), with the map's
    coordinate tasks (:func:`bvh_coordinate_targets`) unless ``coordinates`` is given;
    ``options`` go to :func:`solve_ik` (``bounds="all"`` by default: a BVH skeleton has no joint
    limits of its own, so the model's ranges keep the fit anatomical)."""
    targets, body, local, weights, names, _ = bvh_targets(model, bvh, bvh_map)
    options.setdefault("bounds", "all")
    if "coordinates" not in options:
        options["coordinates"] = bvh_coordinate_targets(model, bvh_map)
    result = solve_ik(model, targets, body, local, weights, marker_names=names, time=bvh.time,
                      **options)
    result.marker_names = names
    return result


def model_to_bvh(model, q: torch.Tensor, frame_time: float, *, order: str = "ZXY",
                 unit: float = 0.01, axis_points: float = 0.5):
    """A BVH of a model motion ``q (T, n_q)``, and the map that brings it back onto the model.

    Every body is a BVH joint (named as the body) whose frame is the body frame: its offset is the
    body origin in the parent body at the default pose, its channels the Euler angles (``order``)
    of its orientation relative to the parent; the root also carries its position. Lengths are
    written in BVH units of ``unit`` metres (0.01: cm). Joints whose translations move with a
    coordinate (gait2392's knee) are represented at their default-pose offset, as BVH cannot
    do otherwise.

    The returned :class:`torchmsk.io.bvh.BVHMap` ties each BVH joint centre to its body origin
    (weight 0.1: the default-pose offsets are off where joint translations move) and three points
    ``axis_points`` m along the body axes to the same points on the model (weight 1, so that every
    body's orientation is observed); units auto (segments: each body to its parent).

    Returns:
        (BVH, BVHMap)
    """
    from ...io.bvh import BVHMap, BVHMapEntry, bvh_from_global
    names = model.body_names[1:]
    parent_of = {model.spec.joints[j].child.body: model.spec.joints[j].parent.body
                 for j in range(len(model.spec.joints))}
    order_bodies, seen = [], {"ground"}
    while len(order_bodies) < len(names):         # parents before children
        for b in names:
            if b not in seen and parent_of[b] in seen:
                order_bodies.append(b)
                seen.add(b)
    idx = [model.body_index[b] for b in order_bodies]
    parents = [-1 if parent_of[b] == "ground" else order_bodies.index(parent_of[b])
               for b in order_bodies]
    if sum(p < 0 for p in parents) != 1:
        raise ModelError(f"model {model.spec.name!r}: a BVH needs exactly one body on ground")
    with torch.no_grad():
        R0, p0 = model.body_poses(model.default_pose())
        R, p = model.body_poses(q)
    R0, p0 = R0.cpu().numpy(), p0.cpu().numpy()
    R, p = R.cpu().numpy(), p.cpu().numpy()
    offsets = np.zeros((len(idx), 3))
    for k, (b, par) in enumerate(zip(idx, parents)):
        if par >= 0:
            pb = idx[par]
            offsets[k] = R0[pb].T @ (p0[b] - p0[pb]) / unit
    root = parents.index(-1)
    bvh = bvh_from_global(order_bodies, parents, offsets, R[:, idx], p[:, idx[root]] / unit,
                          frame_time, order=order)
    entries = []
    for b in order_bodies:
        entries.append(BVHMapEntry(b, b, (0.0, 0.0, 0.0), 0.1))
        for a in range(3):
            loc = [0.0, 0.0, 0.0]
            loc[a] = axis_points
            entries.append(BVHMapEntry(b, b, tuple(loc), 1.0, tuple(v / unit for v in loc)))
    segments = [(b, order_bodies[par]) for b, par in zip(order_bodies, parents)
                if par >= 0 and np.linalg.norm(offsets[order_bodies.index(b)]) * unit > 0.05]
    return bvh, BVHMap(entries, "auto", "y", segments, skeleton=f"{model.spec.name} bodies",
                       root=order_bodies[root], model=model.spec.name)

