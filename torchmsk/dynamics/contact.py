"""Ground contact, the zero-moment point and the balance violation (paper §6.1–6.2, eq. 8).

The ground can support the body only through the feet in contact. For the net wrench a motion
needs from the ground (force f and moment m, from :func:`~torchmsk.dynamics.rnea.inverse_dynamics`
with ``full=True``):

- the **zero-moment point** (ZMP) is the point p of the ground plane (point o, unit normal n)
  about which the ground moment has no tangential part: p = o + n × m_o / (f·n), m_o the moment
  about o;
- the **support polygon** is the convex hull of the in-contact contact points, projected onto the
  plane;
- the **balance violation** s = τ+ (eq. 8) is the least moment to add so that the ground's part of
  the wrench acts inside the polygon: the tangential moment about p*, the polygon point nearest
  to the ZMP. Zero when the ZMP is inside. A pulling (negative normal) force and any wrench needed
  in flight cannot come from the ground: they are reported as the infeasible ``force_residual``
  (and, in flight, the whole moment about the COM's projection counts in s).
- **double support**: the ground wrench is split between the feet in proportion to the inverse of
  each foot's distance from the centre of mass projected (along gravity) onto the ground (§6.1),
  as a floor can give it (:func:`split_support`): each foot a force through a centre of pressure
  inside that foot and a free moment about the normal only; the shares move off the paper's
  only where no such centres of pressure realise them.

All functions are batched over leading dims and differentiable (the polygon's combinatorics are
piecewise constant; distances and moments are smooth inside each piece).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError
from ..model.kinematics import cross
from .rnea import BodyLoads

__all__ = ["ContactPoint", "GroundPlane", "GroundContact", "Balance", "default_contact_points",
           "zero_moment_point", "closest_point_in_hull", "split_support", "extend_stance", "limit_heel_stance"]


@dataclass(frozen=True)
class ContactPoint:
    name: str
    body: str
    location: tuple[float, float, float]
    foot: str          # "right" | "left"


# Sole points of Delp's foot (gait2392 and the models built on it: calcn and toes bodies, right
# side; z mirrored on the left), from the foot.vtp / bofoot.vtp meshes: heel, first and fifth
# metatarsal heads, hallux and fifth toe — in the mesh's frame, at mesh scale 1.
_DELP_FOOT = {
    "calcn": [("heel_medial", (0.012, -0.010, -0.010)), ("heel_lateral", (0.012, -0.010, 0.012)),
              ("meta1", (0.165, -0.010, -0.028)), ("meta5", (0.150, -0.010, 0.022))],
    "toes": [("hallux", (0.055, -0.009, -0.022)), ("toe5", (0.030, -0.009, 0.035))],
}
# the meshes those points were read from (OpenSim's Geometry folder; r_/l_ copies are the same)
_DELP_MESH = {"calcn": "foot", "toes": "bofoot"}
NO_FEET = ("give the contact points explicitly: contact.points=[{body: ..., location: [x, y, z], "
           "foot: right|left}] in torchmsk convert, contact_points=[ContactPoint(...)] for "
           "PhysiologicalLoss / GroundContact (or ground=False for a model held by its root joint); "
           "torchmsk id --external-loads with measured ground reactions needs no contact points")


def _delp_mesh(spec, part: str):
    """The body's Delp foot mesh (foot.vtp, r_foot.vtp, foot_l.vtp, l_bofoot.vtp ...), or None."""
    for m in spec.meshes:
        stem = m.file.replace("\\", "/").rsplit("/", 1)[-1].rsplit(".", 1)[0].lower()
        for side in ("r", "l"):
            stem = stem.removeprefix(f"{side}_").removesuffix(f"_{side}")
        if stem == _DELP_MESH[part]:
            return m
    return None


def default_contact_points(model) -> list[ContactPoint]:
    """Sole contact points on the feet of models with Delp-style ``calcn_r/l`` and ``toes_r/l``
    bodies (gait2392, Rajagopal2016, Hamner2010, ...): Delp's sole points placed through each body's
    foot mesh (its frame and scale factors, which OpenSim's ScaleTool and ``torchmsk scale`` scale
    with the body). ConfigError naming ``contact.points`` for a model without such feet."""
    points = []
    for side, suffix, mirror in (("right", "_r", 1.0), ("left", "_l", -1.0)):
        for part, pts in _DELP_FOOT.items():
            body = part + suffix
            if body not in model.body_index:
                continue
            spec = model.spec.body(body)
            mesh = _delp_mesh(spec, part)
            if mesh is None:
                raise ConfigError(f"model {model.spec.name!r}: body {body!r} carries no Delp foot mesh "
                                  f"({_DELP_MESH[part]}.vtp, r_/l_{_DELP_MESH[part]}.vtp; it has "
                                  f"{[m.file for m in spec.meshes] or 'none'}), so where its sole lies is "
                                  f"unknown: {NO_FEET}")
            if mesh.frame.body != body:
                raise ConfigError(f"model {model.spec.name!r}: the foot mesh {mesh.file} of {body!r} is "
                                  f"attached to {mesh.frame.body!r}: {NO_FEET}")
            R, p = np.asarray(mesh.frame.R, float), np.asarray(mesh.frame.p, float)
            scale = np.asarray(mesh.scale, float)
            for name, loc in pts:
                x = R @ (np.array(loc) * np.array([1.0, 1.0, mirror]) * scale) + p
                points.append(ContactPoint(f"{name}{suffix}", body, tuple(float(v) for v in x), side))
    if not points:
        raise ConfigError(f"model {model.spec.name!r} has no calcn_r/l or toes_r/l bodies (Delp-style "
                          f"feet): {NO_FEET}")
    return points


class GroundPlane(nn.Module):
    """A ground plane through ``point`` with unit ``normal`` (any orientation)."""

    def __init__(self, normal=(0.0, 1.0, 0.0), point=(0.0, 0.0, 0.0)):
        super().__init__()
        n = torch.as_tensor(normal, dtype=torch.float64)
        if n.shape != (3,) or n.norm() == 0:
            raise ConfigError(f"ground normal must be a non-zero 3-vector, got {normal}")
        n = n / n.norm()
        helper = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
        if abs(float(n @ helper)) > 0.9:
            helper = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        e1 = cross(helper, n)
        e1 = e1 / e1.norm()
        e2 = cross(n, e1)
        self.register_buffer("normal", n)
        self.register_buffer("point", torch.as_tensor(point, dtype=torch.float64).reshape(3))
        self.register_buffer("basis", torch.stack([e1, e2]))          # (2, 3) in-plane axes

    def height(self, x: torch.Tensor) -> torch.Tensor:
        """Signed distance of points ``(..., 3)`` above the plane."""
        return (x - self.point) @ self.normal

    def to_plane(self, x: torch.Tensor) -> torch.Tensor:
        """In-plane coordinates ``(..., 2)`` of the points' orthogonal projections."""
        return (x - self.point) @ self.basis.T

    def from_plane(self, uv: torch.Tensor) -> torch.Tensor:
        return self.point + uv @ self.basis

    def project_along(self, x: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
        """Points ``(..., 3)`` moved along ``direction`` (3,) onto the plane."""
        d = direction / direction.norm()
        denom = d @ self.normal
        if abs(float(denom)) < 1e-9:
            raise ConfigError("gravity is parallel to the ground plane: cannot project the COM")
        return x - (self.height(x) / denom)[..., None] * d


def zero_moment_point(plane: GroundPlane, force: torch.Tensor, moment: torch.Tensor,
                      min_normal: float = 1e-6) -> torch.Tensor:
    """ZMP ``(..., 3)`` of a ground wrench (``force``, ``moment`` about the ground origin, (..., 3))
    on ``plane``: p = o + n × m_o / (f·n) with f·n floored at ``min_normal`` newtons."""
    n, o = plane.normal, plane.point
    m_o = moment - cross(o.expand_as(force), force)
    fn = (force @ n).clamp(min=min_normal)
    return o + cross(n.expand_as(m_o), m_o) / fn[..., None]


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


def _same_foot_pairs(foot: torch.Tensor, diagonal: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Index pairs ``(i, j)`` of contact points on the same foot, i < j (i ≤ j with ``diagonal``)."""
    K = foot.shape[0]
    i, j = torch.triu_indices(K, K, offset=0 if diagonal else 1, device=foot.device)
    same = foot[i] == foot[j]
    return i[same], j[same]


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


def _support(normals: torch.Tensor, uv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Support function h(ν) = max over the active points of ν·x: ``(..., N)`` (−inf without one)."""
    dots = normals @ uv.transpose(-1, -2)                                  # (..., N, K)
    return torch.where(mask[..., None, :], dots, torch.full_like(dots, -torch.inf)).amax(-1)


def _outside(c: torch.Tensor, normals: torch.Tensor, valid: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """How far the points ``c (..., C, 2)`` lie outside the polygon of support ``h (..., N)``:
    max over the defined directions of ν·c − h(ν), ``(..., C)`` (≤ 0 inside, > 0 outside: the
    distance where the nearest feature is an edge, less near a vertex)."""
    h = torch.where(valid, h, torch.full_like(h, torch.inf))               # undefined: never binds
    return (c @ normals.transpose(-1, -2) - h[..., None, :]).amax(-1)       # (..., C, N) → (..., C)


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
    h = torch.stack([_support(normals, uv, masks[..., f, :]) for f in (0, 1)], -2)   # (..., 2, N)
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
        gap = torch.stack([_outside(cops, normals, valid, h[..., f, :])[..., f] for f in (0, 1)], -1)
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
    i, j = _same_foot_pairs(foot, diagonal=True)                             # segments (points too)
    a, ab = z[:, i], z[:, j] - z[:, i]                                       # (n, S, 2)
    seg_ok = on_b[:, i] & on_b[:, j]
    L2 = (ab * ab).sum(-1)
    t = (((target[:, None] - a) * ab).sum(-1) / torch.where(L2 > 0, L2, torch.ones_like(L2))).clamp(0.0, 1.0)
    on_edges = a + t[..., None] * ab
    # intersections of a right-foot segment with a left-foot one (one of P_b, one of R)
    s0, s1 = ((foot[i] == 0) & (i != j)).nonzero()[:, 0], ((foot[i] == 1) & (i != j)).nonzero()[:, 0]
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
        h_R = _support(normals_b, z, on_b & ~on_big)
        # R's points are P_s's scaled by w_s/w_b: its miss, so scaled back, is the small foot's
        miss = torch.maximum(_outside(cand, normals_b, valid_b, h_big),
                             _outside(cand, normals_b, valid_b, h_R) * w_big / w_small.clamp(min=tol))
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


@dataclass
class Balance:
    """Per-frame ground contact and balance of a motion (see :meth:`GroundContact.balance`)."""
    contact: torch.Tensor          # (..., K) bool: contact points in contact
    points: torch.Tensor           # (..., K, 3) contact points in ground
    zmp: torch.Tensor              # (..., 3) on the plane
    cop: torch.Tensor              # (..., 3) the nearest polygon point to the ZMP (= ZMP inside)
    inside: torch.Tensor           # (...,) bool: ZMP inside the support polygon
    s: torch.Tensor                # (..., 3) balance violation τ+ (N·m), eq. 8
    force_residual: torch.Tensor   # (..., 3) force the ground cannot give (pulling, flight)
    loads: BodyLoads               # the ground reactions, split between the feet
    weights: torch.Tensor          # (..., 2) right/left share of the ground wrench
    s_margin: torch.Tensor         # (..., 3) τ+ for the support polygon shrunk by the margin


def _runs(col: list[bool], value: bool) -> list[tuple[int, int]]:
    """Maximal runs ``[start, end)`` of ``value`` in a schedule column (a contact phase)."""
    runs, start = [], None
    for t, c in enumerate(list(col) + [not value]):
        if c == value and start is None:
            start = t
        elif c != value and start is not None:
            runs.append((start, t))
            start = None
    return runs


def _fill_short_gaps(on: torch.Tensor, low: torch.Tensor, times: np.ndarray, min_gap: float) -> torch.Tensor:
    """``on (T, K)`` with each run of False shorter than ``min_gap`` s, between two contacts and
    with the point low throughout, set True."""
    out = on.clone()
    T = on.shape[0]
    for k in range(on.shape[1]):
        lk = low[:, k].tolist()
        for t, end in _runs(on[:, k].tolist(), False):
            if 0 < t and end < T and times[end] - times[t - 1] <= min_gap + 1e-9 and all(lk[t:end]):
                out[t:end, k] = True
    return out


def extend_stance(phases: torch.Tensor, footprints: torch.Tensor, times, foot: torch.Tensor,
                  duration: float, ground_velocity=None, points: str = "last") -> tuple[torch.Tensor, torch.Tensor]:
    """A longer double support: at each lift-off of a foot, the contact points that were the
    last on the ground (the trailing toes at push-off) stay on it ``duration`` seconds longer,
    riding with the ground (a treadmill's belt moves them at ``ground_velocity`` (3,); None: at
    rest) from where they last were. With ``points="all"`` every point's own lift-off is delayed
    so (heel and metatarsals too). Phases are data (a schedule held fixed in an optimisation).

    Args:
        phases: ``(T, K)`` bool contact; footprints: ``(T, K, 3)`` where each point must be while
            in contact; times: ``(T,)``; foot: ``(K,)`` 0 right / 1 left; duration: s (>= 0);
            points: ``"last"`` or ``"all"``.
    Returns:
        (phases, footprints) with the extensions (copies; unchanged where ``duration`` is 0).
    """
    if duration < 0:
        raise ConfigError(f"double_support_extension must be >= 0 s, got {duration}")
    if points not in ("last", "all"):
        raise ConfigError(f"extension_points must be 'last' (the foot's last points) or 'all', got {points!r}")
    on, prints = phases.clone().bool(), footprints.clone()
    t = torch.as_tensor(np.asarray(times, float), dtype=footprints.dtype, device=footprints.device)
    v = (torch.zeros(3, dtype=footprints.dtype, device=footprints.device) if ground_velocity is None
         else torch.as_tensor(ground_velocity, dtype=footprints.dtype, device=footprints.device))
    if duration == 0 or len(t) < 2:
        return on, prints
    K = phases.shape[1]
    # a lift-off of each member set (a foot, or with "all" each point alone) holds the points
    # of the set that were down just before it
    members = ([torch.arange(K, device=phases.device) == k for k in range(K)] if points == "all"
               else [foot == f for f in (0, 1)])
    for member in members:
        col = phases[:, member].any(-1).tolist()
        for i in range(1, len(col)):
            if not (col[i - 1] and not col[i]):
                continue
            held = phases[i - 1] & member                                            # (K,)
            j = i
            while j < len(col) and not col[j] and float(t[j] - t[i - 1]) <= duration + 1e-9:
                on[j] |= held
                prints[j, held] = footprints[i - 1, held] + (t[j] - t[i - 1]) * v
                j += 1
    return on, prints


def limit_heel_stance(phases: torch.Tensor, names: list[str], foot: torch.Tensor,
                      fraction: float) -> torch.Tensor:
    """Toe support: the heel points (names starting with ``heel``) leave the ground once
    ``fraction`` of each stance of their foot (a run of frames with any of its points down) has
    passed — 0 walks on the forefoot, 1 keeps the schedule. Returns ``(T, K)`` bool (a copy)."""
    if not 0.0 <= fraction <= 1.0:
        raise ConfigError(f"heel_stance_fraction must be within [0, 1], got {fraction}")
    on = phases.clone().bool()
    heel = torch.tensor([n.startswith("heel") for n in names], device=phases.device)
    for f in (0, 1):
        for i, j in _runs(phases[:, foot == f].any(-1).tolist(), True):
            cut = i + int(math.floor(fraction * (j - i) + 1e-9))     # first frame without the heel
            on[cut:j] &= ~(heel & (foot == f))
    return on


class GroundContact(nn.Module):
    """Contact points on the feet, contact phases, and the paper's ground model.

    Args:
        model: the :class:`torchmsk.Model`.
        points: contact points (default :func:`default_contact_points`).
        plane: the ground plane (default: normal opposite to gravity through the origin).
        height_threshold: a point is in contact when it is less than this (m) above the plane ...
        speed_threshold: ... and moves slower than this (m/s) relative to the ground — for phases
            detected from motion.
        ground_velocity: velocity (3,) of the ground surface, e.g. a treadmill belt (m/s); None
            estimates it from the motion (the median velocity of the points near the ground; the
            subject01 walk, for one, is on a treadmill moving at ~1.15 m/s).
        margin: the support polygon shrunk by this (m) for ``Balance.s_margin``: an optimiser that
            drives it to zero keeps the ZMP at least this far inside the real polygon.
        split: how double support shares the ground wrench: ``"com"`` — the paper's rule, in
            proportion to the inverse distance of each foot from the centre of mass projected on
            the ground; ``"zmp"`` — the same with the distance from the zero-moment point, which
            follows the transfer of weight from the trailing to the leading foot.
    """

    def __init__(self, model, points: list[ContactPoint] | None = None, plane: GroundPlane | None = None,
                 height_threshold: float = 0.04, speed_threshold: float = 0.6,
                 ground_velocity=None, split: str = "zmp", margin: float = 0.0):
        super().__init__()
        points = default_contact_points(model) if points is None else list(points)
        for c in points:
            if c.body not in model.body_index:
                raise ConfigError(f"contact point {c.name!r} is on body {c.body!r}, which model "
                                  f"{model.spec.name!r} does not have")
            if c.foot not in ("right", "left"):
                raise ConfigError(f"contact point {c.name!r}: foot must be 'right' or 'left'")
        self.names = [c.name for c in points]
        self.register_buffer("body", torch.tensor([model.body_index[c.body] for c in points]))
        self.register_buffer("local", torch.tensor([c.location for c in points], dtype=torch.float64))
        self.register_buffer("foot", torch.tensor([0 if c.foot == "right" else 1 for c in points]))
        if plane is None:
            g = model.gravity
            plane = GroundPlane((-g / g.norm()).tolist())
        self.plane = plane
        self.height_threshold = height_threshold
        self.speed_threshold = speed_threshold
        self.ground_velocity = (None if ground_velocity is None else
                                torch.as_tensor(ground_velocity, dtype=torch.float64))
        self.estimated_ground_velocity = None
        if split not in ("com", "zmp"):
            raise ConfigError(f"split must be 'com' (the paper) or 'zmp', got {split!r}")
        self.split = split
        if margin < 0:
            raise ConfigError(f"margin must be >= 0, got {margin}")
        self.margin = float(margin)

    def positions(self, kin) -> torch.Tensor:
        """Contact points in ground ``(..., K, 3)``."""
        return (kin.R.index_select(-3, self.body) @ self.local[..., None])[..., 0] + kin.p.index_select(-2, self.body)

    def fit_plane_height(self, x: torch.Tensor, quantile: float = 0.25) -> None:
        """Move the plane along its normal to the level the feet of a captured motion
        ``x (T, K, 3)`` rest on: the ``quantile`` over frames of each frame's lowest contact point
        (in any frame with contact that point is on the ground; the quantile is robust to a few
        frames where a foot sinks in, and holds while at least that fraction of frames has contact —
        running's flight phases included). Captured feet rarely sit exactly on the lab's floor."""
        h = self.plane.height(x.detach()).reshape(-1, x.shape[-2])
        level = torch.quantile(h.min(-1).values, quantile)
        self.plane.point.add_(level * self.plane.normal)

    def phases_from_motion(self, x: torch.Tensor, times, min_gap: float = 0.1) -> torch.Tensor:
        """Contact from height and speed of the points ``x (T, K, 3)`` over time ``(T,)``:
        ``(T, K)`` bool. Speeds by central differences (not differentiable; phases are data).

        A point near the ground whose contact breaks for less than ``min_gap`` seconds (a speed
        spike of noisy capture, e.g. a support foot's IK jitter) is kept in contact through it."""
        x = x.detach()
        h = self.plane.height(x)
        low = h < self.height_threshold
        v = self._velocity(x, times)
        belt = self.ground_velocity
        if belt is None:  # "auto": the median velocity of low points (a treadmill's belt)
            belt = v[low].median(0).values if low.any() else v.new_zeros(3)
            belt = belt - (belt @ self.plane.normal) * self.plane.normal
            self.estimated_ground_velocity = belt
        on = low & ((v - belt).norm(dim=-1) < self.speed_threshold)
        return _fill_short_gaps(on, low, np.asarray(times, float), min_gap)

    @staticmethod
    def _velocity(x: torch.Tensor, times) -> torch.Tensor:
        t = torch.as_tensor(np.asarray(times, float), dtype=x.dtype, device=x.device)
        if x.shape[0] < 2:
            return torch.zeros_like(x)
        return torch.gradient(x, spacing=(t,), dim=0)[0]

    def phases_from_loads(self, x: torch.Tensor, loads: BodyLoads, threshold: float = 20.0) -> torch.Tensor:
        """Contact of each point where the measured load on its foot pushes with more than
        ``threshold`` newtons along the plane normal: ``(..., K)`` bool."""
        push = loads.force @ self.plane.normal                                # (..., n_loads)
        foot_of_load = torch.full((len(loads.body),), -1, dtype=torch.long, device=x.device)
        for i, b in enumerate(loads.body.tolist()):
            hit = (self.body == b).nonzero()
            if len(hit):
                foot_of_load[i] = self.foot[hit[0, 0]]
        on = torch.zeros(push.shape[:-1] + (2,), dtype=torch.bool, device=x.device)
        for f in (0, 1):
            sel = foot_of_load == f
            if sel.any():
                on[..., f] = (push[..., sel] > threshold).any(-1)
        return on[..., self.foot] & (self.plane.height(x) < 2 * self.height_threshold)

    def balance(self, kin, force: torch.Tensor, moment: torch.Tensor, contact: torch.Tensor,
                com: torch.Tensor, gravity: torch.Tensor, eps: float = 1e-3) -> Balance:
        """The paper's ground model for a required ground wrench.

        Args:
            kin: model kinematics at the frames; force, moment: ``(..., 3)`` net wrench the
                motion needs from the ground (moment about the ground origin); contact
                ``(..., K)`` bool; com ``(..., 3)`` the model's centre of mass; gravity ``(3,)``.
        """
        plane = self.plane
        x = self.positions(kin)
        n = plane.normal
        any_contact = contact.any(-1)
        zmp = zero_moment_point(plane, force, moment)
        uv = plane.to_plane(x)
        hull_mask = torch.where(any_contact[..., None], contact, torch.ones_like(contact))
        cop_uv, inside = closest_point_in_hull(plane.to_plane(zmp), uv, hull_mask)
        cop = plane.from_plane(cop_uv)
        inside = inside & any_contact
        fn = force @ n
        # tangential moment about the nearest support point (exactly 0 at the ZMP itself)
        m_cop = moment - cross(cop, force)
        m_tan = m_cop - (m_cop @ n)[..., None] * n
        com_g = plane.project_along(com, gravity)
        m_com = moment - cross(com_g, force)
        s = torch.where(any_contact[..., None], m_tan, m_com)
        s_margin = s
        if self.margin > 0:  # the same violation about the nearest point of the shrunk polygon
            shrunk = uv.clone()
            for f in (0, 1):
                m = (contact & (self.foot == f)).to(uv.dtype)
                c = (uv * m[..., None]).sum(-2) / m.sum(-1).clamp(min=1)[..., None]
                d = uv - c[..., None, :]
                n_d = d.norm(dim=-1, keepdim=True)
                fac = (1.0 - self.margin / n_d.clamp(min=1e-9)).clamp(min=0.0)
                shrunk = torch.where((self.foot == f)[:, None], c[..., None, :] + d * fac, shrunk)
            cop_m = plane.from_plane(closest_point_in_hull(plane.to_plane(zmp), shrunk, hull_mask)[0])
            mm = moment - cross(cop_m, force)
            s_margin = torch.where(any_contact[..., None], mm - (mm @ n)[..., None] * n, m_com)
        # the ground cannot pull; in flight it gives nothing
        f_bad = torch.where(any_contact[..., None], torch.clamp(-fn, min=0.0)[..., None] * -n, force)
        # inverse-distance split between the feet (§6.1): foot i takes the share w_i of the force
        ref_uv = plane.to_plane(com_g) if self.split == "com" else cop_uv
        W = []
        for f in (0, 1):
            m = contact & (self.foot == f)
            cnt = m.sum(-1)
            centre = (uv * m[..., None]).sum(-2) / cnt.clamp(min=1)[..., None]
            d = (centre - ref_uv).norm(dim=-1)
            W.append(torch.where(cnt > 0, 1.0 / (d + eps), torch.zeros_like(d)))
        W = torch.stack(W, -1)
        W = W / W.sum(-1, keepdim=True).clamp(min=1e-12)
        # ... realised by a floor: each foot's CoP inside it, the shares moved only where the
        # paper's cannot be so realised
        W, cops = split_support(cop_uv, uv, contact, self.foot, W)
        cops = cops.unbind(-2)
        m_normal = (m_cop @ n)[..., None] * n
        feet = [f for f in (0, 1) if bool((self.foot == f).any())]
        applied = torch.zeros_like(moment)
        forces, points = [], []
        for f in feet:
            F = W[..., f:f + 1] * force
            P = plane.from_plane(cops[f])
            forces.append(F)
            points.append(P)
            applied = applied + cross(P, F) + W[..., f:f + 1] * m_normal
        leftover = moment - applied        # the balance violation s (tangential), as torque: 0 inside
        torques = [W[..., f:f + 1] * (m_normal + leftover) for f in feet]
        bodies = [self.body[(self.foot == f).nonzero()[0, 0]] for f in feet]
        loads = BodyLoads(torch.stack(bodies), torch.stack(forces, -2), torch.stack(points, -2),
                          torch.stack(torques, -2))
        return Balance(contact, x, zmp, cop, inside, s, f_bad, loads, W, s_margin)
