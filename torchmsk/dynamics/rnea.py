"""Inverse dynamics: the recursive Newton–Euler algorithm for OpenSim's function-based joints.

For coordinates q, speeds q̇ and accelerations q̈ ``(..., n_q)`` it returns the generalized forces
τ ``(..., n_q)`` that the model's actuators must supply, in OpenSim's units and order (N·m for
rotational, N for translational coordinates) — what OpenSim's InverseDynamicsTool reports:
τ = M(q) q̈ + c(q, q̇) − g(q) − (external loads mapped to coordinates).

Joints are exact, not linearised: every ``SpatialTransform`` axis carries its function's value and
first two derivatives (spline knee translations, coupled coordinates), so the joint's velocity
and acceleration include the f'' q̇² terms. The forward pass runs over tree depth levels (root to
leaves) computing body angular/linear velocities and accelerations in ground; the backward pass
sums each subtree's wrench (about the ground origin) and projects it onto each joint axis through
the joint frame's origin. No loop over frames or bodies: batched over leading dims.

Coupled coordinates (``CoordinateCouplerConstraint``): their values, speeds and accelerations are
set from the independent ones (q̇_d = s f' q̇_i, q̈_d = s (f'' q̇_i² + f' q̈_i)). As in OpenSim
(``calcResidualForceIgnoringConstraints``) each coordinate gets its own residual force; with
``fold=True`` the dependent ones are folded into their independent coordinates by the chain rule
(the generalized force the independent coordinate must supply when the constraint holds).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..model.kinematics import cross, matmul, rotate, skew
from ..shapes import broadcast_shapes

__all__ = ["inverse_dynamics", "body_wrenches", "generalized_forces", "BodyWrenches", "Dynamics", "coupled_derivatives", "BodyLoads", "mass_matrix", "fold_generalized"]


@dataclass
class BodyLoads:
    """External loads on bodies, all in ground: forces ``force (..., n, 3)`` applied at points
    ``point (..., n, 3)`` on bodies ``body (n,)`` (model body indices), plus free torques
    ``torque (..., n, 3)``."""
    body: torch.Tensor
    force: torch.Tensor
    point: torch.Tensor
    torque: torch.Tensor

    @staticmethod
    def cat(loads: list["BodyLoads"]) -> "BodyLoads | None":
        loads = [l for l in loads if l is not None]
        if not loads:
            return None
        if len(loads) == 1:
            return loads[0]
        shape = torch.Size(broadcast_shapes(*[l.force.shape[:-2] for l in loads]))

        def b(x):
            return x.expand(shape + x.shape[-2:])
        return BodyLoads(torch.cat([l.body for l in loads]), torch.cat([b(l.force) for l in loads], -2),
                         torch.cat([b(l.point) for l in loads], -2), torch.cat([b(l.torque) for l in loads], -2))


def coupled_derivatives(model, q, qd, qdd):
    """q, q̇, q̈ with the dependent (coupled) coordinates following their independent ones."""
    if len(model.coupler_dependent) == 0:
        return q, qd, qdd
    if model._coupler_chained:
        raise NotImplementedError("inverse dynamics through chained couplers is not implemented")
    f, d1, d2 = model.couplers(q, order=2)
    s = model.coupler_scale
    ind, dep = model.coupler_independent, model.coupler_dependent
    qdi, qddi = qd[..., ind], qdd[..., ind]
    q = q.index_copy(-1, dep, s * f)
    qd = qd.index_copy(-1, dep, s * d1 * qdi)
    qdd = qdd.index_copy(-1, dep, s * (d2 * qdi * qdi + d1 * qddi))
    return q, qd, qdd


def fold_generalized(model, q, tau):
    """Fold dependent coordinates' generalized forces into their independent ones (chain rule)."""
    if len(model.coupler_dependent) == 0:
        return tau
    d1 = model.couplers(q, order=1)[1] * model.coupler_scale
    tau = tau.index_add(-1, model.coupler_independent, tau[..., model.coupler_dependent] * d1)
    return tau.index_fill(-1, model.coupler_dependent, 0.0)


def _per_axis(x, column, n_q):
    """Gather per-axis rates from per-coordinate ones: ``x (..., n_q)`` -> ``(..., nj, 3)`` for the
    axes listed in ``column`` (flattened (joint, coordinate) index as in Model._rot_column)."""
    nj = column.numel() // 3
    padded = torch.cat([x, x.new_zeros(x.shape[:-1] + (1,))], -1)            # dummy column n_q
    idx = column % (n_q + 1)
    return padded.index_select(-1, idx).unflatten(-1, (nj, 3))


@dataclass
class Dynamics:
    """:func:`inverse_dynamics` with ``full=True``: τ ``(..., n_q)`` and the *net external wrench*
    the motion needs from its surroundings beyond the given loads — ``force (..., 3)`` and
    ``moment (..., 3)`` about the ground origin (the rate of change of the model's momentum minus
    gravity and the given loads), i.e. what the ground must supply."""
    tau: torch.Tensor
    force: torch.Tensor
    moment: torch.Tensor


@dataclass
class BodyWrenches:
    """The forward pass of inverse dynamics (:func:`body_wrenches`): each body's Newton–Euler
    wrench and the joint geometry the backward pass projects it with.

    ``force``, ``moment`` ``(..., n_bodies, 3)`` are each body's m a_c − m g and its rate of change
    of angular momentum about the ground origin (ground's row zero); ``q`` has the couplers
    enforced; ``R``, ``p`` are the body poses (as in :class:`~torchmsk.model.model.Kinematics`).
    """
    q: torch.Tensor
    R: torch.Tensor
    p: torch.Tensor
    force: torch.Tensor
    moment: torch.Tensor
    joint_origin: torch.Tensor      # (..., nj, 3) o_M in ground
    rotation_axes: torch.Tensor     # (..., nj, 3, 3) each joint's rotation axes (columns) in ground
    translation_axes: torch.Tensor  # (..., nj, 3, 3) its translation axes
    axis_rates: torch.Tensor        # (..., nj, 6) d(axis value)/d(coordinate) of each axis

    def kinematics(self):
        """The body poses as :class:`~torchmsk.model.model.Kinematics` (no Jacobians)."""
        from ..model.model import Kinematics
        return Kinematics(self.q, self.R, self.p)

    def net_wrench(self, loads: BodyLoads | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The wrench the surroundings must supply beyond ``loads``: force, moment about the
        ground origin ``(..., 3)`` (what :func:`inverse_dynamics` with ``full=True`` reports)."""
        force, moment = self.force.sum(-2), self.moment.sum(-2)
        if loads is not None:
            force = force - loads.force.sum(-2)
            moment = moment - (cross(loads.point, loads.force) + loads.torque).sum(-2)
        return force, moment


def body_wrenches(model, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, *,
                  gravity: torch.Tensor | None = None, kin=None) -> BodyWrenches:
    """Forward pass of the recursive Newton–Euler algorithm: body velocities and accelerations
    from ground to the leaves, then each body's wrench. ``kin`` (the
    :meth:`~torchmsk.Model.kinematics` of the same q) saves composing the tree again."""
    model.check_q(q)
    q, qd, qdd = coupled_derivatives(model, q, qd, qdd)
    g = model.gravity if gravity is None else gravity
    nq = model.n_q
    f0, f1, f2 = model.joint_functions(q, order=2)
    v = f0.unflatten(-1, (-1, 6))
    d1 = f1.unflatten(-1, (-1, 6))
    d2 = f2.unflatten(-1, (-1, 6))
    # coordinate speed/acceleration driving each axis
    qd_r = _per_axis(qd, model._rot_column, nq)
    qd_t = _per_axis(qd, model._lin_column, nq)
    qdd_r = _per_axis(qdd, model._rot_column, nq)
    qdd_t = _per_axis(qdd, model._lin_column, nq)
    th_d = torch.cat([d1[..., :3] * qd_r, d1[..., 3:] * qd_t], -1)                 # axis rates
    th_dd = torch.cat([d2[..., :3] * qd_r ** 2 + d1[..., :3] * qdd_r,
                       d2[..., 3:] * qd_t ** 2 + d1[..., 3:] * qdd_t], -1)

    a = model.joint_axes                                                           # (nj, 6, 3)
    R1, R12, R_FM = model.joint_rotations(v[..., :3])
    p_FM = (v[..., 3:, None] * a[:, 3:]).sum(-2)
    u0 = a[:, 0].expand(R1.shape[:-1])
    u1 = rotate(R1, a[:, 1])
    u2 = rotate(R12, a[:, 2])
    w1 = u0 * th_d[..., 0:1]
    w12 = w1 + u1 * th_d[..., 1:2]
    wJ = w12 + u2 * th_d[..., 2:3]                                                 # in F
    dwJ = (u0 * th_dd[..., 0:1] + u1 * th_dd[..., 1:2] + cross(w1, u1) * th_d[..., 1:2]
           + u2 * th_dd[..., 2:3] + cross(w12, u2) * th_d[..., 2:3])
    tJ = (a[:, 3:] * th_d[..., 3:, None]).sum(-2)
    dtJ = (a[:, 3:] * th_dd[..., 3:, None]).sum(-2)
    g = g.unsqueeze(-2) if g.dim() > 1 else g
    R, p = model.compose_tree(R_FM, p_FM) if kin is None else (kin.R, kin.p)
    R_WF, oM = model.joint_frames(R, p, p_FM)                                # (..., nj, 3, 3), (..., nj, 3)
    par, ch = model.joint_parent, model.joint_child
    pp, pc = p.index_select(-2, par), p.index_select(-2, ch)
    wJ_g, dwJ_g = rotate(R_WF, wJ), rotate(R_WF, dwJ)                         # joint rates in ground
    tJ_g, dtJ_g = rotate(R_WF, tJ), rotate(R_WF, dtJ)
    # Forward pass as sums along each body's path to ground (ancestry matrix products): every
    # joint adds its own relative motion to its child; the parent's terms enter the increments.
    w = model.along_paths(wJ_g)                                               # angular velocities
    wp, wc = w.index_select(-2, par), w.index_select(-2, ch)
    al = model.along_paths(cross(wp, wJ_g) + dwJ_g)                           # angular accelerations
    alp, alc = al.index_select(-2, par), al.index_select(-2, ch)
    rM, rc = oM - pp, pc - oM
    vM_rel = cross(wp, rM) + tJ_g                                              # v_M − v_p
    a_inc = (cross(alp, rM) + cross(wp, vM_rel) + cross(wp, tJ_g)
             + dtJ_g + cross(alc, rc) + cross(wc, cross(wc, rc)))
    a_o = model.along_paths(a_inc) - g                   # origin accelerations; gravity as ground's
    # Newton–Euler wrench of each body about the ground origin (ground's own row is zero)
    r = rotate(R, model.body_com)
    c = p + r
    a_c = a_o + cross(al, r) + cross(w, cross(w, r))
    force = model.body_mass[:, None] * a_c
    I_w = matmul(R, model.body_inertia) @ R.transpose(-1, -2)
    moment = rotate(I_w, al) + cross(w, rotate(I_w, w)) + cross(c, force)
    return BodyWrenches(q, R, p, force, moment, oM, R_WF @ torch.stack([u0, u1, u2], -1),
                        matmul(R_WF, a[:, 3:].transpose(-1, -2)), d1)


def generalized_forces(model, wrenches: BodyWrenches, *, loads: BodyLoads | None = None,
                       fold: bool = False) -> torch.Tensor:
    """Backward pass of the recursive Newton–Euler algorithm: τ ``(..., n_q)`` from the bodies'
    wrenches less the external ``loads`` — each joint's subtree wrench projected onto its axes.
    Loads enter linearly, so one forward pass serves any number of load sets."""
    force, moment = wrenches.force, wrenches.moment
    lead = force.shape[:-2]
    if loads is not None:  # external loads, subtracted from the bodies they act on
        # (the check is a host sync: under torch.compile the loads come from checked modules)
        if not torch.compiler.is_compiling() and bool((loads.body == 0).any()):
            raise ValueError("external loads cannot act on ground")
        m_ext = cross(loads.point, loads.force) + loads.torque
        force = force.index_add(-2, loads.body, -loads.force.expand(lead + loads.force.shape[-2:]))
        moment = moment.index_add(-2, loads.body, -m_ext.expand(lead + m_ext.shape[-2:]))
    # backward pass as sums over each joint's subtree
    f_sub, n_sub = model.over_subtrees(force), model.over_subtrees(moment)
    oM, d1 = wrenches.joint_origin, wrenches.axis_rates
    n_M = n_sub - cross(oM, f_sub)                                              # about o_M
    tau_r = (wrenches.rotation_axes * n_M[..., :, None]).sum(-2) * d1[..., :3]
    tau_t = (wrenches.translation_axes * f_sub[..., :, None]).sum(-2) * d1[..., 3:]
    nj, nq = len(model.joint_names), model.n_q
    out = force.new_zeros(lead + (nj * (nq + 1),))
    out = out.index_add(-1, model._rot_column, tau_r.flatten(-2)).index_add(-1, model._lin_column, tau_t.flatten(-2))
    tau = out.unflatten(-1, (nj, nq + 1))[..., :nq].sum(-2)
    return fold_generalized(model, wrenches.q, tau) if fold else tau


def inverse_dynamics(model, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, *,
                     gravity: torch.Tensor | None = None, loads: BodyLoads | None = None,
                     fold: bool = False, full: bool = False):
    """Generalized forces τ ``(..., n_q)`` for ``q, qd, qdd (..., n_q)``: :func:`body_wrenches`
    then :func:`generalized_forces`.

    Args:
        model: a :class:`torchmsk.Model`.
        gravity: ``(3,)`` or ``(..., 3)`` in ground; default the model's.
        loads: external loads (e.g. measured ground reactions, springs) acting on the bodies.
        fold: fold coupled coordinates' forces into their independent coordinates.
        full: return a :class:`Dynamics` with the net external wrench as well.
    """
    wrenches = body_wrenches(model, q, qd, qdd, gravity=gravity)
    tau = generalized_forces(model, wrenches, loads=loads, fold=fold)
    if full:  # the sum of every body's wrench: what the surroundings must supply
        return Dynamics(tau, *wrenches.net_wrench(loads))
    return tau


def mass_matrix(model, q: torch.Tensor) -> torch.Tensor:
    """Joint-space mass matrix ``(..., n_q, n_q)`` from the body Jacobians,
    M = Σ_b m_b J_c,bᵀ J_c,b + J_ω,bᵀ I_b J_ω,b (couplers folded in, i.e. with respect to the
    independent coordinates)."""
    kin = model.kinematics(q, jacobians=True)
    r = rotate(kin.R, model.body_com)
    Jc = kin.Jv - skew(r) @ kin.Jw
    I_w = matmul(kin.R, model.body_inertia) @ kin.R.transpose(-1, -2)
    M = (model.body_mass[:, None, None] * Jc.transpose(-1, -2) @ Jc).sum(-3)
    return M + (kin.Jw.transpose(-1, -2) @ I_w @ kin.Jw).sum(-3)
