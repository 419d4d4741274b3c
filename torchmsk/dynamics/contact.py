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
from .schedule import runs_of
from .support import closest_point_in_hull, split_support

__all__ = ["ContactPoint", "GroundPlane", "GroundContact", "Balance", "default_contact_points",
           "zero_moment_point", "closest_point_in_hull", "split_support"]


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


def _fill_short_gaps(on: torch.Tensor, low: torch.Tensor, times: np.ndarray, min_gap: float) -> torch.Tensor:
    """``on (T, K)`` with each run of False shorter than ``min_gap`` s, between two contacts and
    with the point low throughout, set True."""
    out = on.clone()
    T = on.shape[0]
    for k in range(on.shape[1]):
        lk = low[:, k].tolist()
        for t, end in runs_of(on[:, k].tolist(), False):
            if 0 < t and end < T and times[end] - times[t - 1] <= min_gap + 1e-9 and all(lk[t:end]):
                out[t:end, k] = True
    return out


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
        self.body_names = list(model.body_names)
        self.register_buffer("body", torch.tensor([model.body_index[c.body] for c in points]))
        self.register_buffer("local", torch.tensor([c.location for c in points], dtype=torch.float64))
        self.register_buffer("foot", torch.tensor([0 if c.foot == "right" else 1 for c in points]))
        feet = [0 if c.foot == "right" else 1 for c in points]
        # the feet that have points (a slice of the shares) and each one's body for its reaction
        self._feet = slice(min(feet), max(feet) + 1)
        self.register_buffer("foot_body", self.body[[feet.index(f) for f in sorted(set(feet))]], persistent=False)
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
        belt = self._ground_velocity(v, low)
        on = low & ((v - belt).norm(dim=-1) < self.speed_threshold)
        return _fill_short_gaps(on, low, np.asarray(times, float), min_gap)

    def _ground_velocity(self, v: torch.Tensor, down: torch.Tensor) -> torch.Tensor:
        """The given ground velocity, or (None: "auto") the median velocity ``(3,)`` of the points
        ``down (T, K)`` (their velocities ``v (T, K, 3)``) along the plane — a treadmill's belt —
        kept as ``estimated_ground_velocity``."""
        if self.ground_velocity is not None:
            return self.ground_velocity
        belt = v[down].median(0).values if down.any() else v.new_zeros(3)
        belt = belt - (belt @ self.plane.normal) * self.plane.normal
        self.estimated_ground_velocity = belt
        return belt

    @staticmethod
    def _velocity(x: torch.Tensor, times) -> torch.Tensor:
        t = torch.as_tensor(np.asarray(times, float), dtype=x.dtype, device=x.device)
        if x.shape[0] < 2:
            return torch.zeros_like(x)
        return torch.gradient(x, spacing=(t,), dim=0)[0]

    def phases_from_loads(self, x: torch.Tensor, loads: BodyLoads, threshold: float = 20.0, times=None
                          ) -> torch.Tensor:
        """Contact from measured loads (force plates; the standard rule of biomechanics): a foot is
        down where the loads on its bodies push with more than ``threshold`` newtons along the
        plane normal. Its points down are its lowest — those less than ``height_threshold`` above
        the foot's lowest point, the heel at a heel strike, the forefoot at push-off — and any
        less than ``height_threshold`` above the ground; the lowest are down even where a model
        that is not the subject's size holds the whole foot above the fitted ground. The ground
        velocity (``ground_velocity`` None: "auto", as :meth:`phases_from_motion` estimates it)
        is then the median velocity of the points down, over ``times (T,)`` (for ``x (T, K, 3)``).

        Args:
            x: ``(..., K, 3)`` contact points; loads: measured :class:`BodyLoads` with force
                ``(..., n_loads, 3)``, each on a body that carries contact points; threshold: N (> 0).
        Returns:
            ``(..., K)`` bool. Raises ConfigError for a load on a body without contact points.
        """
        if not threshold > 0:
            raise ConfigError(f"contact.force_threshold must be > 0 N, got {threshold}")
        x = x.detach()
        push = loads.force.detach() @ self.plane.normal                       # (..., n_loads)
        feet = []
        for b in loads.body.tolist():
            hit = (self.body == b).nonzero()
            if not len(hit):
                on_bodies = sorted({self.body_names[i] for i in self.body.tolist()})
                raise ConfigError(f"a measured load acts on body {self.body_names[b]!r}, which carries no "
                                  f"contact points (they are on {', '.join(on_bodies)}): apply the ground "
                                  f"reactions to a foot body, or add its points in contact.points")
            feet.append(int(self.foot[hit[0, 0]]))
        feet = torch.tensor(feet, device=x.device)
        loaded = torch.stack([(push[..., feet == f] > threshold).any(-1) for f in (0, 1)], -1)  # (..., 2)
        h = self.plane.height(x)                                              # (..., K)
        own = self.foot == torch.arange(2, device=x.device)[:, None]         # (2, K)
        lowest = torch.where(own, h[..., None, :], torch.full_like(h[..., None, :], math.inf)).amin(-1)
        down = loaded[..., self.foot] & ((h < self.height_threshold)
                                         | (h - lowest[..., self.foot] < self.height_threshold))
        if times is not None:
            self._ground_velocity(self._velocity(x, times), down)
        return down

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
        # each foot's points in contact (..., 2, K) and their centre (..., 2, 2)
        on_foot = contact[..., None, :] & (self.foot == torch.arange(2, device=self.foot.device)[:, None])
        cnt = on_foot.sum(-1)
        centre = (uv[..., None, :, :] * on_foot[..., None]).sum(-2) / cnt.clamp(min=1)[..., None]
        if self.margin > 0:  # the same violation about the nearest point of the shrunk polygon
            c = centre[..., self.foot, :]                                   # (..., K, 2) own foot's
            d = uv - c
            fac = (1.0 - self.margin / d.norm(dim=-1, keepdim=True).clamp(min=1e-9)).clamp(min=0.0)
            cop_m = plane.from_plane(closest_point_in_hull(plane.to_plane(zmp), c + d * fac, hull_mask)[0])
            mm = moment - cross(cop_m, force)
            s_margin = torch.where(any_contact[..., None], mm - (mm @ n)[..., None] * n, m_com)
        # the ground cannot pull; in flight it gives nothing
        f_bad = torch.where(any_contact[..., None], torch.clamp(-fn, min=0.0)[..., None] * -n, force)
        # inverse-distance split between the feet (§6.1): foot i takes the share w_i of the force
        ref_uv = plane.to_plane(com_g) if self.split == "com" else cop_uv
        d = (centre - ref_uv[..., None, :]).norm(dim=-1)
        W = torch.where(cnt > 0, 1.0 / (d + eps), torch.zeros_like(d))
        W = W / W.sum(-1, keepdim=True).clamp(min=1e-12)
        # ... realised by a floor: each foot's CoP inside it, the shares moved only where the
        # paper's cannot be so realised
        W, cops = split_support(cop_uv, uv, contact, self.foot, W)
        m_normal = (m_cop @ n)[..., None] * n
        w = W[..., self._feet, None]                                        # (..., feet, 1)
        forces = w * force[..., None, :]
        points = plane.from_plane(cops[..., self._feet, :])
        applied = (cross(points, forces) + w * m_normal[..., None, :]).sum(-2)
        leftover = moment - applied        # the balance violation s (tangential), as torque: 0 inside
        loads = BodyLoads(self.foot_body, forces, points, w * (m_normal + leftover)[..., None, :])
        return Balance(contact, x, zmp, cop, inside, s, f_bad, loads, W, s_margin)
