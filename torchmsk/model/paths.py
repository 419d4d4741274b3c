"""Muscle paths: where every path point is, which are active, and how long each path is.

All muscles at once: path points are packed into one flat table at construction, muscle by muscle
in path order (fixed and conditional points as body-frame locations, moving points as functions of
coordinates). A frame's lengths are one gather of each point's previous active point, one
difference and one norm — no Python loop over muscles or frames; the frames are the innermost
dimension (batch-last), so every gather over points moves whole rows. Wrapping over cylinders,
spheres and ellipsoids is applied for the muscles that have PathWraps (see
:mod:`torchmsk.model.wrap`), in the padded ``(muscle, P points)`` layout it takes.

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

import contextlib

import numpy as np
import torch
from torch import nn

from . import wrap as W
from .functions import FunctionBank
from .kinematics import apply, cross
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
        # straight segments on the flat point list: each point's muscle, and the points before it
        # in its path back to the nearest one that is always active (conditional points may be off)
        conditional = set(cond_rows)
        muscle_of, chains = [], []
        for m, muscle in enumerate(muscles):
            rows = [int(flat_of[m, k]) for k in range(len(muscle.path))]
            for k, row in enumerate(rows):
                muscle_of.append(m)
                chain = []
                for before in reversed(rows[:k]):
                    chain.append(before)
                    if before not in conditional:
                        break
                chains.append(chain)
        C = max([len(c) for c in chains], default=1) or 1
        self.register_buffer("point_muscle", torch.tensor(muscle_of, dtype=torch.long))
        # the points grouped by body: (body, first, end) blocks of the body-sorted order
        order = np.argsort(np.asarray(body, dtype=np.int64), kind="stable")
        sorted_body = np.asarray(body, dtype=np.int64)[order]
        self._body_blocks = [(int(b), int(np.searchsorted(sorted_body, b)),
                              int(np.searchsorted(sorted_body, b, side="right"))) for b in np.unique(sorted_body)]
        self.register_buffer("_local_by_body", self.point_local[torch.as_tensor(order, dtype=torch.long)])
        self.register_buffer("_from_body_order", torch.as_tensor(np.argsort(order), dtype=torch.long))
        self.register_buffer("_before", torch.tensor([c + [-1] * (C - len(c)) for c in chains],
                                                     dtype=torch.long).reshape(-1, C))
        row_to_mk = {int(flat_of[m, k]): (m, k) for m in range(M) for k in range(P) if valid[m, k]}
        nq = len(coordinate_index)
        # each moving point's axes driven by a coordinate: the axis (3 i + a) and its place
        # m·n_q + c in the (muscle, coordinate) table
        driven = [(3 * i + a, row_to_mk[r][0] * nq + c) for i, r in enumerate(moving_rows)
                  for a, c in enumerate(moving_inputs[3 * i:3 * i + 3]) if c >= 0]
        self.register_buffer("moving_axis", torch.tensor([a for a, _ in driven], dtype=torch.long))
        self.register_buffer("moving_slot", torch.tensor([c for _, c in driven], dtype=torch.long))
        self.n_q = nq
        self.n_muscles, self.max_points = M, P
        self._init_wrapping(spec, body_index)
        point_bodies = [[(int(flat_of[m, k]), body[flat_of[m, k]]) for k in range(P) if valid[m, k]]
                        for m in range(M)]
        self._init_crossings(point_bodies, ancestry, joint_coordinates)

    def _init_crossings(self, point_bodies: list[list[tuple[int, int]]], ancestry: np.ndarray,
                        joint_coordinates: list[list[int]]) -> None:
        """Index tables of the (muscle, joint) pairs where a muscle crosses a joint: some but not
        all of its path points and wrap objects lie on bodies below the joint.

        ``_cross_point``/``_cross_point_pair``: each (point row, pair) entry with the
        point below the pair's joint; ``_cross_wrap``/``_cross_wrap_pair`` the same for wrap
        object slots; ``_term_pair``, ``_term_motion`` (rows j·6·n_q + c·n_q + k, c = 0..5, of the
        joints' spatial motion) and ``_term_slot`` (m·n_q + k into dl/dq) one entry per pair and
        coordinate moving its joint.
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
                    tables["column"].extend(j * 6 * nq + c * nq + k for c in range(6))
                    tables["slot"].append(m * nq + k)
                n_pairs += 1
        self.n_crossings = n_pairs
        for name, values in (("_cross_point", "point"), ("_cross_point_pair", "point_pair"),
                             ("_cross_wrap", "wrap"), ("_cross_wrap_pair", "wrap_pair"),
                             ("_term_pair", "pair"), ("_term_motion", "column"), ("_term_slot", "slot")):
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
        # the wrapping muscles' valid points: their rows in the flat list, their slots in the layout
        P = self.max_points
        slots = [(i * P + k) for i in range(len(muscles)) for k in range(P) if bool(self.valid[muscles[i], k])]
        self.register_buffer("_wrap_point_slot", torch.tensor(slots, dtype=torch.long))
        self.register_buffer("_wrap_point_row", self.layout[self.wrap_muscles].flatten()[self._wrap_point_slot])

    def wrap_table(self) -> W.WrapObjectTable:
        return W.WrapObjectTable(*(getattr(self, f"_wrap_{n}") for n in self._TABLE))

    def wrap_frames(self, R: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames in ground of every (wrapping muscle, slot) wrap object copy ``(..., Mw*W, 3, 3)``."""
        return W.wrap_object_frames(R.index_select(-3, self.wrap_slot_body),
                                    p.index_select(-2, self.wrap_slot_body), self.wrap_table())

    # The hot paths below work batch-last: every per-point quantity is (n_points, components, B)
    # with the B = prod(leading dims) frames innermost, so that each gather or scatter over points
    # moves whole contiguous rows and each sum over components adds rows.
    @staticmethod
    def _frames_last(q: torch.Tensor, R: torch.Tensor, p: torch.Tensor):
        """``q (..., n_q)``, ``R (..., nb, 3, 3)``, ``p (..., nb, 3)`` -> ``q (B, n_q)``,
        ``R (nb, 3, 3, B)``, ``p (nb, 3, B)``."""
        B = q[..., 0].numel()
        return (q.reshape(B, q.shape[-1]), R.reshape((B,) + R.shape[-3:]).movedim(0, -1).contiguous(),
                p.reshape((B,) + p.shape[-2:]).movedim(0, -1).contiguous())

    def _flat_points(self, q: torch.Tensor, R: torch.Tensor, p: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """Every path point in ground ``(n_points, 3, B)`` (muscle by muscle, in path order) and
        whether it is active ``(n_points, B)`` (False for inactive conditional points), from
        batch-last ``q, R, p`` (:meth:`_frames_last`). The fixed locations are moved body by body
        (one product of the body's points ``(k, 3)`` with its rotation ``(3, 3·B)``: no per-point
        copy of the rotations)."""
        B = q.shape[0]
        Rt = R.transpose(1, 2).reshape(R.shape[0], 3, 3 * B)                  # rows: R's columns
        x = torch.cat([(self._local_by_body[start:end] @ Rt[b]).view(end - start, 3, B) + p[b]
                       for b, start, end in self._body_blocks] or [R.new_zeros(0, 3, B)], 0)
        x = x.index_select(0, self._from_body_order)
        if len(self.moving_rows):
            xyz = self.moving(q)[0].unflatten(-1, (-1, 3))                     # (B, n_mov, 3)
            local = apply(self.moving_R, self.moving_p, xyz).movedim(0, -1)    # (n_mov, 3, B)
            body = self.point_body[self.moving_rows]
            xm = (R.index_select(0, body) * local[:, None]).sum(2) + p.index_select(0, body)
            x = x.index_copy(0, self.moving_rows, xm)
        active = torch.ones(self.point_body.shape + q.shape[:1], dtype=torch.bool, device=q.device)
        if len(self.cond_rows):
            value = q.index_select(-1, self.cond_coord).t()                    # (n_cond, B)
            on = (value >= self.cond_lo[:, None]) & (value <= self.cond_hi[:, None])
            active = active.index_copy(0, self.cond_rows, on)
        return x, active

    def points(self, q: torch.Tensor, R: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Path points in ground and which are active, muscle by muscle.

        Args:
            q: ``(..., n_q)`` coordinates (dependent coordinates already enforced).
            R, p: body poses in ground ``(..., n_bodies, 3, 3)``, ``(..., n_bodies, 3)``.
        Returns:
            points ``(..., n_muscles, P, 3)`` in path order (padding repeats a valid point) and
            active ``(..., n_muscles, P)`` (False for inactive conditional points and padding).
        """
        x, active = self._flat_points(*self._frames_last(q, R, p))
        lead = q.shape[:-1]
        x = self._layout(x.movedim(-1, 0)).reshape(lead + self.layout.shape + (3,))
        active = self._layout(active.t()[..., None])[..., 0].reshape(lead + self.layout.shape)
        return x, active & self.valid

    def _layout(self, x: torch.Tensor) -> torch.Tensor:
        """Per-point rows ``(..., n_points, C)`` -> padded muscle layout ``(..., M, P, C)``."""
        return x.index_select(-2, self.layout.flatten()).unflatten(-2, self.layout.shape)

    def _wrapping_layout(self, x: torch.Tensor, active: torch.Tensor, lead: tuple
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """The wrapping muscles' points ``(..., Mw, P, 3)`` and active ``(..., Mw, P)`` (leading
        dims ``lead``) from batch-last ``x (n_points, 3, B)``, ``active (n_points, B)``."""
        rows = self.layout.index_select(0, self.wrap_muscles)
        pts = x.index_select(0, rows.flatten()).movedim(-1, 0).reshape(lead + rows.shape + (3,))
        on = active.index_select(0, rows.flatten()).t().reshape(lead + rows.shape)
        return pts, on & self.valid.index_select(0, self.wrap_muscles)

    def _previous(self, active: torch.Tensor) -> torch.Tensor:
        """The nearest active point before each point in its path ``(n_points, B)`` (-1: none)."""
        before = self._before
        if not len(self.cond_rows):                 # every point active: the one before
            return before[:, :1].expand(active.shape)
        prev = torch.full_like(before[:, :1], -1).expand(active.shape)
        for i in reversed(range(before.shape[1])):  # nearest last
            b = before[:, i]
            on = (b >= 0)[:, None] & active.index_select(0, b.clamp(min=0))
            prev = torch.where(on, b[:, None], prev)
        return prev

    def _straight(self, x: torch.Tensor, active: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The straight segment ending at each point of ``x (n_points, 3, B)``: its length
        ``(n_points, B)`` (0 where the point is inactive or its path's first active point), its
        unit vector ``(n_points, 3, B)`` from the previous active point (0 there and for a
        zero-length segment), and the index of that previous point (clamped to 0)."""
        prev = self._previous(active)
        has_prev = active & (prev >= 0)
        prev = prev.clamp(min=0)
        start = torch.gather(x, 0, prev[:, None].expand(x.shape))
        d = x - start
        # a zero-length difference has no gradient direction; keep the norm differentiable
        sq = (d * d).sum(1)
        ok = has_prev & (sq > 0)
        length = torch.where(ok, sq, torch.ones_like(sq)).sqrt()
        unit = torch.where(ok[:, None], d / length[:, None], torch.zeros_like(d))
        return torch.where(ok, length, torch.zeros_like(sq)), unit, prev

    def _muscle_sum(self, seg: torch.Tensor) -> torch.Tensor:
        """Per-point values ``(n_points, B)`` summed per muscle ``(M, B)``."""
        return seg.new_zeros((self.n_muscles,) + seg.shape[1:]).index_add(0, self.point_muscle, seg)

    def straight_gradients(self, x: torch.Tensor, active: torch.Tensor
                           ) -> tuple[torch.Tensor, torch.Tensor]:
        """Lengths ``(M, B)`` of the straight (unwrapped) paths through the points ``x
        (n_points, 3, B)`` (active ``(n_points, B)``, see :meth:`_flat_points`) and their gradients
        with respect to the points ``(n_points, 3, B)``: g_k = u_k − u_next at each active point,
        u_k the unit vector of the segment ending at k, u_next that of the segment starting there
        (0 at the ends and at inactive points). A closed form, differentiable once more by one
        reverse pass."""
        seg, unit, prev = self._straight(x, active)
        # each segment ending at j starts at prev(j): subtract its unit vector there
        g = unit.scatter_add(0, prev[:, None].expand(unit.shape), -unit)
        return self._muscle_sum(seg), g

    def lengths(self, q: torch.Tensor, R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Musculotendon lengths ``(..., n_muscles)`` (metres), wrapping included."""
        x, active = self._flat_points(*self._frames_last(q, R, p))
        l = self._muscle_sum(self._straight(x, active)[0]).t().reshape(q.shape[:-1] + (self.n_muscles,))
        if self.has_wrapping:
            pts, on = self._wrapping_layout(x, active, q.shape[:-1])
            wrapped = W.wrapped_path(pts, on, self.wrap_slot_object, self.wrap_range, self.wrap_table(),
                                     *self.wrap_frames(R, p), self.wrap_method).length
            l = l.index_copy(-1, self.wrap_muscles, wrapped)
        return l

    def _wrapping_gradients(self, x, active, obj_R, obj_p, lead: tuple, create_graph: bool):
        """Lengths ``(Mw, B)`` of the wrapping muscles and their gradients with respect to their
        valid points ``(n, 3, B)`` (rows ``_wrap_point_row`` of the flat list) and to their wrap
        objects' frames ``(..., Mw·W, 3, 3)``, ``(..., Mw·W, 3)``, by one reverse pass through the
        wrap algorithm (keeping its graph with ``create_graph``)."""
        pts, on = self._wrapping_layout(x, active, lead)
        leaves = [pts, obj_R, obj_p]
        if not create_graph:
            leaves = [t.detach().requires_grad_(True) for t in leaves]
        # without create_graph the cylinders' tangency loop needs no tape (one replay backward)
        order = contextlib.nullcontext() if create_graph else W.first_order_gradients()
        with torch.enable_grad(), order:
            l = W.wrapped_path(leaves[0], on, self.wrap_slot_object, self.wrap_range, self.wrap_table(),
                               leaves[1], leaves[2], self.wrap_method).length
            grads = torch.autograd.grad(l.sum(), leaves, create_graph=create_graph, allow_unused=True)
        grads = [torch.zeros_like(t) if gt is None else gt for t, gt in zip(leaves, grads)]
        if not create_graph:
            l, grads = l.detach(), [gt.detach() for gt in grads]
        B = x.shape[-1]
        g = grads[0].reshape(B, -1, 3).index_select(1, self._wrap_point_slot).movedim(0, -1)
        return l.reshape(B, -1).t(), g, grads[1], grads[2]

    def length_gradients(self, kin, create_graph: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Lengths ``(..., M)`` and their partial derivatives dl/dq ``(..., M, n_q)`` with respect
        to every coordinate (couplers not folded), from the kinematics ``kin`` with the joints'
        motion ``joint_w``, ``joint_v`` (``Model.kinematics(q, jacobians=True or "joints")``);
        see :meth:`length_gradients_frames_last`."""
        l, dl = self.length_gradients_frames_last(kin, create_graph)
        return l, dl.movedim(-1, 0).reshape(kin.q.shape[:-1] + dl.shape[:2])

    def length_gradients_frames_last(self, kin, create_graph: bool = False
                                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """Lengths ``(..., M)`` and dl/dq frames last, ``(M, n_q, B)`` (B the frames of ``kin``'s
        leading dims, flattened), as :meth:`length_gradients` computes them.

        With g = dl/dx the gradient of a muscle's length with respect to its points (and G_p, G_R
        with respect to its wrap objects' frames), the unit tension's wrench on the bodies below
        a joint it crosses is F = Σ g, N = Σ x × g (+ p_o × G_p + the frames' torque) about
        ground's origin, and dl/dq_k = Σ over those joints of ω_jk·N + v_jk·F, (ω_jk, v_jk) the
        joint's spatial velocity per unit q̇_k; plus g·(dx/dq) of moving points.
        """
        lead = kin.q.shape[:-1]
        q, R, p = self._frames_last(kin.q, kin.R, kin.p)
        B = q.shape[0]
        x, active = self._flat_points(q, R, p)                                  # (n, 3, B)
        l, g = self.straight_gradients(x, active)                               # (M, B), (n, 3, B)
        frames = None
        if self.has_wrapping:
            obj_R, obj_p = self.wrap_frames(kin.R, kin.p)
            l_w, g_w, G_R, G_p = self._wrapping_gradients(x, active, obj_R, obj_p, lead,
                                                          create_graph and x.requires_grad)
            l = l.index_copy(0, self.wrap_muscles, l_w)
            g = g.index_copy(0, self._wrap_point_row, g_w)
            # the frames: dl = G_p·dp + tr(G_Rᵀ dR), dR = [ω]× R: a force G_p at p and a torque
            A = obj_R @ G_R.transpose(-1, -2)
            torque = torch.stack([A[..., 1, 2] - A[..., 2, 1], A[..., 2, 0] - A[..., 0, 2],
                                  A[..., 0, 1] - A[..., 1, 0]], -1)
            frames = torch.cat([G_p, cross(obj_p, G_p) + torque], -1)
            frames = frames.reshape((B,) + frames.shape[-2:]).movedim(0, -1)    # (Mw*W, 6, B)
        wrench = torch.cat([g, cross(x, g, dim=1)], 1)                          # (n, 6, B): F; N
        FN = wrench.new_zeros((self.n_crossings,) + wrench.shape[1:])
        FN = FN.index_add(0, self._cross_point_pair, wrench.index_select(0, self._cross_point))
        if frames is not None:
            FN = FN.index_add(0, self._cross_wrap_pair, frames.index_select(0, self._cross_wrap))
        # each crossed joint's spatial velocity per unit speed of each coordinate moving it
        # (linear at the origin; angular), rows of the joints' motion (nj·3·n_q, B)
        nq, M = self.n_q, self.n_muscles
        motion = torch.cat([kin.joint_v, kin.joint_w], -2).reshape(B, -1).t().contiguous()
        motion = motion.index_select(0, self._term_motion).unflatten(0, (-1, 6))  # (n_terms, 6, B)
        terms = (motion * FN.index_select(0, self._term_pair)).sum(1)          # (n_terms, B)
        dl = terms.new_zeros((M * nq, B)).index_add(0, self._term_slot, terms)
        if len(self.moving_rows):
            d = self.moving(q, order=1)[1].t().unflatten(0, (-1, 3))          # (n_mov, 3 axes, B)
            Rb = R.index_select(0, self.point_body[self.moving_rows])          # (n_mov, 3, 3, B)
            axes = torch.einsum("icjb,ija->icab", Rb, self.moving_R)
            gm = g.index_select(0, self.moving_rows)                           # (n_mov, 3, B)
            contrib = ((gm[:, :, None] * axes).sum(1) * d).flatten(0, 1)       # (n_mov·3, B)
            dl = dl.index_add(0, self.moving_slot, contrib.index_select(0, self.moving_axis))
        return l.t().reshape(lead + (M,)), dl.view(M, nq, B)
