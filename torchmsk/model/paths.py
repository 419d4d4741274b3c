"""Muscle paths: where every path point is, which are active, and how long each path is.

All muscles at once: path points are packed into one table at construction (fixed and conditional
points as body-frame locations, moving points as functions of coordinates), and each muscle's path
is a padded row of ``P`` points. A frame's lengths are one gather, one masked difference and one
norm — no Python loop over muscles or frames. Wrapping over cylinders, spheres and ellipsoids is
applied for the muscles that have PathWraps (see :mod:`torchmsk.model.wrap`).

Moment arms (:meth:`MusclePaths.length_gradients`): the gradient of a length with respect to its
path points is, for a straight path, g_k = u_k − u_{k+1} at each active point k (u_k the unit
vector from the previous active point to point k); for a wrapping muscle it is one reverse pass
through the wrap algorithm (OpenSim's tangent points are not geodesic in general, so the envelope
theorem would not give its length's derivative exactly). These gradients are the forces a unit
tension puts on the bodies; their resultant wrench on everything below each joint the muscle
crosses, projected on that joint's motion, is dl/dq. Only the (muscle, joint) pairs where the
muscle crosses the joint are computed (elsewhere the wrench on the subtree is zero): a few hundred
small dot products per frame instead of a dense contraction with every body's Jacobian.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from . import wrap as W
from .functions import FunctionBank
from .kinematics import apply, cross, matmul
from .spec import ModelSpec

__all__ = ["MusclePaths", "CONDITIONAL_TOLERANCE"]

CONDITIONAL_TOLERANCE = 1e-5  # OpenSim's ConditionalPathPoint::isActive widens the range by this


class MusclePaths(nn.Module):
    """Geometry paths of a model's muscles.

    Args:
        spec: the parsed model.
        body_index: body name -> index in the model's body poses (ground is 0).
        coordinate_index: coordinate name -> index in ``q``.
        ancestry: ``(n_bodies, n_joints)`` 0/1, joint j lies on the path from ground to body b.
        joint_coordinates: per joint, the coordinates that move it.
    """

    def __init__(self, spec: ModelSpec, body_index: dict[str, int], coordinate_index: dict[str, int],
                 ancestry: np.ndarray, joint_coordinates: list[list[int]]):
        super().__init__()
        muscles = spec.muscles
        self.names = [m.name for m in muscles]
        M = len(muscles)
        P = max([len(m.path) for m in muscles], default=2)
        body, local, flat_of = [], [], np.zeros((M, P), dtype=np.int64)
        valid = np.zeros((M, P), dtype=bool)
        moving_rows, moving_R, moving_p, moving_funcs, moving_inputs = [], [], [], [], []
        cond_rows, cond_coord, cond_lo, cond_hi = [], [], [], []
        for m, muscle in enumerate(muscles):
            for k, pt in enumerate(muscle.path):
                row = len(body)
                flat_of[m, k] = row
                valid[m, k] = True
                body.append(body_index[pt.frame.body])
                local.append(pt.frame.R @ np.asarray(pt.location) + pt.frame.p)
                if pt.kind == "conditional":
                    cond_rows.append(row)
                    cond_coord.append(coordinate_index[pt.coordinate])
                    cond_lo.append(pt.range[0] - CONDITIONAL_TOLERANCE)
                    cond_hi.append(pt.range[1] + CONDITIONAL_TOLERANCE)
                elif pt.kind == "moving":
                    moving_rows.append(row)
                    moving_R.append(pt.frame.R)
                    moving_p.append(pt.frame.p)
                    for f, c in zip(pt.functions, pt.coordinates):
                        moving_funcs.append(f)
                        moving_inputs.append(-1 if c is None else coordinate_index[c])
        f64 = torch.float64
        self.register_buffer("point_body", torch.tensor(body, dtype=torch.long))
        self.register_buffer("point_local", torch.tensor(np.array(local).reshape(-1, 3), dtype=f64))
        self.register_buffer("layout", torch.tensor(flat_of))
        self.register_buffer("valid", torch.tensor(valid))
        self.register_buffer("moving_rows", torch.tensor(moving_rows, dtype=torch.long))
        self.register_buffer("moving_R", torch.tensor(np.array(moving_R).reshape(-1, 3, 3), dtype=f64))
        self.register_buffer("moving_p", torch.tensor(np.array(moving_p).reshape(-1, 3), dtype=f64))
        self.moving = FunctionBank(moving_funcs, moving_inputs)
        self.register_buffer("cond_rows", torch.tensor(cond_rows, dtype=torch.long))
        self.register_buffer("cond_coord", torch.tensor(cond_coord, dtype=torch.long))
        self.register_buffer("cond_lo", torch.tensor(cond_lo, dtype=f64))
        self.register_buffer("cond_hi", torch.tensor(cond_hi, dtype=f64))
        self.register_buffer("_arange", torch.arange(P))
        # where each moving point's three axes land in the (muscle, coordinate) moment-arm table
        row_to_mk = {int(flat_of[m, k]): (m, k) for m in range(M) for k in range(P) if valid[m, k]}
        self.register_buffer("moving_slot", torch.tensor(
            [row_to_mk[r][0] * P + row_to_mk[r][1] for r in moving_rows], dtype=torch.long))
        nq = len(coordinate_index)
        self.register_buffer("moving_column", torch.tensor(
            [row_to_mk[r][0] * (nq + 1) + (nq if c < 0 else c)
             for i, r in enumerate(moving_rows) for c in moving_inputs[3 * i:3 * i + 3]],
            dtype=torch.long))
        self.n_q = nq
        self.n_muscles, self.max_points = M, P
        self._init_wrapping(spec, body_index)
        point_bodies = [[(m * P + k, body[flat_of[m, k]]) for k in range(P) if valid[m, k]] for m in range(M)]
        self._init_crossings(point_bodies, ancestry, joint_coordinates)

    def _init_crossings(self, point_bodies: list[list[tuple[int, int]]], ancestry: np.ndarray,
                        joint_coordinates: list[list[int]]) -> None:
        """Index tables of the (muscle, joint) pairs where a muscle crosses a joint: some but not
        all of its path points and wrap objects lie on bodies below the joint.

        ``_cross_point``/``_cross_point_pair``: each (point slot m·P + k, pair) entry with the
        point below the pair's joint; ``_cross_wrap``/``_cross_wrap_pair`` the same for wrap
        object slots; ``_term_pair``, ``_term_column`` (j·n_q + k into the joints' motion) and
        ``_term_slot`` (m·n_q + k into dl/dq) one entry per pair and coordinate moving its joint.
        """
        wrap_bodies = [[] for _ in range(self.n_muscles)]
        if self.has_wrapping:
            Wn = self.wrap_slot_object.shape[1]
            for i, m in enumerate(self.wrap_muscles.tolist()):
                for w in range(Wn):
                    if int(self.wrap_slot_object[i, w]) >= 0:
                        wrap_bodies[m].append((i * Wn + w, int(self.wrap_slot_body[i * Wn + w])))
        nq = self.n_q
        tables = {k: [] for k in ("point", "point_pair", "wrap", "wrap_pair", "pair", "column", "slot")}
        n_pairs = 0
        for m in range(self.n_muscles):
            entities = point_bodies[m] + wrap_bodies[m]
            for j in range(ancestry.shape[1]):
                below = [ancestry[b, j] > 0 for _, b in entities]
                if not any(below) or all(below):
                    continue
                for (slot, b), on in zip(point_bodies[m], below):
                    if on:
                        tables["point"].append(slot)
                        tables["point_pair"].append(n_pairs)
                for (slot, b), on in zip(wrap_bodies[m], below[len(point_bodies[m]):]):
                    if on:
                        tables["wrap"].append(slot)
                        tables["wrap_pair"].append(n_pairs)
                for k in joint_coordinates[j]:
                    tables["pair"].append(n_pairs)
                    tables["column"].append(j * nq + k)
                    tables["slot"].append(m * nq + k)
                n_pairs += 1
        self.n_crossings = n_pairs
        for name, values in (("_cross_point", "point"), ("_cross_point_pair", "point_pair"),
                             ("_cross_wrap", "wrap"), ("_cross_wrap_pair", "wrap_pair"),
                             ("_term_pair", "pair"), ("_term_column", "column"), ("_term_slot", "slot")):
            self.register_buffer(name, torch.tensor(tables[values], dtype=torch.long))

    # ---- wrapping --------------------------------------------------------------------------------
    _TABLE = ("kind", "radius", "length", "dimensions", "quadrant", "active", "rotation", "translation")

    def _init_wrapping(self, spec: ModelSpec, body_index: dict[str, int]) -> None:
        """Tables for the muscles with PathWraps. Every (muscle, slot) gets its own copy of its
        wrap object, so the gradient of each muscle's length with respect to the object's frame
        stays separate (moment arms need it per muscle)."""
        objects = list(spec.ground_wrap_objects) + [w for b in spec.bodies for w in b.wrap_objects]
        muscles = [i for i, m in enumerate(spec.muscles) if m.wraps]
        self.register_buffer("wrap_muscles", torch.tensor(muscles, dtype=torch.long))
        self.has_wrapping = bool(muscles)
        if not muscles:
            return
        table = W.WrapObjectTable.from_specs(objects)
        index = {o.name: i for i, o in enumerate(objects)}
        obj, rng, meth = W.path_wrap_tables([spec.muscles[i].wraps for i in muscles], index,
                                            [spec.muscles[i].name for i in muscles])
        Mw, Wn = obj.shape
        used = obj >= 0
        slot = torch.arange(Mw * Wn).reshape(Mw, Wn)
        virtual = obj.clamp(min=0).reshape(-1)                # one object copy per slot
        local = table.take(virtual)
        for name in self._TABLE:
            self.register_buffer(f"_wrap_{name}", getattr(local, name))
        self.register_buffer("wrap_slot_object", torch.where(used, slot, torch.full_like(slot, -1)))
        self.register_buffer("wrap_range", rng)
        self.register_buffer("wrap_method", meth)
        bodies = [body_index[o.frame.body] for o in objects]
        self.register_buffer("wrap_slot_body", torch.tensor(bodies, dtype=torch.long)[virtual])

    def wrap_table(self) -> W.WrapObjectTable:
        return W.WrapObjectTable(*(getattr(self, f"_wrap_{n}") for n in self._TABLE))

    def wrap_frames(self, R: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames in ground of every (wrapping muscle, slot) wrap object copy ``(..., Mw*W, 3, 3)``."""
        return W.wrap_object_frames(R.index_select(-3, self.wrap_slot_body),
                                    p.index_select(-2, self.wrap_slot_body), self.wrap_table())

    def _wrapped_lengths(self, pts, active, obj_R, obj_p) -> torch.Tensor:
        sel = self.wrap_muscles
        return W.wrapped_path(pts.index_select(-3, sel), active.index_select(-2, sel),
                              self.wrap_slot_object, self.wrap_range, self.wrap_table(),
                              obj_R, obj_p, self.wrap_method).length

    def point_locations(self, q: torch.Tensor) -> torch.Tensor:
        """Every path point in its body's frame, ``(..., n_points, 3)`` (moving points follow q)."""
        local = self.point_local.expand(q.shape[:-1] + self.point_local.shape)
        if len(self.moving_rows):
            xyz = self.moving(q)[0].unflatten(-1, (-1, 3))                # (..., n_moving, 3)
            local = local.index_copy(-2, self.moving_rows, apply(self.moving_R, self.moving_p, xyz))
        return local

    def points(self, q: torch.Tensor, R: torch.Tensor, p: torch.Tensor, local: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Path points in ground and which are active.

        Args:
            q: ``(..., n_q)`` coordinates (dependent coordinates already enforced).
            R, p: body poses in ground ``(..., n_bodies, 3, 3)``, ``(..., n_bodies, 3)``.
        Returns:
            points ``(..., n_muscles, P, 3)`` in path order (padding repeats a valid point) and
            active ``(..., n_muscles, P)`` (False for inactive conditional points and padding).
        """
        if local is None:
            local = self.point_locations(q)
        ground = apply(R.index_select(-3, self.point_body), p.index_select(-2, self.point_body), local)
        pts = self._layout(ground)
        active = self.valid.expand(q.shape[:-1] + self.valid.shape)
        if len(self.cond_rows):
            value = q[..., self.cond_coord]
            on = (value >= self.cond_lo) & (value <= self.cond_hi)
            flat = torch.ones(q.shape[:-1] + (self.point_body.shape[0],), dtype=torch.bool,
                              device=q.device)
            flat = flat.index_copy(-1, self.cond_rows, on)
            active = active & flat.index_select(-1, self.layout.flatten()).unflatten(-1, self.layout.shape)
        return pts, active

    def _layout(self, x: torch.Tensor) -> torch.Tensor:
        """Per-point rows ``(..., n_points, C)`` -> padded muscle layout ``(..., M, P, C)``."""
        return x.index_select(-2, self.layout.flatten()).unflatten(-2, self.layout.shape)

    def _previous(self, active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For each point k ``(..., M, P)``: the last active point before it (clamped to 0) and
        whether k is active and has one."""
        idx = torch.where(active, self._arange, torch.full_like(self._arange, -1))
        prev = torch.cummax(idx, dim=-1).values                              # last active <= k
        prev = torch.cat([torch.full_like(prev[..., :1], -1), prev[..., :-1]], dim=-1)
        return prev.clamp(min=0), active & (prev >= 0)

    def _straight(self, pts: torch.Tensor, active: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Straight segments ending at each point: their lengths ``(..., M, P)`` (0 where k is
        inactive or the first active point), unit vectors ``(..., M, P, 3)`` from the previous
        active point (0 there and for a zero-length segment), and the previous point's index."""
        prev, has_prev = self._previous(active)
        start = torch.gather(pts, -2, prev[..., None].expand(pts.shape))
        d = pts - start
        # a zero-length difference has no gradient direction; keep the norm differentiable
        sq = (d * d).sum(-1)
        ok = has_prev & (sq > 0)
        length = torch.where(ok, sq, torch.ones_like(sq)).sqrt()
        unit = torch.where(ok[..., None], d / length[..., None], torch.zeros_like(d))
        return torch.where(ok, length, torch.zeros_like(sq)), unit, prev

    def segments(self, pts: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """Straight segment lengths ``(..., n_muscles, P)``: entry k is the distance from the
        previous active point to point k (0 where k is inactive or the first active point)."""
        return self._straight(pts, active)[0]

    def _lengths(self, pts, active, obj_R=None, obj_p=None) -> torch.Tensor:
        l = self.segments(pts, active).sum(-1)
        if self.has_wrapping:
            l = l.index_copy(-1, self.wrap_muscles, self._wrapped_lengths(pts, active, obj_R, obj_p))
        return l

    def lengths(self, q: torch.Tensor, R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Musculotendon lengths ``(..., n_muscles)`` (metres), wrapping included."""
        pts, active = self.points(q, R, p)
        frames = self.wrap_frames(R, p) if self.has_wrapping else (None, None)
        return self._lengths(pts, active, *frames)

    def straight_gradients(self, pts: torch.Tensor, active: torch.Tensor
                           ) -> tuple[torch.Tensor, torch.Tensor]:
        """Lengths ``(..., M)`` of straight (unwrapped) paths and their gradients with respect to
        the points ``(..., M, P, 3)``: g_k = u_k − u_next at each active point, u_k the unit vector
        of the segment ending at k, u_next that of the segment starting there (0 at the ends and
        at inactive points). A closed form, differentiable once more by one reverse pass."""
        seg, unit, prev = self._straight(pts, active)
        # each segment ending at j starts at prev(j): subtract its unit vector there
        g = unit.scatter_add(-2, prev[..., None].expand(unit.shape), -unit)
        return seg.sum(-1), g

    def _wrapping_gradients(self, pts, active, obj_R, obj_p, create_graph: bool):
        """Lengths ``(..., Mw)`` of the wrapping muscles and their gradients with respect to their
        points ``(..., Mw, P, 3)`` and wrap-object frames ``(..., Mw·W, 3, 3)``, ``(..., Mw·W, 3)``,
        by one reverse pass through the wrap algorithm (with its graph when ``create_graph``)."""
        leaves = [pts.index_select(-3, self.wrap_muscles), obj_R, obj_p]
        if not create_graph:
            leaves = [x.detach().requires_grad_(True) for x in leaves]
        with torch.enable_grad():
            l = W.wrapped_path(leaves[0], active.index_select(-2, self.wrap_muscles),
                               self.wrap_slot_object, self.wrap_range, self.wrap_table(),
                               leaves[1], leaves[2], self.wrap_method).length
            grads = torch.autograd.grad(l.sum(), leaves, create_graph=create_graph, allow_unused=True)
        grads = [torch.zeros_like(x) if gx is None else gx for x, gx in zip(leaves, grads)]
        if not create_graph:
            l, grads = l.detach(), [gx.detach() for gx in grads]
        return l, grads[0], grads[1], grads[2]

    def length_gradients(self, kin, create_graph: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Lengths ``(..., M)`` and their partial derivatives dl/dq ``(..., M, n_q)`` with respect
        to every coordinate (couplers not folded), from the kinematics ``kin`` with Jacobians
        (its joints' motion ``joint_w``, ``joint_v``).

        With g = dl/dx the gradient of a muscle's length with respect to its points (and G_p, G_R
        with respect to its wrap objects' frames), the unit tension's wrench on the bodies below
        a joint it crosses is F = Σ g, N = Σ x × g (+ p_o × G_p + the frames' torque) about
        ground's origin, and dl/dq_k = Σ over those joints of ω_jk·N + v_jk·F, (ω_jk, v_jk) the
        joint's spatial velocity per unit q̇_k; plus g·(dx/dq) of moving points.
        """
        q = kin.q
        local = self.point_locations(q)
        pts, active = self.points(q, kin.R, kin.p, local)
        l, g = self.straight_gradients(pts, active)
        frames = None
        if self.has_wrapping:
            obj_R, obj_p = self.wrap_frames(kin.R, kin.p)
            l_w, g_w, G_R, G_p = self._wrapping_gradients(pts, active, obj_R, obj_p,
                                                          create_graph and pts.requires_grad)
            l = l.index_copy(-1, self.wrap_muscles, l_w)
            g = g.index_copy(-3, self.wrap_muscles, g_w)
            # the frames: dl = G_p·dp + tr(G_Rᵀ dR), dR = [ω]× R: a force G_p at p and a torque
            A = obj_R @ G_R.transpose(-1, -2)
            torque = torch.stack([A[..., 1, 2] - A[..., 2, 1], A[..., 2, 0] - A[..., 0, 2],
                                  A[..., 0, 1] - A[..., 1, 0]], -1)
            frames = torch.cat([G_p, cross(obj_p, G_p) + torque], -1)           # (..., Mw*W, 6)
        wrench = torch.cat([g, cross(pts, g)], -1).flatten(-3, -2)            # (..., M*P, 6)
        FN = wrench.new_zeros(wrench.shape[:-2] + (self.n_crossings, 6))
        FN = FN.index_add(-2, self._cross_point_pair, wrench.index_select(-2, self._cross_point))
        if frames is not None:
            FN = FN.index_add(-2, self._cross_wrap_pair, frames.index_select(-2, self._cross_wrap))
        # each joint's spatial velocity per coordinate, (linear at the origin, angular)
        motion = torch.cat([kin.joint_v, kin.joint_w], -2)                    # (..., nj, 6, n_q)
        motion = motion.transpose(-2, -1).flatten(-3, -2).index_select(-2, self._term_column)
        terms = (motion * FN.index_select(-2, self._term_pair)).sum(-1)      # (..., n_terms)
        M = self.n_muscles
        dl = terms.new_zeros(terms.shape[:-1] + (M * self.n_q,)).index_add(-1, self._term_slot, terms)
        dl = dl.unflatten(-1, (M, self.n_q))
        if len(self.moving_rows):
            d = self.moving(q, order=1)[1].unflatten(-1, (-1, 3))             # (..., n_mov, 3 axes)
            Rb = matmul(kin.R.index_select(-3, self.point_body[self.moving_rows]), self.moving_R)
            dx = Rb * d[..., None, :]                                         # columns: axis motion
            gm = g.flatten(-3, -2).index_select(-2, self.moving_slot)         # (..., n_mov, 3)
            contrib = (gm[..., :, None] * dx).sum(-2).flatten(-2)             # (..., n_mov*3)
            extra = dl.new_zeros(dl.shape[:-2] + (M * (self.n_q + 1),))
            extra = extra.index_add(-1, self.moving_column, contrib)
            dl = dl + extra.unflatten(-1, (M, self.n_q + 1))[..., :self.n_q]
        return l, dl
