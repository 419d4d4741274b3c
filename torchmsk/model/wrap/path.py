"""``GeometryPath::applyWrapObjects`` / ``calcPathLength``: which segment of a path wraps over
which object, in which order, over up to eight passes."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ...errors import ModelError
from .common import (
    CYLINDER,
    ELLIPSOID,
    HYBRID,
    INSIDE_RADIUS,
    MANDATORY_WRAP,
    NO_WRAP,
    _PATH_LENGTH_TOL,
    _PATH_MAX_PASSES,
    SPHERE,
    WRAPPED,
    _broadcast_shapes,
    _norm,
    SegmentWrap,
)
from .cylinder import wrap_cylinder
from .ellipsoid import wrap_ellipsoid
from .objects import WrapObjectTable
from .sphere import wrap_sphere


@dataclass
class WrappedPath:
    """Musculotendon paths after wrapping.

    length: (..., M) path length (straight parts plus wrap arcs), OpenSim's
        ``GeometryPath::getLength``.
    wrapped: (..., M, W) bool, whether PathWrap slot w of muscle m wraps.
    r1, r2: (..., M, W, 3) the slot's tangent points in ground (zero where not wrapped).
    arc_length: (..., M, W) length over the wrap surface (0 where not wrapped).
    """

    length: Tensor
    wrapped: Tensor
    r1: Tensor
    r2: Tensor
    arc_length: Tensor


def _gather_nodes(x: Tensor, idx: Tensor) -> Tensor:
    """x (B, M, N, ...) gathered along N by idx (B, M, K)."""
    extra = x.shape[3:]
    index = idx.reshape(*idx.shape, *([1] * len(extra))).expand(*idx.shape, *extra)
    return torch.gather(x, 2, index)


class _Nodes:
    """The current path of every muscle as a padded, compacted list of nodes.

    pos: (B, M, N, 3) ground positions; arc: (B, M, N) wrap length carried by a second wrap
    point; meta: (B, M, N, 5) int64 [valid, base point index (-1 for wrap points), owning slot
    (-1 for path points), wrap object id (-1 for path points), is second wrap point].
    """

    VALID, BASE, SLOT, OBJ, SECOND = range(5)

    def __init__(self, pos: Tensor, arc: Tensor, meta: Tensor):
        self.pos, self.arc, self.meta = pos, arc, meta

    def field(self, k: int) -> Tensor:
        return self.meta[..., k]

    @property
    def valid(self) -> Tensor:
        return self.field(self.VALID) == 1

    def permute(self, idx: Tensor) -> "_Nodes":
        return _Nodes(_gather_nodes(self.pos, idx), _gather_nodes(self.arc, idx),
                      _gather_nodes(self.meta, idx))

    def compact(self) -> "_Nodes":
        """Move valid nodes to the front, keeping their order."""
        idx = torch.sort((~self.valid).to(torch.uint8), dim=-1, stable=True).indices
        return self.permute(idx)

    def remove_slot(self, slot: Tensor, where: Tensor) -> "_Nodes":
        """Drop the wrap points of PathWrap slot (B, M) where (B, M) is True."""
        drop = where[..., None] & (self.field(self.SLOT) == slot[..., None])
        meta = self.meta.clone()
        meta[..., self.VALID] = torch.where(drop, 0, meta[..., self.VALID])
        return _Nodes(self.pos, self.arc, meta).compact()

    def insert_pair(self, at: Tensor, where: Tensor, pos1: Tensor, pos2: Tensor, arc: Tensor,
                    slot: Tensor, obj: Tensor) -> "_Nodes":
        """Insert the wrap points (pos1, pos2) of slot before node index at (B, M)."""
        B, M, N = self.meta.shape[:3]
        j = torch.arange(N, device=at.device).expand(B, M, N)
        a = at[..., None]
        src = torch.where(j < a, j, torch.where(j == a, N, torch.where(j == a + 1, N + 1, j - 2)))
        src = torch.where(where[..., None], src, j)
        zero = torch.zeros_like(slot)
        one = torch.ones_like(slot)
        meta1 = torch.stack([one, -one, slot, obj, zero], -1)
        meta2 = torch.stack([one, -one, slot, obj, one], -1)
        cat = _Nodes(torch.cat([self.pos, pos1[:, :, None], pos2[:, :, None]], 2),
                     torch.cat([self.arc, torch.zeros_like(arc)[:, :, None], arc[:, :, None]], 2),
                     torch.cat([self.meta, meta1[:, :, None], meta2[:, :, None]], 2))
        return cat.permute(src)

    def segments(self) -> tuple[Tensor, Tensor]:
        """Per segment k (node k -> k+1): (both nodes valid, both on the same wrap object)."""
        valid = self.valid[..., :-1] & self.valid[..., 1:]
        obj = self.field(self.OBJ)
        same = (obj[..., :-1] >= 0) & (obj[..., :-1] == obj[..., 1:])
        return valid, same


class _GroundCache:
    """OpenSim's Position-stage cache of each wrap point's location in ground.

    ``Point::getLocationInGround`` computes a PathWrapPoint's ground location the first time it
    is asked for in a state and then keeps it, although ``applyWrapObjects`` moves the point on
    later passes (``setLocation``). Straight-segment lengths (``calcPathLength``,
    ``calcPathLengthChange``) read that cached value, wrapping (``wrapPathSegment``) reads the
    current one. OpenSim 4.6's lengths of paths with several PathWraps depend on this, so we keep
    the same cache: pos (B, M, 2 W + 1, 3) and known (B, M, 2 W + 1), two entries per slot and
    a spare one that absorbs path points.
    """

    def __init__(self, B: int, M: int, W: int, like: Tensor):
        self.pos = torch.zeros(B, M, 2 * W + 1, 3, dtype=like.dtype, device=like.device)
        self.known = torch.zeros(B, M, 2 * W + 1, dtype=torch.bool, device=like.device)

    def _key(self, nodes: _Nodes, mask: Tensor) -> Tensor:
        """(B, M, N) cache slot of each wrap node (2 slot + second), the spare slot elsewhere."""
        spare = self.known.shape[-1] - 1
        key = 2 * nodes.field(_Nodes.SLOT) + nodes.field(_Nodes.SECOND)
        return torch.where(mask & nodes.valid & (nodes.field(_Nodes.SLOT) >= 0), key, spare)

    def touch(self, nodes: _Nodes, asked: Tensor) -> None:
        """Record the current ground location of wrap nodes asked (B, M, N) for the first time."""
        key = self._key(nodes, asked)
        current = self.pos.scatter(2, key[..., None].expand(*key.shape, 3), nodes.pos)
        asked_slot = torch.zeros_like(self.known).scatter(2, key, True)
        asked_slot[..., -1] = False
        fresh = asked_slot & ~self.known
        self.pos = torch.where(fresh[..., None], current, self.pos)
        self.known = self.known | asked_slot

    def positions(self, nodes: _Nodes) -> Tensor:
        """Node positions as straight-segment lengths see them: cached ones for wrap points."""
        key = self._key(nodes, torch.ones_like(nodes.valid))
        known = torch.gather(self.known, 2, key)
        cached = torch.gather(self.pos, 2, key[..., None].expand(*key.shape, 3))
        return torch.where(known[..., None], cached, nodes.pos)

    def path_length(self, nodes: _Nodes) -> Tensor:
        """GeometryPath::calcPathLength: straight parts (cached ends) plus the wrap lengths."""
        self.touch(nodes, nodes.valid)
        pos = self.positions(nodes)
        valid, same = nodes.segments()
        d = pos[..., 1:, :] - pos[..., :-1, :]
        straight = _norm(torch.where(valid[..., None], d, torch.ones_like(d)))
        seg = torch.where(same, nodes.arc[..., 1:], straight)
        return torch.where(valid, seg, torch.zeros_like(seg)).sum(-1)


def _take(x: Tensor, idx: Tensor, dim: int) -> Tensor:
    return torch.take_along_dim(x, idx, dim=dim)


def _to_local(R: Tensor, v: Tensor) -> Tensor:
    """R^T v for R (..., 3, 3), v (..., 3)."""
    return (R * v[..., :, None]).sum(-2)


def _to_ground(R: Tensor, v: Tensor) -> Tensor:
    """R v for R (..., 3, 3), v (..., 3)."""
    return (R * v[..., None, :]).sum(-1)


def _wrap_segments(kind: int, p: Tensor, s: Tensor, obj: Tensor, objects: WrapObjectTable,
                   single: Tensor, method: Tensor) -> SegmentWrap:
    """Dispatch one wrap object kind over segments p, s (..., 3) in object frames."""
    o = obj.clamp(min=0)
    quad = objects.quadrant.to(p.device)[o]
    if kind == CYLINDER:
        return wrap_cylinder(p, s, objects.radius.to(p)[o], objects.length.to(p)[o], quad,
                             single_wrap=single)
    if kind == SPHERE:
        return wrap_sphere(p, s, objects.radius.to(p)[o], quad)
    return wrap_ellipsoid(p, s, objects.dimensions.to(p)[o], quad, method=method)


def wrapped_path(points: Tensor, active: Tensor, wrap_object: Tensor, wrap_range: Tensor,
                 objects: WrapObjectTable, object_R: Tensor, object_p: Tensor,
                 wrap_method: Tensor | None = None) -> WrappedPath:
    """OpenSim ``GeometryPath`` length with wrapping (``computePath`` / ``applyWrapObjects``).

    points: (..., M, P, 3) path points of M muscles in ground, PathPointSet order, padded to P.
    active: (..., M, P) bool; False for inactive conditional points and for padding.
    wrap_object: (M, W) int64 object index per PathWrap slot, -1 for unused (trailing) slots.
    wrap_range: (M, W, 2) int64 PathWrap ``range``, 1-based into the PathPointSet counting
        inactive points, -1 (or < 1) for the first / last point.
    objects: the model's WrapObjectTable.
    object_R, object_p: (..., n_objects, 3, 3) and (..., n_objects, 3) object frames in ground.
    wrap_method: (M, W) int64 PathWrap methods (HYBRID default).

    For each slot in order (swapping the first two when OpenSim does), the slot's old tangent
    points are removed, every segment of the current path inside its range is wrapped, and the
    first mandatory wrap, else the wrap adding the least length, is inserted into the path. Paths
    with two or more PathWraps repeat this up to 8 times until the length changes by less than
    0.5 mm, with OpenSim's cached wrap-point locations (see _GroundCache). Returns a WrappedPath.
    """
    device, dtype = points.device, points.dtype
    M, P = points.shape[-3], points.shape[-2]
    W = wrap_object.shape[-1]
    batch = _broadcast_shapes(points.shape[:-3], active.shape[:-2], object_R.shape[:-3],
                                   object_p.shape[:-2])
    wrap_object = wrap_object.to(device).long()
    wrap_range = wrap_range.to(device).long()
    method = (torch.full_like(wrap_object, HYBRID) if wrap_method is None
              else wrap_method.to(device).long().expand(wrap_object.shape))
    used = wrap_object >= 0
    if bool((used[:, 1:] & ~used[:, :-1]).any()):
        raise ModelError("wrapped_path: wrap_object rows must list a muscle's PathWraps first "
                         "and pad with -1 after them (a used slot follows an unused one).")
    if bool((wrap_object >= objects.n_objects).any()):
        raise ModelError(f"wrapped_path: wrap_object refers to object numbers up to "
                         f"{int(wrap_object.max())} but the table has {objects.n_objects}.")
    n_wraps = used.sum(-1)  # (M,)

    B = int(math.prod(batch))
    pts = points.expand(*batch, M, P, 3).reshape(B, M, P, 3)
    act = active.expand(*batch, M, P).reshape(B, M, P)
    oR = object_R.expand(*batch, *object_R.shape[-3:]).reshape(B, -1, 3, 3)
    op = object_p.expand(*batch, *object_p.shape[-2:]).reshape(B, -1, 3)

    # paths with one PathWrap take a single pass, paths with several up to eight: solve the two
    # groups (and the unwrapped paths) separately so that neither pays for the other
    length = torch.zeros(B, M, dtype=dtype, device=device)
    wrapped = torch.zeros(B, M, W, dtype=torch.bool, device=device)
    arc = torch.zeros(B, M, W, dtype=dtype, device=device)
    r1s = torch.zeros(B, M, W, 3, dtype=dtype, device=device)
    r2s = torch.zeros_like(r1s)
    for group in (n_wraps == 0, n_wraps == 1, n_wraps >= 2):
        if not bool(group.any()):
            continue
        mi = torch.nonzero(group).squeeze(-1)
        Wg = int(n_wraps[mi].max())
        g_len, g_wr, g_arc, g_r1, g_r2 = _apply_wraps(
            pts[:, mi], act[:, mi], wrap_object[mi, :Wg], wrap_range[mi, :Wg], method[mi, :Wg],
            objects, oR, op)
        length = length.index_copy(1, mi, g_len)
        pad = W - Wg
        wrapped = wrapped.index_copy(1, mi, torch.nn.functional.pad(g_wr, (0, pad)))
        arc = arc.index_copy(1, mi, torch.nn.functional.pad(g_arc, (0, pad)))
        r1s = r1s.index_copy(1, mi, torch.nn.functional.pad(g_r1, (0, 0, 0, pad)))
        r2s = r2s.index_copy(1, mi, torch.nn.functional.pad(g_r2, (0, 0, 0, pad)))
    return WrappedPath(length=length.reshape(*batch, M), wrapped=wrapped.reshape(*batch, M, W),
                       r1=r1s.reshape(*batch, M, W, 3), r2=r2s.reshape(*batch, M, W, 3),
                       arc_length=arc.reshape(*batch, M, W))


def _apply_wraps(pts: Tensor, act: Tensor, wrap_object: Tensor, wrap_range: Tensor,
                 method: Tensor, objects: WrapObjectTable, oR: Tensor, op: Tensor):
    """applyWrapObjects + calcPathLength for flat batch B and muscles M (see wrapped_path).

    Returns (length (B, M), wrapped (B, M, W), arc (B, M, W), r1, r2 (B, M, W, 3)).
    """
    B, M = pts.shape[:2]
    W = wrap_object.shape[-1]
    device, dtype = pts.device, pts.dtype
    n_wraps = (wrap_object >= 0).sum(-1)
    nodes = _nodes_from(pts, act, W)
    cache = _GroundCache(B, M, W, pts)
    wrapped = torch.zeros(B, M, W, dtype=torch.bool, device=device)
    arc = torch.zeros(B, M, W, dtype=dtype, device=device)
    r1s = torch.zeros(B, M, W, 3, dtype=dtype, device=device)
    r2s = torch.zeros(B, M, W, 3, dtype=dtype, device=device)
    frozen = torch.zeros(B, M, dtype=torch.bool, device=device)
    swapped = torch.zeros(B, M, dtype=torch.bool, device=device)
    last_length = torch.full((B, M), math.inf, dtype=dtype, device=device)
    single = (n_wraps == 1).expand(B, M)
    slots = torch.arange(W, device=device)
    n_passes = _PATH_MAX_PASSES if bool((n_wraps >= 2).any()) else 1

    for kk in range(n_passes if W else 0):
        results = []
        for i in range(W):
            has = (n_wraps > i).expand(B, M) & ~frozen
            slot = (torch.where(swapped, 1 - i, i) if (kk > 0 and i < 2)
                    else torch.full((B, M), i, dtype=torch.long, device=device))
            nodes = nodes.remove_slot(slot, has)
            this = has[..., None] & (slots == slot[..., None])
            wrapped = wrapped & ~this
            nodes, result, best, aborted = _wrap_one_slot(
                nodes, cache, act, slot, has, wrap_object, wrap_range, method, objects, oR, op,
                single)
            frozen = frozen | aborted
            results.append(result)
            if best is not None:
                hit, b_r1, b_r2, b_arc = best
                sel = this & hit[..., None]
                wrapped = wrapped | sel
                arc = torch.where(sel, b_arc[..., None], arc)
                r1s = torch.where(sel[..., None], b_r1[:, :, None], r1s)
                r2s = torch.where(sel[..., None], b_r2[:, :, None], r2s)
        length = cache.path_length(nodes)
        done = (length - last_length).abs() < _PATH_LENGTH_TOL
        last_length = torch.where(frozen | done, last_length, length)
        frozen = frozen | done | (n_wraps < 2).expand(B, M)
        if kk == 0 and W >= 2:
            # first object missed and the second had a point inside it: swap them and retry
            swap = ~frozen & (results[0] == NO_WRAP) & (results[1] == INSIDE_RADIUS)
            swapped = swapped | swap
            nodes = nodes.remove_slot(torch.zeros_like(swapped, dtype=torch.long), swap)
            wrapped = wrapped & ~(swap[..., None] & (slots == 0))
        if bool(frozen.all()):
            break

    length = cache.path_length(nodes)
    r1s = torch.where(wrapped[..., None], r1s, torch.zeros_like(r1s))
    r2s = torch.where(wrapped[..., None], r2s, torch.zeros_like(r2s))
    arc = torch.where(wrapped, arc, torch.zeros_like(arc))
    return length, wrapped, arc, r1s, r2s


def _nodes_from(points: Tensor, active: Tensor, W: int) -> _Nodes:
    """The active path points (B, M, P, 3) in order, padded to P + 2 W nodes."""
    B, M, P = points.shape[:3]
    N = P + 2 * W
    idx = torch.sort((~active).to(torch.uint8), dim=-1, stable=True).indices
    pos = torch.gather(points, -2, idx[..., None].expand(*idx.shape, 3))
    valid = torch.gather(active, -1, idx)
    base = torch.where(valid, idx, -1)
    pad = N - P
    pos = torch.cat([pos, torch.zeros(B, M, pad, 3, dtype=points.dtype, device=points.device)], -2)
    valid = torch.cat([valid, torch.zeros(B, M, pad, dtype=torch.bool, device=points.device)], -1)
    base = torch.cat([base, torch.full((B, M, pad), -1, dtype=torch.long,
                                       device=points.device)], -1)
    minus = torch.full_like(base, -1)
    meta = torch.stack([valid.long(), base, minus, minus, torch.zeros_like(base)], -1)
    arc = torch.zeros(B, M, N, dtype=points.dtype, device=points.device)
    return _Nodes(pos, arc, meta)


def _wrap_one_slot(nodes: _Nodes, cache: _GroundCache, act: Tensor, slot: Tensor, has: Tensor,
                   wrap_object: Tensor, wrap_range: Tensor, method: Tensor,
                   objects: WrapObjectTable, oR: Tensor, op: Tensor, single: Tensor):
    """One PathWrap of applyWrapObjects's inner loop, for every muscle at once.

    Returns (nodes, result, best, aborted): the path with the slot's new wrap points, OpenSim's
    ``result[i]`` (status of the last segment tried), ``(hit, r1, r2, arc)`` of the chosen wrap
    (None if no segment was tried) and where the range held no active point.
    """
    B, M, N = nodes.meta.shape[:3]
    P = act.shape[-1]
    device = act.device
    obj = torch.gather(wrap_object.expand(B, M, -1), -1, slot[..., None]).squeeze(-1)
    obj_c = obj.clamp(min=0)
    rng = torch.gather(wrap_range.expand(B, M, -1, 2), 2,
                       slot[..., None, None].expand(B, M, 1, 2)).squeeze(2)
    meth = torch.gather(method.expand(B, M, -1), -1, slot[..., None]).squeeze(-1)
    proc = has & (obj >= 0) & objects.active.to(device)[obj_c]

    # the range's first and last active path points, and their places in the current path
    start_pt = torch.where(rng[..., 0] < 1, 0, rng[..., 0] - 1).clamp(max=P - 1)
    end_pt = torch.where(rng[..., 1] < 1, P - 1, rng[..., 1] - 1).clamp(max=P - 1)
    j = torch.arange(P, device=device)
    in_rng = act & (j >= start_pt[..., None]) & (j <= end_pt[..., None])
    any_active = in_rng.any(-1)
    jfwd = torch.where(in_rng, j, P).amin(-1)
    jrev = torch.where(in_rng, j, -1).amax(-1)
    aborted = proc & ~any_active
    proc = proc & any_active
    base = nodes.field(_Nodes.BASE)
    k = torch.arange(N, device=device)
    start = torch.where(nodes.valid & (base == jfwd[..., None]), k, N).amin(-1)
    end = torch.where(nodes.valid & (base == jrev[..., None]), k, -1).amax(-1)

    seg_valid, same = nodes.segments()
    kseg = k[:-1]
    seg_ok = (proc[..., None] & seg_valid & ~same & (kseg >= start[..., None])
              & (kseg < end[..., None]))
    if not bool(seg_ok.any()):
        return nodes, torch.zeros(B, M, dtype=torch.long, device=device), None, aborted

    # wrap the segments that need it, flattened, in their object's frame
    R = _take(oR, obj_c[..., None, None], 1)  # (B, M, 3, 3)
    o = _take(op, obj_c[..., None], 1)  # (B, M, 3)
    S = N - 1
    status = torch.zeros(B * M * S, dtype=torch.long, device=device)
    w_r1 = torch.zeros(B * M * S, 3, dtype=nodes.pos.dtype, device=device)
    w_r2 = torch.zeros_like(w_r1)
    w_arc = torch.zeros(B * M * S, dtype=nodes.pos.dtype, device=device)
    kind_now = objects.kind.to(device)[obj_c]
    for kind in (CYLINDER, SPHERE, ELLIPSOID):
        need = (seg_ok & (kind_now == kind)[..., None]).reshape(-1)
        if not bool(need.any()):
            continue
        idx = torch.nonzero(need).squeeze(-1)
        bm = idx // S  # flat (b, m)
        k = idx % S
        Rk = R.reshape(-1, 3, 3)[bm]
        ok = o.reshape(-1, 3)[bm]
        pos = nodes.pos.reshape(B * M, N, 3)
        pa = _to_local(Rk, pos[bm, k] - ok)
        pb = _to_local(Rk, pos[bm, k + 1] - ok)
        res = _wrap_segments(kind, pa, pb, obj.reshape(-1)[bm], objects, single.reshape(-1)[bm],
                             meth.reshape(-1)[bm])
        status = status.index_copy(0, idx, res.status)
        w_r1 = w_r1.index_copy(0, idx, _to_ground(Rk, res.r1) + ok)
        w_r2 = w_r2.index_copy(0, idx, _to_ground(Rk, res.r2) + ok)
        w_arc = w_arc.index_copy(0, idx, res.arc_length)
    status = status.reshape(B, M, S)
    g_r1 = w_r1.reshape(B, M, S, 3)
    g_r2 = w_r2.reshape(B, M, S, 3)
    w_arc = w_arc.reshape(B, M, S)

    # choose: the first mandatory wrap, else the wrap that lengthens the path least
    status = torch.where(seg_ok, status, -1)
    mand = status == MANDATORY_WRAP
    any_mand = mand.any(-1)
    first_mand = torch.argmax(mand.to(torch.uint8), -1)
    # wrapped segments OpenSim reaches before breaking at the first mandatory one
    opt = (status == WRAPPED) & (~any_mand[..., None] | (kseg < first_mand[..., None]))
    asked = torch.zeros_like(nodes.valid)
    asked[..., :-1] |= opt
    asked[..., 1:] |= opt
    cache.touch(nodes, asked)
    seen = cache.positions(nodes)
    qa, qb = seen[..., :-1, :], seen[..., 1:, :]
    change = _norm(qa - g_r1) + w_arc + _norm(g_r2 - qb) - _norm(qa - qb)
    best_opt = torch.argmin(torch.where(opt, change, torch.full_like(change, math.inf)), -1)
    best_k = torch.where(any_mand, first_mand, best_opt)
    hit = any_mand | opt.any(-1)
    last_k = torch.where(seg_ok, kseg, -1).amax(-1)
    last_status = torch.gather(status, -1, last_k.clamp(min=0)[..., None]).squeeze(-1)
    result = torch.where(any_mand, MANDATORY_WRAP, torch.where(last_k >= 0, last_status, NO_WRAP))
    result = torch.where(proc, result, NO_WRAP)

    bk = best_k[..., None]
    b_r1 = torch.gather(g_r1, 2, bk[..., None].expand(B, M, 1, 3)).squeeze(2)
    b_r2 = torch.gather(g_r2, 2, bk[..., None].expand(B, M, 1, 3)).squeeze(2)
    b_arc = torch.gather(w_arc, 2, bk).squeeze(2)
    nodes = nodes.insert_pair(best_k + 1, hit, b_r1, b_r2, b_arc, slot, obj)
    return nodes, result, (hit, b_r1, b_r2, b_arc), aborted
