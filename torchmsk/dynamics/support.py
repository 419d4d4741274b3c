"""The support polygon in the ground plane's coordinates (paper §6.1): the point of a foot set's
convex hull nearest to the ZMP, and the split of a ground wrench between two feet that a floor can
give (:func:`split_support`).

Everything is planar: points are ``(..., 2)`` in the plane's (u, v) coordinates (see
:meth:`torchmsk.dynamics.contact.GroundPlane.to_plane`), batched over leading dims and
differentiable (the hull's combinatorics are piecewise constant).
"""
from __future__ import annotations

import functools
import math

import torch

from ..shapes import broadcast_shapes


def closest_point_in_hull(p: torch.Tensor, pts: torch.Tensor, mask: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Closest point of the convex hull of the active 2-D points to ``p``.

    Args:
        p: ``(..., 2)``; pts: ``(..., K, 2)``; mask: ``(..., K)`` bool (at least one True where
            the result is used).
    Returns:
        (closest ``(..., 2)``, inside ``(...,)`` bool: p in the closed hull, which has an area).
        Inside, the closest point is p itself. Outside, it lies on a hull edge, hence on the
        nearest of all segments between active points (every segment lies inside the hull), so
        the search over all pairs is exact; it runs on the outside points only.
    """
    inside = _inside_hull(p.detach(), pts.detach(), mask)
    out = (~inside).flatten().nonzero().squeeze(-1)
    lead = p.shape[:-1]
    if out.numel() == 0:
        return p, inside
    K = pts.shape[-2]
    i, j = torch.triu_indices(K, K, device=pts.device)                 # segments i ≤ j
    pts_o = pts.expand(lead + pts.shape[-2:]).reshape(-1, K, 2).index_select(0, out)
    mask_o = mask.expand(lead + (K,)).reshape(-1, K).index_select(0, out)
    p_o = p.reshape(-1, 2).index_select(0, out)
    a, ab = pts_o[:, i], pts_o[:, j] - pts_o[:, i]                       # (n, S, 2)
    L2 = (ab * ab).sum(-1)
    t = (((p_o[:, None] - a) * ab).sum(-1) / torch.where(L2 > 0, L2, torch.ones_like(L2))).clamp(0.0, 1.0)
    c = a + t[..., None] * ab
    d2 = ((p_o[:, None] - c) ** 2).sum(-1)
    d2 = torch.where(mask_o[:, i] & mask_o[:, j], d2, torch.full_like(d2, torch.inf))
    best = d2.argmin(-1)
    closest = torch.gather(c, 1, best[:, None, None].expand(-1, 1, 2))[:, 0]
    return p.reshape(-1, 2).index_copy(0, out, closest).reshape(p.shape), inside


def _inside_hull(p: torch.Tensor, pts: torch.Tensor, mask: torch.Tensor, tol: float = 1e-6) -> torch.Tensor:
    """``(...,)`` bool: p in the closed convex hull of the active points, which has an area.

    p is outside exactly when some line through it has every point strictly on one side, i.e.
    when the directions from p to the points leave an angular gap above π; p on a point counts
    as inside. O(K log K) per frame (a sort of K angles); ``tol`` in radians.
    """
    v = pts - p[..., None, :]
    ang = torch.atan2(v[..., 1], v[..., 0])
    ang = torch.where(mask, ang, torch.full_like(ang, torch.inf)).sort(-1).values
    n = mask.sum(-1)
    last = ang.gather(-1, (n - 1).clamp(min=0)[..., None])[..., 0]
    gaps = torch.diff(ang, dim=-1)
    gaps = torch.where(torch.arange(1, ang.shape[-1], device=ang.device) < n[..., None], gaps, 0.0)
    widest = torch.maximum(gaps.amax(-1), ang[..., 0] + 2 * math.pi - last)
    on_point = ((v * v).sum(-1) <= 1e-24) & mask
    # an area: two active points not parallel as seen from a third (the first active one)
    first = mask.to(torch.uint8).argmax(-1)
    d = pts - pts.gather(-2, first[..., None, None].expand(first.shape + (1, 2)))
    cr = d[..., :, None, 0] * d[..., None, :, 1] - d[..., :, None, 1] * d[..., None, :, 0]
    scale = (d * d).sum(-1).amax(-1)
    pair = mask[..., :, None] & mask[..., None, :]
    has_area = (torch.where(pair, cr.abs(), 0.0).flatten(-2).amax(-1) > 1e-9 * scale) & (n >= 3)
    return has_area & ((widest <= math.pi + tol) | on_point.any(-1))


def _same_foot_pairs(foot: torch.Tensor, diagonal: bool) -> tuple[torch.Tensor, ...]:
    """Index pairs ``(i, j)`` of contact points on the same foot, i < j (i ≤ j with ``diagonal``;
    then also ``s0, s1``: the positions of the right and of the left foot's proper segments in
    that list)."""
    return _pairs(tuple(foot.tolist()), diagonal, foot.device)


@functools.lru_cache(maxsize=64)
def _pairs(foot: tuple[int, ...], diagonal: bool, device: torch.device) -> tuple[torch.Tensor, ...]:
    """:func:`_same_foot_pairs` of a foot layout, built once (on the host, then moved)."""
    K = len(foot)
    pairs = [(i, j) for i in range(K) for j in range(i if diagonal else i + 1, K) if foot[i] == foot[j]]
    ij = torch.tensor(pairs, dtype=torch.long).reshape(-1, 2).T
    if not diagonal:
        return ij[0].to(device), ij[1].to(device)
    s0, s1 = ([n for n, (i, j) in enumerate(pairs) if foot[i] == f and i != j] for f in (0, 1))
    return tuple(torch.as_tensor(x, dtype=torch.long).to(device) for x in (ij[0], ij[1], s0, s1))


def _support_normals(uv: torch.Tensor, contact: torch.Tensor, foot: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit directions ``(..., N, 2)`` (and which are defined, ``(..., N)`` bool) whose support
    half-planes {x: ν·x ≤ h(ν)} cut out each foot's polygon and every Minkowski sum w₀P₀ ⊕ w₁P₁
    exactly: for each pair of a foot's active points the segment's direction and normal, both
    signs (every edge normal of a polygon, and the end caps of a segment), and the plane's axes
    (for a foot touching at a single point)."""
    i, j = _same_foot_pairs(foot, diagonal=False)
    d = uv[..., j, :] - uv[..., i, :]
    length = d.norm(dim=-1, keepdim=True)
    ok = contact[..., i] & contact[..., j] & (length[..., 0] > 0)
    u = d / torch.where(length > 0, length, torch.ones_like(length))
    perp = torch.stack([-u[..., 1], u[..., 0]], -1)
    axes = torch.eye(2, dtype=uv.dtype, device=uv.device)
    axes = torch.cat([axes, -axes]).expand(uv.shape[:-2] + (4, 2))
    normals = torch.cat([u, -u, perp, -perp, axes], -2)
    valid = torch.cat([ok, ok, ok, ok, torch.ones_like(ok[..., :1]).expand(ok.shape[:-1] + (4,))], -1)
    return normals, valid


def _support(normals: torch.Tensor, uv: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """Support functions h(ν) = max over each set's active points of ν·x: ``normals (..., N, 2)``,
    the sets' points ``uv (..., F, K, 2)`` (``(..., 1, K, 2)``: the same points for all) and
    ``masks (..., F, K)`` → ``(..., F, N)`` (−inf without an active point).

    The max is taken without a graph; its gradient, where one is wanted, flows through ν·x̄ with
    x̄ the mean of the points attaining it (so ties share it, as ``amax``'s do), a
    (..., F, N, 2) graph instead of (..., F, N, K)."""
    graph = torch.is_grad_enabled() and (normals.requires_grad or uv.requires_grad)
    with torch.no_grad():
        dots = torch.where(masks[..., :, None, :], normals[..., None, :, :] @ uv.transpose(-1, -2), -torch.inf)
        h = dots.amax(-1)                                                    # (..., F, N)
        if not graph:
            return h
        tie = ((dots == h[..., None]) & masks[..., :, None, :]).to(uv.dtype)
    # the tied points' sum and count in one product: [x, 1] summed over the ties
    sums = tie @ torch.cat([uv, torch.ones_like(uv[..., :1])], -1)           # (..., F, N, 3)
    x_bar = sums[..., :2] / sums[..., 2:].clamp(min=1)
    g = (normals[..., None, :, :] * x_bar).sum(-1)
    return h + (g - g.detach())                                              # h's values, g's gradient


@functools.lru_cache(maxsize=64)
def _members(foot: tuple[int, ...], device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Each foot's points: indices ``(2, K_max)`` into the K points and which are real (the rest
    pad a foot with fewer), built once per foot layout."""
    rows = [[k for k, f in enumerate(foot) if f == side] for side in (0, 1)]
    width = max(len(r) for r in rows)
    idx = torch.tensor([r + [0] * (width - len(r)) for r in rows], dtype=torch.long)
    real = torch.tensor([[True] * len(r) + [False] * (width - len(r)) for r in rows])
    return idx.to(device), real.to(device)


def _outside(c: torch.Tensor, normals: torch.Tensor, valid: torch.Tensor, *hs: torch.Tensor) -> list[torch.Tensor]:
    """How far the points ``c (..., C, 2)`` lie outside each polygon of support ``h (..., C, N)``
    in ``hs`` (one per point; ``(..., 1, N)``: one for all): max over the defined directions
    ``normals (..., N, 2)`` of ν·c − h(ν), ``(..., C)`` each (≤ 0 inside, > 0 outside: the
    distance where the nearest feature is an edge, less near a vertex). One fused product and
    shift per frame and polygon, all into one (..., C, N) buffer."""
    C = c.shape[-2]
    lead = torch.Size(broadcast_shapes(c.shape[:-2], normals.shape[:-2], *(h.shape[:-2] for h in hs)))

    def rows(x):
        return x.expand(lead + x.shape[-2:]).reshape((-1,) + x.shape[-2:])
    c, nu, buf, out = rows(c), rows(normals).transpose(-1, -2), None, []
    for h in hs:
        shift = rows(-torch.where(valid[..., None, :], h, torch.inf))        # undefined: never binds
        buf = torch.baddbmm(shift, c, nu) if buf is None else torch.baddbmm(shift, c, nu, out=buf)
        out.append(buf.amax(-1).reshape(lead + (C,)))                      # (..., C, N) → (..., C)
    return out


def split_support(p: torch.Tensor, uv: torch.Tensor, contact: torch.Tensor, foot: torch.Tensor,
                  shares: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground reactions a floor can give: each foot's share of the ground wrench and its centre
    of pressure inside that foot, so that the parallel forces w_i f at c_i act at ``p``.

    Two feet on the floor give Σ w_i c_i = p with w ≥ 0, Σ w = 1 and c_i ∈ P_i (the convex hull
    of foot i's points in contact) — possible for every p in the hull of both feet, which is the
    set of such combinations. Each foot then takes the force w_i f and a free moment about the
    ground's normal only. The shares stay the paper's inverse-distance ``shares`` (§6.1) unless
    no CoPs inside the feet can realise them; then they move to the nearest that can: w₀ clamped
    to the interval where p ∈ w₀P₀ ⊕ w₁P₁, an intersection of half-lines from the support
    functions h(ν) of both feet, p·ν ≤ w₀h₀(ν) + w₁h₁(ν) over the feet's edge directions ν.
    With the shares fixed, the CoPs minimise Σ‖c_i − centre_i‖² (centre: the mean of the foot's
    active points) subject to Σ w_i c_i = p: c_i = centre_i + w_i μ (the unconstrained
    solution) where both lie in their feet; elsewhere the exact constrained minimum, the
    nearest point to that solution in P_b ∩ (p − w_s P_s)/w_b (b the foot with the larger
    share, s the other), found among its candidate points (projections onto the edges of either
    polygon, their intersections). Per frame, without loops over frames; differentiable
    (the constraints that bind are piecewise constant, the result smooth inside each piece).

    Args:
        p: ``(..., 2)`` the (feasible) ZMP in plane coordinates, in the hull of the active points.
        uv: ``(..., K, 2)`` contact points in plane coordinates; contact: ``(..., K)`` bool;
        foot: ``(K,)`` 0 right / 1 left; shares: ``(..., 2)`` the paper's shares (sum 1 with
            contact, 0 for a foot off the ground).
    Returns:
        (shares ``(..., 2)``, centres of pressure ``(..., 2, 2)``, foot × plane coordinates).
    """
    tol = torch.finfo(uv.dtype).eps ** 0.5
    masks = torch.stack([contact & (foot == f) for f in (0, 1)], -2)      # (..., 2, K)
    count = masks.sum(-1)
    # a foot's centre: the mean of its points in contact (off the ground: of all its points,
    # where its zero force is written)
    member = torch.where(count[..., None] > 0, masks, torch.stack([foot == f for f in (0, 1)]).expand_as(masks))
    centres = (member[..., None].to(uv.dtype) * uv[..., None, :, :]).sum(-2) / member.sum(-1).clamp(min=1)[..., None]
    double = (count > 0).all(-1)
    normals, valid = _support_normals(uv, contact, foot)
    idx, real = _members(tuple(foot.tolist()), foot.device)               # each foot's own points
    h = _support(normals, uv[..., idx, :], contact[..., idx] & real)     # (..., 2, N)
    # the shares that admit CoPs inside the feet: w₀ (h₀ − h₁) ≥ p·ν − h₁ for every ν
    h_fin = torch.where(torch.isfinite(h), h, torch.zeros_like(h))
    D = h_fin[..., 0, :] - h_fin[..., 1, :]
    r = (normals @ p[..., None])[..., 0] - h_fin[..., 1, :]
    bound = r / torch.where(D.abs() > tol, D, torch.ones_like(D))
    inf = torch.full_like(bound, torch.inf)
    lo = torch.where(valid & (D > tol), bound, -inf).amax(-1).clamp(min=0.0)
    hi = torch.where(valid & (D < -tol), bound, inf).amin(-1).clamp(max=1.0)
    w0 = torch.minimum(torch.maximum(shares[..., 0], lo), hi)
    moved = double & (w0 != shares[..., 0])
    W = torch.where(moved[..., None], torch.stack([w0, 1.0 - w0], -1), shares)
    # the CoPs nearest their feet's centres that give the ZMP: c_i = centre_i + w_i μ
    mean = (W[..., None] * centres).sum(-2)
    mu = (p - mean) / (W ** 2).sum(-1, keepdim=True).clamp(min=1e-12)
    cops = centres + W[..., None] * mu[..., None, :]
    # ... unless one of them leaves its foot (the two-foot frames only)
    with torch.no_grad():
        gap, = _outside(cops, normals, valid, h)                          # foot f's CoP in P_f
    bad = (double & (gap > tol).any(-1)).flatten().nonzero().squeeze(-1)
    if bad.numel() == 0:
        return W, cops
    lead, K = p.shape[:-1], uv.shape[-2]

    def rows(x, tail):
        return x.expand(lead + tail).reshape((-1,) + tail).index_select(0, bad)
    p_b, uv_b, on_b = rows(p, (2,)), rows(uv, (K, 2)), rows(contact, (K,))
    W_b, c_b, centres_b = rows(W, (2,)), rows(cops, (2, 2)), rows(centres, (2, 2))
    normals_b, valid_b, h_b = rows(normals, normals.shape[-2:]), rows(valid, valid.shape[-1:]), rows(h, h.shape[-2:])
    big = (W_b[:, 1] > W_b[:, 0]).long()                                     # (n,)
    w_big = W_b.gather(1, big[:, None])                                      # (n, 1)
    w_small = 1.0 - w_big
    # the big foot's CoP c lies in its polygon P_b and in R = (p − w_s P_s)/w_b (then the small
    # foot's CoP (p − w_b c)/w_s lies in P_s): the hull of the small foot's points so mapped
    on_big = foot[None, :] == big[:, None]                                   # (n, K)
    z = torch.where(on_big[..., None], uv_b, (p_b[:, None] - w_small[..., None] * uv_b) / w_big[..., None])
    target = c_b.gather(1, big[:, None, None].expand(-1, 1, 2))[:, 0]        # the unconstrained CoP
    i, j, s0, s1 = _same_foot_pairs(foot, diagonal=True)                     # segments (points too)
    a, ab = z[:, i], z[:, j] - z[:, i]                                       # (n, S, 2)
    seg_ok = on_b[:, i] & on_b[:, j]
    L2 = (ab * ab).sum(-1)
    t = (((target[:, None] - a) * ab).sum(-1) / torch.where(L2 > 0, L2, torch.ones_like(L2))).clamp(0.0, 1.0)
    on_edges = a + t[..., None] * ab
    # intersections of a right-foot segment with a left-foot one (one of P_b, one of R)
    A, R_, B, S_ = a[:, s0, None], ab[:, s0, None], a[:, None, s1], ab[:, None, s1]   # (n, S0, S1, 2)

    def cross2(u, v):
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    den = cross2(R_.expand_as(A - B), S_.expand_as(A - B))
    par = den.abs() <= tol * tol
    tt = (cross2(B - A, S_.expand_as(A - B)) / torch.where(par, torch.ones_like(den), den)).clamp(0.0, 1.0)
    crossings = (A + tt[..., None] * R_).flatten(1, 2)
    cross_ok = (seg_ok[:, s0, None] & seg_ok[:, None, s1] & ~par).flatten(1, 2)
    cand = torch.cat([target[:, None], on_edges, crossings], 1)              # (n, C, 2)
    cand_ok = torch.cat([torch.ones_like(seg_ok[:, :1]), seg_ok, cross_ok], 1)
    with torch.no_grad():
        h_big = h_b.gather(1, big[:, None, None].expand(-1, 1, h_b.shape[-1]))[:, 0]
        h_R = _support(normals_b, z[:, None], (on_b & ~on_big)[:, None])
        # R's points are P_s's scaled by w_s/w_b: its miss, so scaled back, is the small foot's
        miss_big, miss_R = _outside(cand, normals_b, valid_b, h_big[:, None], h_R)
        miss = torch.maximum(miss_big, miss_R * w_big / w_small.clamp(min=tol))
        d2 = ((cand - target[:, None]) ** 2).sum(-1)
        fits = cand_ok & (miss <= tol)
        key = torch.where(fits, d2, torch.full_like(d2, torch.inf))
        # none fits only through rounding: the least outside
        key = torch.where(fits.any(-1, keepdim=True), key, torch.where(cand_ok, miss, torch.full_like(miss, torch.inf)))
        best = key.argmin(-1)
    c_big = cand.gather(1, best[:, None, None].expand(-1, 1, 2))[:, 0]
    centre_small = centres_b.gather(1, (1 - big)[:, None, None].expand(-1, 1, 2))[:, 0]
    has_small = w_small > tol
    c_small = torch.where(has_small, (p_b - w_big * c_big) / torch.where(has_small, w_small, torch.ones_like(w_small)),
                          centre_small)
    new = torch.where((big == 0)[:, None, None], torch.stack([c_big, c_small], 1), torch.stack([c_small, c_big], 1))
    cops = cops.reshape(-1, 2, 2).index_copy(0, bad, new).reshape(cops.shape)
    return W, cops
