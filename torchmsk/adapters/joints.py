"""Joint positions ⇄ OpenSim model coordinates.

The SMPL-22 joints meet a Delp-family OpenSim model (gait2392, Rajagopal2016: bodies ``pelvis``,
``femur_*``, ``tibia_*``, ``talus_*``, ``toes_*``, ``torso``, optionally ``humerus_*``, ``ulna_*``,
``hand_*``) as *virtual markers*, as the BVH maps in ``configs/bvh_maps/`` do: hips, knees, ankles
and toes at the origins of femur, tibia, talus and toes (the joint centres); shoulders, elbows,
wrists at humerus, ulna and hand origins where the model has arms; the pelvis joint above the
hip-centre midpoint; spine, neck, head, collars (and a model's missing arms, hanging) at fixed
points of the torso (:data:`TORSO_POINTS`, gait2392's torso frame: X forward, Y up, Z right).

:func:`model_joints` (in :mod:`torchmsk.adapters.joint_map` with the joint map, re-exported here) is
the forward map (FK): coordinates → 22 joint positions;
:class:`JointsToModel` is its inverse by batched Gauss–Newton inverse kinematics.
"""
from __future__ import annotations

import torch
from torch import nn

from ..errors import ConfigError, ModelError, MotionError
from .humanml3d import check_joints
from .joint_map import TORSO_POINTS, JointMap, bvh_joints, check_up, joint_map, model_joints, to_y_up  # noqa: F401
from .padding import check_lengths, hold_index, valid_frames
from .skeletons import get_skeleton

__all__ = ["JointMap", "joint_map", "model_joints", "bvh_joints", "to_y_up", "check_up",
           "TORSO_POINTS", "JointsToModel"]

# coordinates the SMPL-22 joints leave unobserved (the toes: SMPL has no toe tip; the forearm's
# spin and the wrist: no hand markers) get a weak pull to the default pose, per rad² against
# marker weights that sum to 1 (1e-3 costs a 20° deviation as much as ~1 cm of marker error, as in
# the BVH maps). Two more are seen only in combinations: the foot's roll (subtalar), with the ankle
# angle, by the toe joint — on two branches that place it alike — and, while the knee is straight,
# the thigh's spin (hip rotation) trades with the foot's roll. A weak pull (3e-5) picks the branch
# near neutral and splits the trade (on the subject01 walk's own FK joints: hip rotation 1.8°/5.0°
# RMS right/left, every other hip/knee/ankle angle within 0.6°; 1e-4 gives 2.4°/6.1°, 1e-6 lets the
# right ankle flip branch). Every other coordinate gets 1e-6 (conditioning only).
UNOBSERVED = ("mtp_angle", "pro_sup", "wrist_flex", "wrist_dev")
WEAK = ("subtalar_angle", "hip_rotation")
PRIOR_UNOBSERVED = 1e-3
PRIOR_WEAK = 3e-5
PRIOR = 1e-6
# the implicit gradient's conjugate-gradient tolerance: 1e-6 leaves ~3e-7 of the gradient on CMU
# joints (float64; float32 resolves √eps ≈ 3e-4)
PCG_RTOL = 1e-6
ROOT = ("pelvis_tilt", "pelvis_list", "pelvis_rotation", "pelvis_tx", "pelvis_ty", "pelvis_tz")


# segments of the SMPL-22 joints: the joint pair whose distance measures each, and the model bodies
# it scales (bodies a model lacks are skipped; gait2392's arms are torso points: no arm segments)
SEGMENTS = {
    "pelvis": ("left_hip", "right_hip", ("pelvis",)),
    "thigh_r": ("right_hip", "right_knee", ("femur_r",)), "thigh_l": ("left_hip", "left_knee", ("femur_l",)),
    "shank_r": ("right_knee", "right_ankle", ("tibia_r", "patella_r")),
    "shank_l": ("left_knee", "left_ankle", ("tibia_l", "patella_l")),
    "foot_r": ("right_ankle", "right_foot", ("talus_r", "calcn_r", "toes_r")),
    "foot_l": ("left_ankle", "left_foot", ("talus_l", "calcn_l", "toes_l")),
    "trunk": ("spine1", "neck", ("torso",)),
    "upper_arm_r": ("right_shoulder", "right_elbow", ("humerus_r",)),
    "upper_arm_l": ("left_shoulder", "left_elbow", ("humerus_l",)),
    "forearm_r": ("right_elbow", "right_wrist", ("ulna_r", "radius_r", "hand_r")),
    "forearm_l": ("left_elbow", "left_wrist", ("ulna_l", "radius_l", "hand_l")),
}


def _scaled_points(model, jmap: JointMap, body: list[int], local: list[torch.Tensor], C: torch.Tensor,
                   segments: list[str]):
    """Joints of a model whose bodies are scaled uniformly, segment by segment, as linear
    combinations of points of the unscaled model: ``K (J, P', 1 + S)`` with the joints
    ``x(s) = (K @ [1, s]) · p`` for the unscaled positions ``p (P', 3)`` of the fit points
    (``body``, ``local``, extended in place by the body origins and joint centres the chains
    pass). OpenSim's ``Model::scale`` with one factor per body: a joint's parent offset and
    translation scale by the parent body's factor, its child offset by the child's, a body's
    points by its own, so each body origin is its parent's plus the scaled parent-side and
    child-side legs, and these legs are differences of unscaled points."""
    names = model.body_names
    factor = {b: 1 + k for k, s in enumerate(segments) for b in SEGMENTS[s][2]}   # column of [1, s]
    S = len(segments)
    nodes: dict[tuple, int] = {}

    def node(b: int, x) -> int:
        key = (b,) + tuple(round(float(v), 12) for v in x)
        if key not in nodes:
            for k in range(len(body)):
                if body[k] == b and torch.allclose(local[k], torch.as_tensor(x, dtype=local[k].dtype)):
                    nodes[key] = k
                    break
            else:
                nodes[key] = len(body)
                body.append(b)
                local.append(torch.as_tensor(x, dtype=C.dtype, device=C.device))
        return nodes[key]

    joint_of = {j.child.body: j for j in model.spec.joints}
    cache: dict[int, dict] = {}

    def origin(b: int) -> dict:
        """The scaled origin of body b: {(node, column): coefficient}."""
        if b in cache:
            return cache[b]
        jt = joint_of[names[b]]
        o = {(node(b, (0.0, 0.0, 0.0)), 0): 1.0}
        if jt.parent.body != "ground":
            par = names.index(jt.parent.body)
            centre = node(b, jt.child.p)                          # the joint centre, fixed on b
            o = dict(origin(par))
            fp, fb = factor.get(names[par], 0), factor.get(names[b], 0)
            for key, c in (((centre, fp), 1.0), ((node(par, (0.0, 0.0, 0.0)), fp), -1.0),
                           ((node(b, (0.0, 0.0, 0.0)), fb), 1.0), ((centre, fb), -1.0)):
                o[key] = o.get(key, 0.0) + c
        cache[b] = o
        return o

    terms = []
    P = C.shape[1]
    for j in range(C.shape[0]):
        b = int(jmap.body[j])
        t = dict(origin(b))
        fb, ob = factor.get(names[b], 0), node(b, (0.0, 0.0, 0.0))
        for k in range(P):
            if C[j, k] != 0:
                t[(k, fb)] = t.get((k, fb), 0.0) + float(C[j, k])
        t[(ob, fb)] = t.get((ob, fb), 0.0) - 1.0
        terms.append(t)
    K = torch.zeros(C.shape[0], len(body), 1 + S, dtype=C.dtype, device=C.device)
    for j, t in enumerate(terms):
        for (n_, col), c in t.items():
            K[j, n_, col] += c
    return K


def _fit_points(jmap: JointMap) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The points the IK evaluates, ``body (P,)`` and ``local (P, 3)``, and the affine map
    ``C (J, P)`` from them to the joints. A point's position and Jacobian are affine in its
    body-frame location, so the joints of a body with more than four (gait2392's torso carries 13)
    are combinations of four points there — their centroid and 0.1 m along each body axis — with
    the same energy, gradient and Gauss–Newton matrix (``C``'s rows sum to 1)."""
    body, local, entries = [], [], []                     # entries: (joint, point, coefficient)
    groups: dict[int, list[int]] = {}
    for j, b in enumerate(jmap.body.tolist()):
        groups.setdefault(b, []).append(j)
    eye = torch.eye(3, dtype=jmap.local.dtype, device=jmap.local.device)
    for b, joints in groups.items():
        if len(joints) <= 4:
            for j in joints:
                entries.append((j, len(body), 1.0))
                body.append(b)
                local.append(jmap.local[j])
            continue
        o, first = jmap.local[joints].mean(0), len(body)
        for a in range(4):
            body.append(b)
            local.append(o if a == 0 else o + 0.1 * eye[a - 1])
        for j in joints:
            c = ((jmap.local[j] - o) / 0.1).tolist()
            entries += [(j, first, 1.0 - sum(c))] + [(j, first + 1 + a, c[a]) for a in range(3)]
    C = torch.zeros(len(jmap.body), len(body), dtype=jmap.local.dtype, device=jmap.local.device)
    for j, k, c in entries:
        C[j, k] = c
    return torch.tensor(body, device=jmap.body.device), torch.stack(local), C


def _pcg(apply_A, b: torch.Tensor, L: torch.Tensor, u: torch.Tensor | None, rtol: float, iterations: int):
    """Preconditioned conjugate gradients, batched: ``A u = b`` for ``b (N, n)`` with ``apply_A``
    the products ``(N, n) → (N, n)`` of a symmetric positive definite ``A`` per row, the
    preconditioner's Cholesky factor ``L (N, n, n)`` and the start ``u`` (None: zero, which costs
    no product; the first iterate is then the preconditioned solution M⁻¹b at its best scale).
    Returns ``u`` and a mask ``(N,)`` of the rows that met ``‖r‖ ≤ rtol ‖b‖`` (a row whose
    curvature ``pᵀAp`` is not positive — A indefinite there — stops and is not met)."""
    if u is None:
        u, r = torch.zeros_like(b), b
    else:
        r = b - apply_A(u)
    scale = b.norm(dim=-1).clamp_min(torch.finfo(b.dtype).tiny)
    met = r.norm(dim=-1) <= rtol * scale
    z = torch.cholesky_solve(r[..., None], L)[..., 0]
    p, rz = z, (r * z).sum(-1)
    alive = ~met
    for _ in range(iterations):
        if not bool(alive.any()):
            break
        Ap = apply_A(p)
        pAp = (p * Ap).sum(-1)
        alive = alive & (pAp > 0)
        alpha = torch.where(alive, rz / torch.where(alive, pAp, torch.ones_like(pAp)), torch.zeros_like(pAp))
        u = u + alpha[:, None] * p
        r = r - alpha[:, None] * Ap
        met = met | (alive & (r.norm(dim=-1) <= rtol * scale))
        alive = alive & ~met
        z = torch.cholesky_solve(r[..., None], L)[..., 0]
        rz_new = (r * z).sum(-1)
        p = z + (rz_new / torch.where(rz != 0, rz, torch.ones_like(rz)))[:, None] * p
        rz = rz_new
    return u, met


def _combine(C: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Joints ``(N, J, 3)`` from fit points ``p (N, P, 3)`` by ``C (J, P)`` or per frame ``(N, J, P)``."""
    return torch.einsum("jp,npc->njc" if C.dim() == 2 else "njp,npc->njc", C, p)


def _spread(C: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """Cᵀ r: joint vectors ``r (N, J, 3)`` onto the fit points ``(N, P, 3)``."""
    return torch.einsum("jp,njc->npc" if C.dim() == 2 else "njp,njc->npc", C, r)


class _ImplicitIK(torch.autograd.Function):
    """q*(x) = argmin_q E(q, x), E = ½ Σ_m w_m ‖f_m(q) − x_m‖² + ½ Σ_k λ_k (q_k − q0_k)², with
    the gradient of the implicit function theorem: at the solution ∇_q E = 0, so
    dq*/dx = H⁻¹ Jᵀ W (H = ∇²_q E; coordinates at a range limit, locked or coupled are held:
    their rows are dropped). ``x (N, J, 3)`` holds motions of ``lengths`` frames one after the other;
    ``s (N, S)`` (or None) each frame's segment scale factors, whose gradient is −(∂∇E/∂s)ᵀ H⁻¹ v.

    With ``hessian="exact"`` H⁻¹ v is solved by conjugate gradients on exact Hessian–vector
    products (one backward pass through ∇_q E each, by automatic differentiation), preconditioned
    by the Gauss–Newton matrix JᵀWJ + Λ: a few products instead of the n_q a dense H costs (the
    curvature the Gauss–Newton matrix leaves out, the residuals', spans few directions). Rows
    where H is not positive definite (not at a minimum) get the dense H instead."""

    @staticmethod
    def forward(ctx, x, s, ik, lengths):
        with torch.no_grad():
            q, held = ik._solve(x, lengths, ik._weights_map(s))
        ctx.ik = ik
        ctx.save_for_backward(x, s, q, held)
        return q

    @staticmethod
    def backward(ctx, grad_q):
        x, s, q, held = ctx.saved_tensors
        ik = ctx.ik
        C = ik._weights_map(s)
        n = q.shape[-1]
        eye = torch.eye(n, dtype=q.dtype, device=q.device)
        free = ~held
        pair = free[:, :, None] & free[:, None, :]
        b = torch.where(free, grad_q, torch.zeros_like(grad_q))
        exact = ik.hessian == "exact"
        with torch.set_grad_enabled(exact):          # the exact Hessian's products need the graph
            qv = q.detach().requires_grad_(exact)
            kin = ik.model.point_kinematics(qv, ik._body, ik._local)[1:]
        xb, Jb = (t.detach() for t in kin)
        with torch.no_grad():
            Hgn = torch.where(pair, ik._normal(q, xb, Jb, x, C)[2], eye.expand(len(q), n, n))
            L = torch.linalg.cholesky(Hgn)
            u = torch.cholesky_solve(b[..., None], L)[..., 0]
        if exact:
            with torch.enable_grad():
                g = ik._gradient(qv, x.detach(), C, kin)                       # (N, n_q)

                def apply_H(v):
                    v = torch.where(free, v, torch.zeros_like(v))
                    Hv, = torch.autograd.grad(g, qv, v, retain_graph=True)
                    return torch.where(free, Hv, v)
                rtol = max(torch.finfo(q.dtype).eps ** 0.5, PCG_RTOL)
                # from zero: its first step is the Gauss–Newton solution, optimally scaled
                u, met = _pcg(apply_H, b, L, None, rtol, 2 * n)
            if not bool(met.all()):
                bad = (~met).nonzero().squeeze(-1)
                H = torch.where(pair[bad], ik._hessian(q[bad], x[bad], C if C.dim() == 2 else C[bad]),
                                eye.expand(len(bad), n, n))
                u = u.index_copy(0, bad, torch.linalg.solve(H, b[bad]))
        with torch.no_grad():
            grad_x = ik.w[:, None] * _combine(C, torch.einsum("npci,ni->npc", Jb, u))
        grad_s = None
        if s is not None and ctx.needs_input_grad[1]:
            with torch.enable_grad():
                sv = s.detach().requires_grad_()
                r = _combine(ik._weights_map(sv), xb) - x
                g = torch.einsum("npci,npc->ni", Jb, _spread(ik._weights_map(sv) * ik.w[:, None], r))
                grad_s, = torch.autograd.grad(g, sv, -u)
        return grad_x, grad_s, None, None


class JointsToModel(nn.Module):
    """Joint positions ``(..., T, J, 3)`` → model coordinates ``(..., T, n_q)`` (radians / metres,
    the model's order, couplers enforced), by batched inverse kinematics on virtual markers.

    All frames of all motions are fitted in one batch: Levenberg–Marquardt on
    E(q) = ½ Σ_m w_m ‖f_m(q) − x_m‖² + ½ Σ_k λ_k (q_k − q0_k)² — f_m the model's joint points of
    :func:`joint_map` (weights normalised to sum 1), q0 the default pose, λ
    :data:`PRIOR_UNOBSERVED` for the coordinates the joints do not observe (:data:`UNOBSERVED`) and
    :data:`PRIOR` for the others (none for the pelvis) — projected onto the coordinate ranges
    (every coordinate's, whether the file clamps it or not; the pelvis is free). Every
    ``stride``-th frame of each motion (and its last) starts from the default pose placed and
    turned onto the frame's pelvis and hips; then the frames at half that spacing start from those
    solutions interpolated (cubic Hermite; the pelvis angles unwrapped along the motion, so a body
    turning past ±180° keeps a continuous heading), and so on down to every frame. Each frame
    iterates until its own step is below ``tol``. Where the joints do not fit the body exactly
    (other bone lengths) Gauss–Newton converges only linearly, its steps shrinking by a steady
    ratio; the steps are extrapolated by it (Aitken). The range limits fix the knee's sign (flexion
    only). Gradients flow to the joints by the implicit function theorem (:class:`_ImplicitIK`),
    not through the iterations.

    Args:
        model: a Delp-family :class:`torchmsk.Model` (gait2392, Rajagopal2016), the body the
            joints are fitted to.
        skeleton: the joints' skeleton (``"smpl22"``).
        up: the joints' up axis, ``"y"`` (HumanML3D) or ``"z"``; checked against the data
            (:func:`check_up`).
        fps: the joints' frame rate (kept for the losses built on it).
        iterations: at most this many Levenberg–Marquardt steps; tol: a frame stops when its step
            is below it (rad or m; default 1e-10 in float64, 1e-5 in float32).
        stride: frames between the ones solved from the default pose (1: every frame from it).
        hessian: the backward's ∇²E: ``"exact"`` (default; conjugate gradients on exact
            Hessian–vector products, :class:`_ImplicitIK`) or ``"gauss-newton"`` (JᵀWJ + Λ, no
            extra passes: the gradient of the usual GN formula, exact only where the joints are fitted with zero
            residual: 3 % off on the model's own FK joints, 88 % off on joints 2 cm away from any
            pose of the body).
        scale: ``"fixed"`` (default): the model's body as it is; ``"bones"``: the model scaled
            to each motion's bone lengths — one factor per segment (:data:`SEGMENTS`: pelvis
            width, thighs, shanks, feet, trunk, arms where the model has them) from
            :meth:`scale_factors`, applied as OpenSim's ``Model::scale`` applies uniform body
            factors (joint offsets and translations, body-fixed points; :func:`_scaled_points`).
            The coordinates are those of the scaled body (its pelvis translations in metres of
            the data); the gradient includes the factors' dependence on the joints.
    """

    def __init__(self, model, skeleton: str = "smpl22", up: str = "y", fps: float = 20.0, *,
                 iterations: int = 60, tol: float | None = None, stride: int = 8,
                 hessian: str = "exact", scale: str = "fixed"):
        super().__init__()
        self.skeleton = get_skeleton(skeleton) if isinstance(skeleton, str) else skeleton
        to_y_up(torch.zeros(3), up)                         # validates up
        if not (isinstance(fps, (int, float)) and fps > 0):
            raise ConfigError(f"fps must be a positive number, got {fps!r}")
        self.model, self.up, self.fps = model, up, float(fps)
        if hessian not in ("exact", "gauss-newton"):
            raise ConfigError(f"hessian must be 'exact' or 'gauss-newton', got {hessian!r}")
        if not (isinstance(stride, int) and stride >= 1):
            raise ConfigError(f"stride must be a positive integer (frames), got {stride!r}")
        self.hessian, self.stride = hessian, stride
        if tol is None:         # what the dtype resolves
            tol = 1e-10 if model.dtype == torch.float64 else 1e-5
        self.iterations, self.tol = int(iterations), float(tol)
        self.jmap = joint_map(model, self.skeleton)
        self._body, self._local, self._C = _fit_points(self.jmap)
        if scale not in ("fixed", "bones"):
            raise ConfigError(f"scale must be 'fixed' (the model's body) or 'bones' (each sample's bone "
                              f"lengths), got {scale!r}")
        self.scale = scale
        self.segments: list[str] = []
        if scale == "bones":
            sk = self.skeleton.names
            self.segments = [k for k, (a, b, bodies) in SEGMENTS.items()
                             if a in sk and b in sk and any(n in model.body_names for n in bodies)
                             and all(self.jmap.weight[sk.index(j)] > 0 for j in (a, b))]
            body, local = self._body.tolist(), list(self._local)
            self._K = _scaled_points(model, self.jmap, body, local, self._C, self.segments)
            self._body, self._local = torch.tensor(body, device=model.device), torch.stack(local)
            ref = model_joints(model, model.default_pose()[None], jmap=self.jmap)[0]
            self._pairs = torch.tensor([[sk.index(SEGMENTS[k][0]), sk.index(SEGMENTS[k][1])]
                                        for k in self.segments], device=model.device)
            self._lengths = (ref[self._pairs[:, 0]] - ref[self._pairs[:, 1]]).norm(dim=-1)   # (S,)
        names = list(model.coordinate_names)
        missing = [c for c in ROOT if c not in names]
        if missing:
            raise ModelError(f"model {model.spec.name!r} lacks the pelvis coordinates {missing} "
                             f"JointsToModel places the body with")
        self._root = [names.index(c) for c in ROOT]
        dt, dev = model.dtype, model.device
        self.w = self.jmap.weight / self.jmap.weight.sum()
        lam = torch.tensor([0.0 if c in ROOT else PRIOR_UNOBSERVED if c.startswith(UNOBSERVED)
                            else PRIOR_WEAK if c.startswith(WEAK) else PRIOR
                            for c in names], dtype=dt, device=dev)
        self.lam = lam
        self.fixed = (model.locked | model.dependent).to(dev)
        limited = torch.ones_like(model.clamped)          # every range, clamped in the file or not
        limited[self._root] = False
        self.lo = torch.where(limited, model.range_lo, torch.full_like(model.range_lo, -torch.inf))
        self.hi = torch.where(limited, model.range_hi, torch.full_like(model.range_hi, torch.inf))
        self.q0 = torch.maximum(torch.minimum(model.default_pose(), self.hi), self.lo)

    # ---- the fit ------------------------------------------------------------------------------------
    def _initial(self, x: torch.Tensor) -> torch.Tensor:
        """The default pose turned to each frame's hips and placed on its pelvis ``(N, n_q)``."""
        sk = self.skeleton
        r_hip, l_hip = sk.face[0], sk.face[1]
        d = x[:, r_hip] - x[:, l_hip]
        yaw = torch.atan2(d[:, 0], d[:, 2])                                   # R_y(yaw) ẑ = d
        q = self.q0.expand(len(x), -1).clone()
        tilt, lst, rot, tx, ty, tz = self._root
        q[:, [tilt, lst]] = 0.0
        q[:, rot] = yaw
        q[:, [tx, ty, tz]] = 0.0
        p = self.model.points_in_ground(*self.model.body_poses(q), self.jmap.body, self.jmap.local)
        pelvis = sk.names.index("pelvis") if "pelvis" in sk.names else 0
        q[:, [tx, ty, tz]] = x[:, pelvis] - p[:, pelvis]
        return q

    def scale_factors(self, joints: torch.Tensor) -> torch.Tensor:
        """Each motion's segment scale factors ``(..., S)`` (order :attr:`segments`) from joints
        ``(..., T, J, 3)`` (Y up): the median over frames of each segment's length (its joint pair
        of :data:`SEGMENTS`) over the model's at the default pose. Needs ``scale="bones"``."""
        if self.scale != "bones":
            raise ConfigError("scale_factors needs JointsToModel(..., scale='bones')")
        d = (joints[..., self._pairs[:, 0], :] - joints[..., self._pairs[:, 1], :]).norm(dim=-1)  # (..., T, S)
        return d.median(-2).values / self._lengths

    def _weights_map(self, s: torch.Tensor | None) -> torch.Tensor:
        """The joints from the fit points: ``C (J, P)``, or per frame ``(N, J, P')`` for segment
        factors ``s (N, S)`` (:func:`_scaled_points`)."""
        if s is None:
            return self._C
        return torch.einsum("jpk,nk->njp", self._K, torch.cat([torch.ones_like(s[:, :1]), s], -1))

    def _normal(self, q, xb, Jb, x, C):
        """E ``(N,)``, ∇E ``(N, n_q)`` and the Gauss–Newton matrix JᵀWJ + Λ ``(N, n_q, n_q)`` from
        the fit points ``xb (N, P, 3)``, their Jacobians ``Jb (N, P, 3, n_q)`` and the map ``C``
        (as matrix products over the Jacobian's (3, P) rows, which lie contiguous)."""
        r = _combine(C, xb) - x                                                 # (N, J, 3)
        dq = q - self.q0
        E = 0.5 * ((r * r).sum(-1) * self.w).sum(-1) + 0.5 * (self.lam * dq * dq).sum(-1)
        Cw = C * self.w[:, None]
        Jc = Jb.transpose(-3, -2)                                               # (N, 3, P, n_q)
        rows = Jc.flatten(1, 2).mT                                              # (N, n_q, 3P)
        rb = torch.einsum("jp,njc->ncp" if C.dim() == 2 else "njp,njc->ncp", Cw, r)
        g = (rows @ rb.reshape(len(q), -1, 1))[..., 0] + self.lam * dq
        M = C.mT @ Cw if C.dim() == 2 else (C.mT @ Cw)[:, None]                 # Cᵀ W C
        H = rows @ (M @ Jc).flatten(1, 2) + torch.diag(self.lam)
        return E, g, H

    def _gradient(self, q: torch.Tensor, x: torch.Tensor, C: torch.Tensor, kin=None) -> torch.Tensor:
        """∇_q E ``(N, n_q)`` (differentiable in q: the backward's Hessian); ``kin``: the fit
        points and their Jacobians at q (``point_kinematics(q, ...)[1:]``) if already computed."""
        xb, Jb = self.model.point_kinematics(q, self._body, self._local)[1:] if kin is None else kin
        r = _combine(C, xb) - x
        return torch.einsum("npci,npc->ni", Jb, _spread(C * self.w[:, None], r)) + self.lam * (q - self.q0)

    def _hessian(self, q: torch.Tensor, x: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
        """The exact ∇²_q E ``(N, n_q, n_q)``, one backward pass per column."""
        n = q.shape[-1]
        with torch.enable_grad():
            qv = q.detach().requires_grad_()
            g = self._gradient(qv, x.detach(), C)
            return torch.stack([torch.autograd.grad(g[:, i].sum(), qv, retain_graph=i < n - 1)[0]
                                for i in range(n)], -2)

    def _lm(self, q: torch.Tensor, x: torch.Tensor, C: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Levenberg–Marquardt from ``q (N, n_q)`` on joints ``x (N, J, 3)``; frames iterate until
        their own step is below ``tol`` (the others stop being computed): the minimisers and ∇E
        there, ``(N, n_q)`` each."""
        pk, body, local = self.model.point_kinematics, self._body, self._local
        n = q.shape[-1]
        eye = torch.eye(n, dtype=q.dtype, device=q.device)
        free = ~self.fixed
        idx = torch.arange(len(q), device=q.device)                      # frames still moving
        qa, xa = q, x
        mu = torch.full((len(q),), 1e-3, dtype=q.dtype, device=q.device)
        prev = torch.zeros_like(q)                                       # the last accepted GN step
        E, g, H = self._normal(qa, *pk(qa, body, local)[1:], xa, C)
        grad = g
        for _ in range(self.iterations):
            at_lo, at_hi = (qa <= self.lo) & (g > 0), (qa >= self.hi) & (g < 0)
            act = free[None] & ~at_lo & ~at_hi
            pair = act[:, :, None] & act[:, None, :]
            A = torch.where(pair, H + mu[:, None, None] * (H * eye + 1e-9 * eye), eye.expand_as(H))
            step = -torch.linalg.solve(A, torch.where(act, g, torch.zeros_like(g)))
            # Gauss–Newton converges linearly where the residuals curve E (bone lengths other than
            # the model's): successive steps shrink by a steady ratio ρ along one direction, and
            # step / (1 − ρ) jumps to their sum (Aitken); a rejected step resets it
            rho = (step * prev).sum(-1) / (prev * prev).sum(-1).clamp_min(torch.finfo(q.dtype).tiny)
            rho = torch.where((rho > 0) & (rho < 0.9), rho, torch.zeros_like(rho))
            q_new = torch.maximum(torch.minimum(qa + step / (1 - rho[:, None]), self.hi), self.lo)
            E_new, g_new, H_new = self._normal(q_new, *pk(q_new, body, local)[1:], xa, C)
            ok = E_new <= E * (1 + 1e-12)          # round-off: E stops resolving steps below ~1e-8
            prev = torch.where(ok[:, None], step, torch.zeros_like(step))
            qa = torch.where(ok[:, None], q_new, qa)
            g = torch.where(ok[:, None], g_new, g)
            H = torch.where(ok[:, None, None], H_new, H)
            E = torch.where(ok, E_new, E)
            mu = torch.where(ok, mu * 0.3, mu * 10.0).clamp(1e-12, 1e12)
            q, grad = q.index_copy(0, idx, qa), grad.index_copy(0, idx, g)
            moving = step.abs().amax(-1) >= self.tol
            if not bool(moving.any()):
                break
            if not bool(moving.all()):
                keep = moving.nonzero().squeeze(-1)
                idx, qa, xa, g, H, E, mu, prev = (t.index_select(0, keep) for t in (idx, qa, xa, g, H, E, mu, prev))
                C = C if C.dim() == 2 else C.index_select(0, keep)
        return q, grad

    def _solve(self, x: torch.Tensor, lengths: tuple[int, ...], C: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Minimisers ``(N, n_q)`` for joints ``x (N, J, 3)`` — motions of ``lengths`` frames one
        after the other — and the held mask ``(N, n_q)``: every ``stride``-th frame of each motion
        (and its last) from the default pose, then the frames at half that spacing from those
        solutions interpolated, and so on down to every frame; each stage one batch of all the
        motions' frames (class doc)."""
        from ..optim.ik.starts import interpolate_frames
        dev = x.device
        starts = torch.tensor((0,) + tuple(lengths), device=dev).cumsum(0)[:-1].tolist()
        frames = [torch.arange(T, device=dev) for T in lengths]
        rows = [torch.unique(torch.cat([f[::self.stride], f[-1:]])) for f in frames]   # per motion
        glob = torch.cat([o + r for o, r in zip(starts, rows)])
        sub = (lambda rows: C) if C.dim() == 2 else (lambda rows: C[rows])
        qc, gc = self._lm(self._initial(x[glob]), x[glob], sub(glob))
        rot = self._root[:3]                                       # the free pelvis angles: unwrap
        known = list(qc.split([len(r) for r in rows]))
        grads = list(gc.split([len(r) for r in rows]))
        for k, qk in enumerate(known):
            turns = torch.round(torch.diff(qk[:, rot], dim=0) / (2 * torch.pi)).cumsum(0)
            qk[1:, rot] -= 2 * torch.pi * turns
        stride = self.stride
        while any(len(r) < T for r, T in zip(rows, lengths)):
            stride = max(stride // 2, 1)
            new, guess = [], []
            for r, qk, f in zip(rows, known, frames):
                pick = torch.ones(len(f), dtype=torch.bool, device=dev)
                pick[r] = False
                pick &= f % stride == 0
                new.append(pick.nonzero().squeeze(-1))
                guess.append(interpolate_frames(qk, r, len(f))[pick])
            glob = torch.cat([o + r for o, r in zip(starts, new)])
            if not len(glob):
                continue
            start = torch.maximum(torch.minimum(torch.cat(guess), self.hi), self.lo)
            solved, sg = (t.split([len(r) for r in new]) for t in self._lm(start, x[glob], sub(glob)))
            for k, (r, s, gk) in enumerate(zip(new, solved, sg)):
                merged = torch.cat([rows[k], r])
                order = torch.argsort(merged)
                rows[k], known[k] = merged[order], torch.cat([known[k], s])[order]
                grads[k] = torch.cat([grads[k], gk])[order]
        q, g = torch.cat(known), torch.cat(grads)
        held = self.fixed[None] | ((q <= self.lo) & (g >= 0)) | ((q >= self.hi) & (g <= 0))
        return q, held

    def _frame_scales(self, x: torch.Tensor, lengths: tuple[int, ...]) -> torch.Tensor | None:
        """Each frame's segment factors ``(N, S)`` (its motion's), or None at ``scale="fixed"``."""
        if self.scale != "bones":
            return None
        s = torch.stack([self.scale_factors(xi) for xi in x.split(lengths)])       # (M, S)
        return s.repeat_interleave(torch.tensor(lengths, device=x.device), 0)

    def fit(self, motions: list[torch.Tensor]) -> list[torch.Tensor]:
        """Coordinates ``[(T_i, n_q)]`` of motions of different lengths ``[(T_i, J, 3)]`` (metres,
        ``up`` as declared), all fitted in one batch (no gradient: for scoring)."""
        if not motions:
            return []
        for i, j in enumerate(motions):
            check_joints(j, self.skeleton.n_joints, what=f"motion {i}")
            if j.dim() != 3:
                raise MotionError(f"motion {i}: fit takes single motions (T, J, 3), got {tuple(j.shape)}")
        x = torch.cat([to_y_up(j.to(self.model.device, self.model.dtype), self.up) for j in motions])
        lengths = tuple(len(j) for j in motions)
        for i, xi in enumerate(x.split(lengths)):
            check_up(xi, self.skeleton, self.up)
        with torch.no_grad():
            q, _ = self._solve(x, lengths, self._weights_map(self._frame_scales(x, lengths)))
            return list(self.model.enforce_couplers(q).split(lengths))

    def forward(self, joints: torch.Tensor, lengths=None) -> torch.Tensor:
        """Coordinates ``(..., T, n_q)`` of joints ``(..., T, J, 3)`` (metres, ``up`` as declared);
        with ``scale="bones"`` of the model scaled to each motion's :meth:`scale_factors`.

        ``lengths`` (B,) for joints ``(B, T, J, 3)``: motion b is its first ``lengths[b]`` frames
        (at least 3), fitted on those alone (its stages, scale factors and solution are those of
        the motion by itself); its padded frames, whatever they hold, get its last frame's
        coordinates (:func:`~torchmsk.adapters.padding.hold`) and pass no gradient to the joints."""
        if lengths is None:
            check_joints(joints, self.skeleton.n_joints)
            x = to_y_up(joints.to(self.model.dtype), self.up)
            check_up(x.detach(), self.skeleton, self.up)
            lead, T = x.shape[:-2], x.shape[-3]
            x = x.reshape(-1, self.skeleton.n_joints, 3)
            lengths = (T,) * (len(x) // T)
            q = _ImplicitIK.apply(x, self._frame_scales(x, lengths), self, lengths)
            return self.model.enforce_couplers(q).reshape(lead + (q.shape[-1],))
        if not isinstance(joints, torch.Tensor) or joints.dim() != 4:
            shape = tuple(joints.shape) if isinstance(joints, torch.Tensor) else type(joints).__name__
            raise MotionError(f"with lengths, joints must be a (B, T, J, 3) tensor, got {shape}")
        B, T = joints.shape[:2]
        L = check_lengths(lengths, B, T, joints.device)
        inside = valid_frames(L, T)
        x = to_y_up(joints[inside].to(self.model.dtype), self.up)          # (N, J, 3) motion by motion
        check_joints(x, self.skeleton.n_joints)
        lengths = tuple(L.tolist())
        for xi in x.split(lengths):
            check_up(xi.detach(), self.skeleton, self.up)
        q = self.model.enforce_couplers(_ImplicitIK.apply(x, self._frame_scales(x, lengths), self, lengths))
        start = torch.cat([L.new_zeros(1), L.cumsum(0)[:-1]])
        return q[(start[:, None] + hold_index(L, T)).flatten()].reshape(B, T, q.shape[-1])
