"""The numeric model: an ``nn.Module`` built once from a parsed ``.osim`` file.

:class:`Model` holds the model's constants as buffers (so ``model.to(device, dtype)`` moves them)
and computes, batched over leading dims and differentiably:

- :meth:`Model.body_poses` — every body's rotation and origin in ground (forward kinematics);
- :meth:`Model.markers`, :meth:`Model.body_coms`, :meth:`Model.center_of_mass`;
- :meth:`Model.muscle_lengths` and :meth:`Model.moment_arms` (r = -dl_MT/dq, OpenSim's sign).

Joints of every type are OpenSim ``SpatialTransform``s: rotations about three axes in succession
(each axis in the frame left by the previous rotations), then translations along three axes of the
parent frame, each axis driven by a function of one coordinate. The tree is flattened once into
depth levels, so forward kinematics loops over tree depth (about 6), never over bodies or frames.
Dependent coordinates of ``CoordinateCouplerConstraint``s always follow their independent ones.
"""
from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..errors import MotionError
from .functions import FunctionBank
from .kinematics import apply, compose, cross, matmul, rotate, skew
from .muscle_geometry import MuscleGeometry
from .osim import read_osim
from .paths import MusclePaths
from .spec import ModelSpec
from .tree import coupler_order, tree_levels

__all__ = ["Model", "Kinematics", "load_model"]


@dataclass
class Kinematics:
    """The result of :meth:`Model.kinematics` (see there for shapes).

    With Jacobians it also carries every joint's motion per unit coordinate speed, unfolded (the
    partial derivatives with respect to every coordinate, dependent ones included), as a spatial
    velocity in ground: ``joint_w (..., n_joints, 3, n_q)`` the angular velocity of the joint's
    child frame relative to its parent frame and ``joint_v (..., n_joints, 3, n_q)`` the linear
    velocity of the point of that child frame at ground's origin. A body's Jacobians are their
    sums over the joints above it; moment arms project muscle wrenches on them
    (:meth:`Model.moment_arms`).
    """
    q: torch.Tensor
    R: torch.Tensor
    p: torch.Tensor
    Jw: torch.Tensor | None = None
    Jv: torch.Tensor | None = None
    joint_w: torch.Tensor | None = None
    joint_v: torch.Tensor | None = None


class Model(MuscleGeometry, nn.Module):
    """A musculoskeletal model (OpenSim's bodies, joints, coordinates, muscles) in torch.

    Build it with :func:`load_model`. Index conventions: bodies are ``["ground", *BodySet]`` (so
    ``body_poses(q)[0][..., 0]`` is the identity), coordinates in OpenSim's CoordinateSet order,
    muscles in ForceSet order. Buffers are float64; ``model.float()`` gives a float32 model.
    """

    def __init__(self, spec: ModelSpec):
        super().__init__()
        self.spec = spec
        self.body_names = ["ground"] + [b.name for b in spec.bodies]
        self.coordinate_names = [c.name for c in spec.coordinates]
        self.joint_names = [j.name for j in spec.joints]
        self.muscle_names = [m.name for m in spec.muscles]
        self.marker_names = [m.name for m in spec.markers]
        self.body_index = {n: i for i, n in enumerate(self.body_names)}
        self.coordinate_index = {n: i for i, n in enumerate(self.coordinate_names)}
        self.n_q = len(self.coordinate_names)
        f64 = torch.float64

        # -- joints: the six axes of each, their functions, and the fixed offset frames --------
        nj = len(spec.joints)
        funcs, inputs, axes = [], [], np.zeros((nj, 6, 3))
        parent_R, parent_p = np.zeros((nj, 3, 3)), np.zeros((nj, 3))
        child_R, child_p = np.zeros((nj, 3, 3)), np.zeros((nj, 3))
        parent_body, child_body = [], []
        for j, joint in enumerate(spec.joints):
            for k, ax in enumerate(joint.axes):
                axes[j, k] = ax.axis
                funcs.append(ax.function)
                inputs.append(-1 if ax.coordinate is None else self.coordinate_index[ax.coordinate])
            parent_R[j], parent_p[j] = joint.parent.R, joint.parent.p
            # child body in the joint's child frame M: inverse of the child frame's offset
            child_R[j] = joint.child.R.T
            child_p[j] = -joint.child.R.T @ joint.child.p
            parent_body.append(self.body_index[joint.parent.body])
            child_body.append(self.body_index[joint.child.body])
        self.joint_functions = FunctionBank(funcs, inputs)
        # column of each rotation / translation axis in the flattened (joint, coordinate) Jacobian;
        # axes without a coordinate go to a dummy column n_q of their joint
        cols = [[j * (self.n_q + 1) + (self.n_q if inputs[6 * j + k] < 0 else inputs[6 * j + k])
                 for k in range(6)] for j in range(nj)]
        self.register_buffer("_rot_column", torch.tensor([c for row in cols for c in row[:3]],
                                                         dtype=torch.long).reshape(-1))
        self.register_buffer("_lin_column", torch.tensor([c for row in cols for c in row[3:]],
                                                         dtype=torch.long).reshape(-1))
        self.register_buffer("_axis_column", torch.tensor([c for row in cols for c in row],
                                                          dtype=torch.long).reshape(-1))
        # the axes that move with a coordinate, for point Jacobians straight from the axes
        # (:meth:`point_kinematics`): their joint, slot (0-2 rotation, 3-5 translation), coordinate
        moving = [(j, k, inputs[6 * j + k]) for j in range(nj) for k in range(6) if inputs[6 * j + k] >= 0]
        for name, col in (("_axis_joint", 0), ("_axis_slot", 1), ("_axis_coordinate", 2)):
            self.register_buffer(name, torch.tensor([m[col] for m in moving], dtype=torch.long))
        self.register_buffer("joint_axes", torch.tensor(axes, dtype=f64))
        # Rodrigues' constant parts for the three rotation axes of every joint: K = [a]x and K^2
        K = skew(self.joint_axes[:, :3])                                    # (nj, 3, 3, 3)
        self.register_buffer("_axis_K", K)
        self.register_buffer("_axis_KK", K @ K)
        self.register_buffer("_eye3", torch.eye(3, dtype=f64))
        self.register_buffer("parent_R", torch.tensor(parent_R, dtype=f64))
        self.register_buffer("parent_p", torch.tensor(parent_p, dtype=f64))
        self.register_buffer("child_R", torch.tensor(child_R, dtype=f64))
        self.register_buffer("child_p", torch.tensor(child_p, dtype=f64))
        self.register_buffer("joint_parent", torch.tensor(parent_body, dtype=torch.long))
        self.register_buffer("joint_child", torch.tensor(child_body, dtype=torch.long))
        self._levels = tree_levels(spec, self.body_names, parent_body, child_body)
        # Per level: the joints, and where each joint's parent body sits in the previous level's
        # output (level -1 is ground alone). Levels are computed as separate tensors and joined
        # once at the end, in body order (no scattered writes into a full-size tensor per level).
        position = {0: 0}
        order = [0]
        for d, level in enumerate(self._levels):
            self.register_buffer(f"_level{d}", torch.tensor(level, dtype=torch.long))
            self.register_buffer(f"_lpar{d}", torch.tensor([position[parent_body[j]] for j in level],
                                                           dtype=torch.long))
            for k, j in enumerate(level):
                position[child_body[j]] = k
            order += [child_body[j] for j in level]
        self.register_buffer("_joints_by_level", torch.tensor([j for level in self._levels for j in level],
                                                              dtype=torch.long))
        rank = {b: i for i, b in enumerate(order)}
        self.register_buffer("_body_order", torch.tensor([rank[b] for b in range(len(order))],
                                                         dtype=torch.long))
        # ancestry: ancestry[b, j] = 1 when joint j lies on the path from ground to body b. Sums
        # along paths (velocities, Jacobians) are then one product with it, and subtree sums
        # (wrenches) one product with its transpose: no loop over the tree.
        anc = np.zeros((len(self.body_names), nj))
        joint_of = {c: j for j, c in enumerate(child_body)}
        for b in range(1, len(self.body_names)):
            x = b
            while x != 0:
                j = joint_of[x]
                anc[b, j] = 1.0
                x = parent_body[j]
        self.register_buffer("ancestry", torch.tensor(anc, dtype=f64))

        # -- coupled coordinates -----------------------------------------------------------------
        order = coupler_order(spec)
        self.couplers = FunctionBank([spec.couplers[i].function for i in order],
                                     [self.coordinate_index[spec.couplers[i].independent] for i in order])
        self.register_buffer("coupler_dependent", torch.tensor(
            [self.coordinate_index[spec.couplers[i].dependent] for i in order], dtype=torch.long))
        self.register_buffer("coupler_independent", torch.tensor(
            [self.coordinate_index[spec.couplers[i].independent] for i in order], dtype=torch.long))
        self.register_buffer("coupler_scale", torch.tensor(
            [spec.couplers[i].scale_factor for i in order], dtype=f64))
        self._coupler_chained = len({c.independent for c in spec.couplers}
                                    & {c.dependent for c in spec.couplers}) > 0

        # -- coordinates --------------------------------------------------------------------------
        c = spec.coordinates
        self.register_buffer("default_q", torch.tensor([x.default_value for x in c], dtype=f64))
        self.register_buffer("range_lo", torch.tensor([x.range[0] for x in c], dtype=f64))
        self.register_buffer("range_hi", torch.tensor([x.range[1] for x in c], dtype=f64))
        self.register_buffer("locked", torch.tensor([x.locked for x in c], dtype=torch.bool))
        self.register_buffer("clamped", torch.tensor([x.clamped for x in c], dtype=torch.bool))
        dependent = np.zeros(self.n_q, dtype=bool)
        dependent[[self.coordinate_index[cp.dependent] for cp in spec.couplers]] = True
        self.register_buffer("dependent", torch.tensor(dependent))

        # -- inertia ------------------------------------------------------------------------------
        mass = [0.0] + [b.mass for b in spec.bodies]
        com = [(0.0, 0.0, 0.0)] + [b.mass_center for b in spec.bodies]
        inertia = np.zeros((len(mass), 3, 3))
        for i, b in enumerate(spec.bodies, start=1):
            xx, yy, zz, xy, xz, yz = b.inertia
            inertia[i] = [[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]
        self.register_buffer("body_mass", torch.tensor(mass, dtype=f64))
        self.register_buffer("body_com", torch.tensor(com, dtype=f64))
        self.register_buffer("body_inertia", torch.tensor(inertia, dtype=f64))
        self.register_buffer("gravity", torch.tensor(spec.gravity, dtype=f64))

        # -- markers --------------------------------------------------------------------------------
        self.register_buffer("marker_body", torch.tensor(
            [self.body_index[m.frame.body] for m in spec.markers], dtype=torch.long))
        self.register_buffer("marker_local", torch.tensor(
            np.array([m.frame.R @ np.asarray(m.location) + m.frame.p for m in spec.markers]).reshape(-1, 3),
            dtype=f64))

        joint_coordinates = [sorted({i for i in inputs[6 * j:6 * j + 6] if i >= 0}) for j in range(nj)]
        self.paths = MusclePaths(spec, self.body_index, self.coordinate_index, anc, joint_coordinates)

    @property
    def levels(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per tree depth: (joint indices, index of each joint's parent in the previous level)."""
        return [(getattr(self, f"_level{d}"), getattr(self, f"_lpar{d}")) for d in range(len(self._levels))]

    def join_levels(self, per_level: list[torch.Tensor], dim: int) -> torch.Tensor:
        """Concatenate per-level body tensors (ground first) along ``dim`` into body order."""
        return torch.cat(per_level, dim).index_select(dim, self._body_order)

    @property
    def dtype(self) -> torch.dtype:
        return self.joint_axes.dtype

    @property
    def device(self) -> torch.device:
        return self.joint_axes.device

    # ---- coordinates ------------------------------------------------------------------------------
    def check_q(self, q: torch.Tensor, name: str = "q") -> None:
        if not isinstance(q, torch.Tensor):
            raise MotionError(f"{name} must be a tensor of shape (..., {self.n_q})")
        if q.shape[-1:] != (self.n_q,):
            raise MotionError(f"{name} has shape {tuple(q.shape)}; model {self.spec.name!r} has "
                              f"{self.n_q} coordinates, so the last dim must be {self.n_q}")

    def enforce_couplers(self, q: torch.Tensor) -> torch.Tensor:
        """``q`` with every coupled (dependent) coordinate set from its independent one."""
        if len(self.coupler_dependent) == 0:
            return q
        if not self._coupler_chained:
            values = self.couplers(q)[0] * self.coupler_scale
            return q.index_copy(-1, self.coupler_dependent, values)
        for i in range(len(self.coupler_dependent)):  # chained couplers: in dependency order
            value = self.couplers(q)[0][..., i:i + 1] * self.coupler_scale[i]
            q = q.index_copy(-1, self.coupler_dependent[i:i + 1], value)
        return q

    def default_pose(self) -> torch.Tensor:
        """The model's default coordinates ``(n_q,)``, couplers enforced."""
        return self.enforce_couplers(self.default_q.clone())

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        """Clamp ``clamped`` coordinates into their ranges (as OpenSim does when setting values)."""
        lo = torch.where(self.clamped, self.range_lo, torch.full_like(self.range_lo, -torch.inf))
        hi = torch.where(self.clamped, self.range_hi, torch.full_like(self.range_hi, torch.inf))
        return torch.maximum(torch.minimum(q, hi), lo)

    # ---- kinematics ---------------------------------------------------------------------------------
    def joint_rotations(self, angles: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every joint's successive body-fixed rotations by ``angles (..., nj, 3)`` about its three
        rotation axes: ``R1``, ``R1 R2`` and ``R1 R2 R3`` ``(..., nj, 3, 3)`` (Rodrigues)."""
        s = torch.sin(angles)[..., None, None]
        c = torch.cos(angles)[..., None, None]
        Rk = self._eye3 + s * self._axis_K + (1.0 - c) * self._axis_KK      # (..., nj, 3, 3, 3)
        R1 = Rk[..., 0, :, :]
        R12 = R1 @ Rk[..., 1, :, :]
        return R1, R12, R12 @ Rk[..., 2, :, :]

    def _joint_motion(self, q: torch.Tensor, jacobians: bool):
        """Per-joint transform F->M pieces: rotation, translation and (optionally) the joint's
        angular and linear velocity per unit coordinate speed, expressed in F."""
        vals = self.joint_functions(q, order=1 if jacobians else 0)
        v = vals[0].unflatten(-1, (-1, 6))                                  # (..., nj, 6)
        a = self.joint_axes                                                 # (nj, 6, 3)
        R1, R12, R = self.joint_rotations(v[..., :3])
        t = (v[..., 3:, None] * a[:, 3:]).sum(-2)                            # in F
        if not jacobians:
            return R, t, None, None
        dv = vals[1].unflatten(-1, (-1, 6))
        # body-fixed successive rotations: axis k is seen in F through the earlier rotations
        w_axes = torch.stack([a[:, 0].expand(R1.shape[:-1]), rotate(R1, a[:, 1]), rotate(R12, a[:, 2])], -1)
        w = w_axes * dv[..., None, :3]                                      # (..., nj, 3, 3 axes)
        lin = a[:, 3:].transpose(-1, -2) * dv[..., None, 3:]                # (..., nj, 3, 3 axes)
        return R, t, w, lin

    def _scatter_axes(self, x: torch.Tensor, column: torch.Tensor) -> torch.Tensor:
        """(..., nj, 3, A axes) per-axis columns -> (..., nj, 3, n_q) per-coordinate columns."""
        nj = len(self.joint_names)
        flat = x.transpose(-3, -2).reshape(x.shape[:-3] + (3, nj * x.shape[-1]))   # (..., 3, nj*A)
        out = x.new_zeros(x.shape[:-3] + (3, nj * (self.n_q + 1)))
        out = out.index_add(-1, column, flat)
        return out.unflatten(-1, (nj, self.n_q + 1))[..., :self.n_q].transpose(-3, -2)

    def kinematics(self, q: torch.Tensor, *, jacobians: bool | str = False, couplers: bool = True,
                   fold: bool = True) -> "Kinematics":
        """Forward kinematics, optionally with every body's Jacobian.

        Args:
            q: ``(..., n_q)`` coordinates (rad, m) in the model's order.
            jacobians: also compute ``Jw``/``Jv`` (and the joints' motion); ``"joints"``: only the
                joints' motion ``joint_w``/``joint_v`` (what :meth:`moment_arms` needs; cheaper).
            couplers: enforce CoordinateCouplerConstraints first (leave True unless ``q`` already
                satisfies them).
            fold: fold the dependent coordinates' Jacobian columns into their independent ones
                (False leaves the partial derivatives with respect to every coordinate).
        Returns:
            :class:`Kinematics` with body orientations ``R (..., n_bodies, 3, 3)`` and origins
            ``p (..., n_bodies, 3)`` in ground (body 0 is ground), and with ``jacobians=True`` the
            angular ``Jw`` and origin-linear ``Jv`` Jacobians ``(..., n_bodies, 3, n_q)``: body
            velocities are ``Jw @ qdot`` and ``Jv @ qdot``. Columns are derivatives with respect
            to the independent coordinates (coupled ones folded in by the chain rule, their own
            columns zero), and every joint's own motion ``joint_w``, ``joint_v`` (unfolded; see
            :class:`Kinematics`).
        """
        self.check_q(q)
        if jacobians not in (True, False, "joints"):
            raise ValueError(f"jacobians must be True, False or 'joints', got {jacobians!r}")
        if couplers:
            q = self.enforce_couplers(q)
        R_FM, p_FM, w, lin = self._joint_motion(q, jacobians)
        R, p = self.compose_tree(R_FM, p_FM)
        if not jacobians:
            return Kinematics(q, R, p)
        # each joint's motion in ground, then summed along every body's path to ground:
        # Jw_b = Σ_j w_j, Jv_b = Σ_j (w_j × (o_b − o_Mj) + t_j) over the joints j above body b
        R_WF, o_M = self.joint_frames(R, p, p_FM)
        w_g = R_WF @ w                                                      # (..., nj, 3, 3 axes)
        Wg = self._scatter_axes(w_g, self._rot_column)                      # (..., nj, 3, n_q)
        # the linear velocity of the point at ground's origin: o_M × w + t
        V0 = self._scatter_axes(torch.cat([cross(o_M[..., None], w_g, dim=-2), R_WF @ lin], -1),
                                self._axis_column)
        if jacobians == "joints":
            return Kinematics(q, R, p, None, None, Wg, V0)
        Jw = self.along_paths(Wg, 2)
        Jv = self.along_paths(V0, 2) - skew(p) @ Jw
        if fold:
            Jw, Jv = self.fold_couplers(q, Jw), self.fold_couplers(q, Jv)
        return Kinematics(q, R, p, Jw, Jv, Wg, V0)

    def compose_tree(self, R_FM: torch.Tensor, p_FM: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Body poses in ground from every joint's transform F -> M ``(..., nj, 3, 3)``,
        ``(..., nj, 3)``: one composition per tree depth level."""
        R_FC, p_FC = compose(R_FM, p_FM, self.child_R, self.child_p)
        R_PC, p_PC = compose(self.parent_R, self.parent_p, R_FC, p_FC)
        lead = R_FM.shape[:-3]
        Rs = [self._eye3.to(R_FM.dtype).expand(lead + (1, 3, 3))]
        ps = [p_FM.new_zeros(lead + (1, 3))]
        sizes = [len(level) for level in self._levels]
        R_lv = R_PC.index_select(-3, self._joints_by_level).split(sizes, -3)
        p_lv = p_PC.index_select(-2, self._joints_by_level).split(sizes, -2)
        for (_, lpar), R_l, p_l in zip(self.levels, R_lv, p_lv):
            Rp, pp = Rs[-1].index_select(-3, lpar), ps[-1].index_select(-2, lpar)
            Rc, pc = compose(Rp, pp, R_l, p_l)
            Rs.append(Rc)
            ps.append(pc)
        return self.join_levels(Rs, -3), self.join_levels(ps, -2)

    def joint_frames(self, R: torch.Tensor, p: torch.Tensor, p_FM: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """Every joint's parent frame F orientation in ground ``(..., nj, 3, 3)`` and its child
        frame M's origin ``(..., nj, 3)`` (where the joint's rotations are centred)."""
        Rp = R.index_select(-3, self.joint_parent)
        R_WF = matmul(Rp, self.parent_R)
        o_M = p.index_select(-2, self.joint_parent) + rotate(Rp, rotate(self.parent_R, p_FM) + self.parent_p)
        return R_WF, o_M

    def along_paths(self, x: torch.Tensor, event_dims: int = 1) -> torch.Tensor:
        """Per-joint quantities ``(..., n_joints, *E)`` (``E`` has ``event_dims`` dims) summed over
        the joints above each body: ``(..., n_bodies, *E)`` (ground gets 0)."""
        d = -1 - event_dims
        return (x.movedim(d, -1) @ self.ancestry.T).movedim(-1, d)

    def over_subtrees(self, x: torch.Tensor, event_dims: int = 1) -> torch.Tensor:
        """Per-body quantities ``(..., n_bodies, *E)`` summed over the bodies each joint carries
        (its child and everything below): ``(..., n_joints, *E)``."""
        d = -1 - event_dims
        return (x.movedim(d, -1) @ self.ancestry).movedim(-1, d)

    def fold_couplers(self, q: torch.Tensor, J: torch.Tensor) -> torch.Tensor:
        """Chain rule through CoordinateCouplerConstraints on the last dim of ``J`` (..., n_q):
        d/dq_ind += d/dq_dep * scale * f'(q_ind); the dependent columns become 0."""
        if len(self.coupler_dependent) == 0:
            return J
        if self._coupler_chained:
            raise NotImplementedError("Jacobians through chained couplers are not implemented")
        dfdq = self.couplers(q, order=1)[1] * self.coupler_scale             # (..., n_c)
        dfdq = dfdq.reshape(q.shape[:-1] + (1,) * (J.dim() - q.dim()) + dfdq.shape[-1:])
        dep = J[..., self.coupler_dependent] * dfdq
        J = J.index_add(-1, self.coupler_independent, dep)
        return J.index_fill(-1, self.coupler_dependent, 0.0)

    def body_poses(self, q: torch.Tensor, *, couplers: bool = True
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """Every body's orientation ``(..., n_bodies, 3, 3)`` and origin ``(..., n_bodies, 3)`` in
        ground (body 0 is ground); see :meth:`kinematics`."""
        kin = self.kinematics(q, couplers=couplers)
        return kin.R, kin.p

    def point_jacobians(self, kin: "Kinematics", body: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Jacobians ``(..., n, 3, n_q)`` of points ``x`` (..., n, 3) in ground fixed on ``body`` (n,)."""
        r = x - kin.p.index_select(-2, body)
        return kin.Jv.index_select(-3, body) - skew(r) @ kin.Jw.index_select(-3, body)

    def point_kinematics(self, q: torch.Tensor, body: torch.Tensor, local: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Points fixed on bodies and their Jacobians, without every body's Jacobian.

        The same numbers as :meth:`kinematics` with ``jacobians=True`` followed by
        :meth:`point_jacobians`, built straight from the joint axes: the column of coordinate
        ``k`` for a point ``x`` on body ``b`` sums, over the axes on the joints above ``b`` that
        move with ``k``, ``w_a × (x − o_a)`` (rotation about axis ``w_a`` centred at ``o_a``) or
        ``t_a`` (translation). Several times cheaper for a few dozen points (inverse kinematics).

        Args:
            q: ``(..., n_q)`` coordinates; couplers are enforced first.
            body: ``(n,)`` body indices; local: ``(n, 3)`` or ``(..., n, 3)`` body-frame points.
        Returns:
            ``q`` with couplers enforced, points in ground ``(..., n, 3)`` and their Jacobians
            ``(..., n, 3, n_q)`` with respect to the independent coordinates — a transposed view
            of ``(..., 3, n, n_q)`` memory, so ``J.transpose(-3, -2).flatten(-3, -2)`` stacks
            the rows without a copy.
        """
        self.check_q(q)
        q = self.enforce_couplers(q)
        R_FM, p_FM, w, lin = self._joint_motion(q, True)
        R, p = self.compose_tree(R_FM, p_FM)
        x = self.points_in_ground(R, p, body, local)
        R_WF, o_M = self.joint_frames(R, p, p_FM)
        # in a (..., 3, axes) layout: every component a contiguous row
        axes = (R_WF @ torch.cat([w, lin], -1)).transpose(-3, -2)           # (..., 3, nj, 6) in ground
        axes = axes.flatten(-2).index_select(-1, 6 * self._axis_joint + self._axis_slot)  # (..., 3, A)
        rotation = (self._axis_slot < 3).to(x.dtype)
        omega = axes * rotation
        centre = o_M.index_select(-2, self._axis_joint).transpose(-1, -2)   # (..., 3, A)
        # w × (x − o) + t, with w = 0 for translation axes and t = 0 for rotation axes
        shift = axes * (1.0 - rotation) - cross(omega, centre, -2)
        # only the (point, axis) pairs where the axis lies on the point's path to ground
        on_path = self.ancestry.index_select(0, body).index_select(1, self._axis_joint)  # (n, A)
        point, axis = torch.nonzero(on_path, as_tuple=True)                 # (P,), (P,)
        cols = cross(omega.index_select(-1, axis), x.transpose(-1, -2).index_select(-1, point), -2) \
            + shift.index_select(-1, axis)                                   # (..., 3, P)
        n = x.shape[-2]
        slot = point * self.n_q + self._axis_coordinate.index_select(0, axis)
        J = x.new_zeros(x.shape[:-2] + (3, n * self.n_q)).index_add(-1, slot, cols)
        J = J.unflatten(-1, (n, self.n_q)).transpose(-3, -2)                # (..., n, 3, n_q)
        return q, x, self.fold_couplers(q, J)

    def points_in_ground(self, R: torch.Tensor, p: torch.Tensor, body: torch.Tensor,
                         local: torch.Tensor) -> torch.Tensor:
        """Points fixed on bodies ``body`` (n,) at ``local`` (..., n, 3) -> ground (..., n, 3)."""
        return apply(R.index_select(-3, body), p.index_select(-2, body), local)

    def markers(self, q: torch.Tensor) -> torch.Tensor:
        """Marker positions in ground ``(..., n_markers, 3)``."""
        R, p = self.body_poses(q)
        return self.points_in_ground(R, p, self.marker_body, self.marker_local)

    def body_coms(self, q: torch.Tensor, kin: "Kinematics | None" = None) -> torch.Tensor:
        """Each body's centre of mass in ground ``(..., n_bodies, 3)`` (ground's is its origin);
        ``kin``: the :meth:`kinematics` of ``q`` if already computed."""
        R, p = self.body_poses(q) if kin is None else (kin.R, kin.p)
        return apply(R, p, self.body_com)

    def center_of_mass(self, q: torch.Tensor, kin: "Kinematics | None" = None) -> torch.Tensor:
        """The whole model's centre of mass in ground ``(..., 3)`` (``kin`` as in :meth:`body_coms`)."""
        coms = self.body_coms(q, kin)
        return (coms * self.body_mass[:, None]).sum(-2) / self.body_mass.sum()

    @property
    def total_mass(self) -> float:
        return float(self.body_mass.sum())

    def extra_repr(self) -> str:
        return (f"name={self.spec.name!r}, bodies={len(self.body_names) - 1}, "
                f"coordinates={self.n_q}, muscles={len(self.muscle_names)}, "
                f"markers={len(self.marker_names)}")


def load_model(path: str | os.PathLike, *, skip: Iterable[str] = (), skip_unknown: bool = False,
               dtype: torch.dtype = torch.float64, device: str | torch.device | None = None) -> Model:
    """Load an OpenSim ``.osim`` model (a path or a data key, see :func:`torchmsk.resolve`).

    Args:
        path: model file or data key such as
            ``"opensim-models/Models/Gait2392_Simbody/gait2392_thelen2003muscle.osim"``.
        skip: element tags to leave out instead of failing on them (listed in ``model.spec.skipped``).
        skip_unknown: leave out every element torchmsk does not understand.
        dtype, device: of the model's buffers.
    """
    from ..data import resolve
    spec = read_osim(resolve(path), skip=skip, skip_unknown=skip_unknown)
    return Model(spec).to(device=device, dtype=dtype)
