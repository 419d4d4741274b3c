"""The paper's feasibility measure of a motion (§6–7, eqs. 7, 8, 10, 11), as one ``nn.Module``.

For coordinates q, q̇, q̈ over T frames and the frames' ground contact:

1. inverse dynamics gives the wrench the motion needs from the ground (and any external loads such
   as springs, and any gravity) — eq. 10;
2. the ground model (:class:`~torchmsk.dynamics.contact.GroundContact`) gives the zero-moment
   point, the balance violation s = τ+ (eq. 8) and the ground reactions split between the feet;
3. inverse dynamics with those reactions gives the joint torques τ;
4. the Hill muscles give f_min, f_max (eq. 7) at the motion's musculotendon lengths and speeds, and
   the feasibility QP (§7) gives τ_ext = A f* − τ, the torque no muscle (or actuator) can make.

With ``regularization`` ε > 0 the QP gains the term ½ ε Σ (f/F0)² (Tikhonov; see
:func:`~torchmsk.optim.minnorm.regularized_feasibility`): its value is then continuously
differentiable even where muscles share a moment arm (arm26's triceps heads), which a loss inside
a learning loop wants. ``FeasibilityTerms.qp_value`` carries the QP's value either way and the
integrand uses it, so J is differentiated by the envelope theorem.

Ideal actuators (OpenSim's CoordinateActuator, PointActuator, TorqueActuator) share the QP with
the muscles: their generalized-force columns per frame (:func:`~torchmsk.dynamics.actuators.
generalized_columns`, restricted to the actuated coordinates) with force bounds
min_control·F_opt .. max_control·F_opt. The box QP needs finite bounds: an infinite control (the
model's own ideal arm and lumbar actuators of Rajagopal2016 are ±∞ × 10) is bounded at
±``max_torque`` (default :data:`ACTUATOR_CAP`). τ_ext then counts only what neither muscles nor
actuators within their bounds can make. Residual forces and moments on the root body drive none of
the actuated coordinates (the root's six are the ground's job, measured by the balance term) and
so change nothing here.

Everything is differentiable with respect to q, q̇, q̈ (moment arms with their second derivatives,
implicit gradients through the muscle equilibrium, envelope gradients through the QP).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import nn

from ..dynamics.actuators import Actuator, check_actuators, from_model, generalized_columns
from ..dynamics.contact import Balance, GroundContact
from ..dynamics.rnea import BodyLoads, body_wrenches, generalized_forces
from ..errors import ConfigError
from ..muscle.hill import HillMuscles
from .minnorm import regularized_feasibility
from .qp import solve_box_lsq

__all__ = ["Feasibility", "FeasibilityTerms", "actuated_coordinates", "feasibility_metrics", "PULL_LEVER", "ACTUATOR_CAP",
           "crossed_coordinates", "unmuscled_actuators", "bounded_actuators", "select_actuators"]

PULL_LEVER = 0.1  # m: a pulling / flight force counts like a moment with this lever in J
# N·m (N for a PointActuator): the bound of an infinite control, and the default bound of the
# actuators made for coordinates no muscle crosses. The bound OpenSim's own reserve files and
# torchmsk's default_reserves give (±1000 × optimal force 1): beyond any human joint's strength,
# so an ideal actuator stays ideal for human motions while the box QP gets a finite box.
ACTUATOR_CAP = 1000.0


@dataclass
class FeasibilityTerms:
    kin: object                      # Kinematics at the frames
    tau: torch.Tensor                # (T, n_q) generalized forces with the ground reactions
    tau_ext: torch.Tensor            # (T, n_act) torque no muscle can make (actuated coordinates)
    muscle_force: torch.Tensor       # (T, M) the QP's muscle forces f*
    f_min: torch.Tensor              # (T, M)
    f_max: torch.Tensor              # (T, M)
    balance: Balance | None          # ZMP, s, force_residual, ground loads (None: no ground model)
    extra_loads: BodyLoads | None    # springs and other external loads
    # (T,) the QP's value V/2: ½‖τ_ext‖² (+ ½ε Σ (f/F0)² when regularised). Sums of it are
    # differentiated by the envelope theorem (no implicit differentiation through the active set)
    qp_value: torch.Tensor
    # (T, n_actuators) the QP's actuator forces/torques (control × optimal force; None: no actuators)
    actuator_force: torch.Tensor | None = None

    def integrand(self, margin: bool = False) -> torch.Tensor:
        """Per-frame ‖τ_ext‖² + ‖s‖² + (lever·‖pulling force‖)² ``(T,)`` (eq. 11's integrand);
        with ``margin`` the balance violation is measured against the shrunk support polygon."""
        out = 2.0 * self.qp_value
        if self.balance is None:
            return out
        s = self.balance.s_margin if margin else self.balance.s
        return out + (s ** 2).sum(-1) + (PULL_LEVER ** 2) * (self.balance.force_residual ** 2).sum(-1)


def actuated_coordinates(model) -> list[int]:
    """Coordinates whose generalized forces muscles (or actuators) must supply: independent,
    unlocked, and not moved by a joint on ground (the root's six are the ground's job)."""
    root = {c for j in model.spec.joints if j.parent.body == "ground" for c in j.coordinates}
    dependent = {c.dependent for c in model.spec.couplers}
    return [i for i, c in enumerate(model.spec.coordinates)
            if c.name not in root and c.name not in dependent and not c.locked]


def crossed_coordinates(model) -> set[str]:
    """Independent coordinates some muscle crosses: those of every joint on the tree path between
    two bodies the muscle's path points or wrap objects are fixed on, of its moving points'
    functions and conditional points' ranges — each dependent one counted as its independent one."""
    parent_joint = {j.child.body: j for j in model.spec.joints}
    wrap_body = {w.name: b.name for b in model.spec.bodies for w in b.wrap_objects}

    def to_root(body):
        chain = []
        while body in parent_joint:
            chain.append(parent_joint[body])
            body = parent_joint[body].parent.body
        return chain

    out = set()
    for m in model.spec.muscles:
        bodies = {p.frame.body for p in m.path} | {wrap_body[w.wrap_object] for w in m.wraps
                                                   if w.wrap_object in wrap_body}
        chains = [to_root(b) for b in bodies]
        common = set.intersection(*[{j.name for j in c} for c in chains]) if chains else set()
        for c in chains:
            for j in c:
                if j.name not in common:
                    out |= set(j.coordinates) | {a.coordinate for a in j.axes if a.coordinate}
        for p in m.path:
            out |= {c for c in (p.coordinates or ()) if c} | ({p.coordinate} if p.coordinate else set())
    independent = {c.dependent: c.independent for c in model.spec.couplers}
    for _ in range(len(independent)):           # a coupler chain folds onto its first coordinate
        out |= {independent[c] for c in out if c in independent}
    return out - set(independent)


def unmuscled_actuators(model, bound: float = ACTUATOR_CAP, existing: list[Actuator] = ()) -> list[Actuator]:
    """An ideal torque actuator (CoordinateActuator ``unmuscled_<coordinate>``, optimal force 1,
    controls ±``bound`` N·m or N) on each actuated coordinate (:func:`actuated_coordinates`) that no
    muscle crosses (:func:`crossed_coordinates`) and no CoordinateActuator of ``existing`` drives."""
    if not (bound > 0 and math.isfinite(bound)):
        raise ValueError(f"the unmuscled actuators' bound must be a positive finite number, got {bound}")
    crossed = crossed_coordinates(model)
    driven = {a.coordinate for a in existing if a.type == "CoordinateActuator"}
    return [Actuator(f"unmuscled_{name}", "CoordinateActuator", 1.0, -bound, bound, coordinate=name,
                     where="unmuscled coordinate (no muscle crosses it)")
            for name in (model.coordinate_names[i] for i in actuated_coordinates(model))
            if name not in crossed and name not in driven]


def bounded_actuators(actuators: list[Actuator], max_torque: float = ACTUATOR_CAP) -> list[Actuator]:
    """The actuators with every infinite force bound (control × optimal force) at ±``max_torque``;
    finite bounds as they are."""
    if not (max_torque > 0 and math.isfinite(max_torque)):
        raise ValueError(f"max_torque must be a positive finite number, got {max_torque}")
    out = []
    for a in actuators:
        cap = max_torque / a.optimal_force
        lo = -cap if math.isinf(a.min_control) else a.min_control
        hi = cap if math.isinf(a.max_control) else a.max_control
        out.append(dataclasses.replace(a, min_control=min(lo, hi), max_control=max(lo, hi)))
    return out


def select_actuators(model, which="unmuscled", *, bound: float = ACTUATOR_CAP) -> list[Actuator]:
    """The actuators an option names: None (none: the paper's measure, muscles only), ``"model"``
    (the model's own ideal actuators), ``"unmuscled"`` (the model's own plus
    :func:`unmuscled_actuators` with ``bound``), or a list of :class:`Actuator` (checked against the
    model)."""
    if which is None:
        return []
    if isinstance(which, str):
        if which not in ("model", "unmuscled"):
            raise ConfigError(f"actuators must be None, 'model', 'unmuscled' or a list of Actuator, got {which!r}")
        own = from_model(model)
        return own + (unmuscled_actuators(model, bound, own) if which == "unmuscled" else [])
    acts = list(which)
    if not all(isinstance(a, Actuator) for a in acts):
        raise ConfigError("actuators: a list must hold torchmsk.dynamics.actuators.Actuator records "
                          "(read_actuators(FILE), from_model(model), ...)")
    check_actuators(model, acts)
    return acts


class Feasibility(nn.Module):
    """Feasibility terms of motions for one model, world and muscle state.

    Args:
        model: the :class:`torchmsk.Model`.
        muscles: :class:`~torchmsk.muscle.hill.HillMuscles` (their ``strength`` carries fatigue or
            injury).
        contact: :class:`~torchmsk.dynamics.contact.GroundContact`, or None for a model held by
            its root joint (e.g. an arm welded to ground): no ground model, no balance terms.
        gravity: ``(3,)`` gravity in ground (default the model's).
        loads: modules mapping :class:`~torchmsk.model.Kinematics` to :class:`BodyLoads`
            (e.g. :class:`~torchmsk.dynamics.loads.Spring`).
        actuators: ideal actuators (:class:`~torchmsk.dynamics.actuators.Actuator`: coordinate,
            point, torque) that share the QP with the muscles (e.g. torque-driven arms), with force
            bounds min_control·F_opt .. max_control·F_opt; a CoordinateActuator on a coordinate
            that is not actuated (locked, the root's) drives nothing and is left out (listed in
            ``idle_actuators``).
        max_torque: the bound (N·m, N) of an infinite control (:func:`bounded_actuators`).
        regularization: ε (N·m)² of the Tikhonov term on normalised forces; 0 (default) solves the
            paper's QP exactly; ``qp_value`` carries its objective V/2.
        paths: where lengths and moment arms come from: None (default) the model's exact paths, or
            a :class:`~torchmsk.model.polynomial_paths.PolynomialPaths` fitted to them.
        compiled: run the hot functions through ``torch.compile`` (:mod:`torchmsk.compiling`):
            the QP's interior-point step, forward kinematics, both inverse-dynamics passes, the
            polynomial paths and rigid-tendon bounds.
    """

    def __init__(self, model, muscles: HillMuscles, contact: GroundContact | None, *, gravity=None,
                 loads: list[nn.Module] | None = None, actuators: list[Actuator] | None = None,
                 max_torque: float = ACTUATOR_CAP, regularization: float = 0.0, paths: nn.Module | None = None,
                 compiled: bool = False):
        super().__init__()
        self.paths = paths
        self.compiled = bool(compiled)
        if self.compiled:
            from ..compiling import compiled as compile_fn
            self._kinematics, self._body_wrenches, self._generalized_forces = (
                compile_fn(model.kinematics), compile_fn(body_wrenches), compile_fn(generalized_forces))
        else:
            self._kinematics, self._body_wrenches, self._generalized_forces = (
                model.kinematics, body_wrenches, generalized_forces)
        if not regularization >= 0:
            raise ValueError(f"regularization must be >= 0, got {regularization}")
        self.regularization = float(regularization)
        self.model, self.muscles, self.contact = model, muscles, contact
        g = model.gravity if gravity is None else torch.as_tensor(gravity, dtype=model.dtype,
                                                                     device=model.device)
        self.register_buffer("gravity", g.clone())
        self.loads = nn.ModuleList(loads or [])
        act = actuated_coordinates(model)
        self.register_buffer("actuated", torch.tensor(act, dtype=torch.long, device=model.device))
        acts = bounded_actuators(actuators or [], max_torque)
        check_actuators(model, acts)
        dependent = {c.dependent for c in model.spec.couplers}
        names = set(model.coordinate_names[i] for i in act)
        idle = [a for a in acts if a.type == "CoordinateActuator" and a.coordinate not in names
                and a.coordinate not in dependent]
        self.idle_actuators = [a.name for a in idle]
        self.actuators = [a for a in acts if a.name not in self.idle_actuators]
        self._unit = [dataclasses.replace(a, optimal_force=1.0) for a in self.actuators]   # columns per N·m (N)
        # columns that need the frame's Jacobians (a point or torque actuator, or a coordinate
        # actuator on a coupled coordinate); the others are constant unit columns
        self._posed = any(a.type != "CoordinateActuator" or a.coordinate in dependent for a in self.actuators)
        self.register_buffer("actuator_lo", torch.tensor([a.min_control * a.optimal_force for a in self.actuators],
                                                         dtype=model.dtype, device=model.device))
        self.register_buffer("actuator_hi", torch.tensor([a.max_control * a.optimal_force for a in self.actuators],
                                                         dtype=model.dtype, device=model.device))
        self._x0 = None          # warm starts inside an optimisation: QP forces, fibre lengths
        self._fibers = None

    def kinematics(self, q: torch.Tensor):
        """The model's forward kinematics of ``q`` (compiled with ``compiled``), with the joints'
        motion when the exact paths need it for moment arms: computed once, shared by the
        dynamics, the contact and the paths (pass it to :meth:`forward`)."""
        if self.paths is None:
            return self._kinematics(q, jacobians="joints")
        return self._kinematics(q)

    @property
    def actuator_names(self) -> list[str]:
        return [a.name for a in self.actuators]

    def actuator_columns(self, q: torch.Tensor, kin=None) -> torch.Tensor:
        """Generalized force per unit force of each actuator on the actuated coordinates,
        ``(..., n_act, n_actuators)`` (coupled coordinates folded onto their independent ones);
        ``kin``: the kinematics of ``q`` if at hand (used when no column needs Jacobians)."""
        if self._posed:
            kin = self.model.kinematics(q, jacobians=True)
        elif kin is None:
            kin = self.model.kinematics(q)
        return generalized_columns(self.model, self._unit, kin).index_select(-2, self.actuated)

    def external_loads(self, kin) -> BodyLoads | None:
        return BodyLoads.cat([f(kin) for f in self.loads])

    def forward(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, contact: torch.Tensor,
                warm_start: bool = True, kin=None) -> FeasibilityTerms:
        """Feasibility terms of the motion ``q, qd, qdd (T, n_q)`` with contact ``(T, K)`` bool;
        ``kin``: :meth:`kinematics` of ``q`` if already computed (computed here otherwise)."""
        model = self.model
        q = model.enforce_couplers(q)
        if self.paths is None and (kin is None or kin.joint_w is None):
            kin = self.kinematics(q)                    # the moment arms need the joints' motion
        # one forward Newton–Euler pass; the ground's and other loads enter its backward pass
        wrenches = self._body_wrenches(model, q, qd, qdd, gravity=self.gravity, kin=kin)
        if kin is None:
            kin = wrenches.kinematics()
        extra = self.external_loads(kin)
        if self.contact is None:
            balance = None
            tau = self._generalized_forces(model, wrenches, loads=extra, fold=True)
        else:
            force, moment = wrenches.net_wrench(extra)
            balance = self.contact.balance(kin, force, moment, contact, model.center_of_mass(q, kin=kin),
                                           self.gravity)
            tau = self._generalized_forces(model, wrenches, loads=BodyLoads.cat([balance.loads, extra]),
                                           fold=True)
        paths = model if self.paths is None else self.paths                   # exact or polynomial
        l_mt, v_mt, A = paths.muscle_kinematics(q, qd, self.actuated, kin=kin, compiled=self.compiled,
                                                create_graph=torch.is_grad_enabled())  # A (T, n_act, M)
        guess = self._fibers if (warm_start and self._fibers is not None
                                 and self._fibers.shape[1:] == l_mt.shape) else None
        f_min, f_max, fibers = self.muscles.bounds_and_fibers(l_mt, v_mt, guess=guess, compiled=self.compiled)
        self._fibers = fibers.detach()
        lo, hi = f_min, torch.maximum(f_max, f_min)
        if self.actuators:
            T = q.shape[0]
            A = torch.cat([A, self.actuator_columns(q, kin)], -1)
            lo = torch.cat([lo, self.actuator_lo.expand(T, -1)], -1)
            hi = torch.cat([hi, self.actuator_hi.expand(T, -1)], -1)
        M = f_min.shape[-1]
        b = tau.index_select(-1, self.actuated)
        if self.regularization > 0:
            F0 = self.muscles.max_isometric_force
            scale = torch.cat([F0, torch.maximum(self.actuator_hi.abs(), self.actuator_lo.abs())])
            reg = regularized_feasibility(A, b, lo, hi, scale, self.regularization)
            return FeasibilityTerms(kin, tau, reg.residual, reg.x[..., :M], f_min, f_max, balance, extra,
                                    qp_value=reg.value, actuator_force=self._actuator_force(reg.x, M))
        x0 = self._x0 if (warm_start and self._x0 is not None and self._x0.shape == lo.shape) else None
        sol = solve_box_lsq(A, b, lo, hi, x0=x0, on_fail="ignore", compiled=self.compiled)
        self._x0 = sol.x.detach()
        return FeasibilityTerms(kin, tau, sol.residual, sol.x[..., :M], f_min, f_max, balance, extra,
                                qp_value=0.5 * sol.value, actuator_force=self._actuator_force(sol.x, M))

    def _actuator_force(self, x: torch.Tensor, M: int) -> torch.Tensor | None:
        return x[..., M:] if self.actuators else None


def feasibility_metrics(terms: FeasibilityTerms, contact: torch.Tensor, times: torch.Tensor,
                        inside_tolerance: float = 1e-3) -> dict:
    """The report's numbers: J (eq. 11), τ_ext RMS / max (N·m), balance RMS (N·m), ZMP inside
    fraction (frames with contact), infeasible (pulling / flight) force RMS (N)."""
    dt = float((times[-1] - times[0]).detach()) / max(len(times) - 1, 1)
    f = terms.integrand().detach()
    J = float(((f.sum() - 0.5 * (f[0] + f[-1])) * dt).detach())
    b = terms.balance
    dist = (b.zmp - b.cop).detach().norm(dim=-1)
    has_contact = contact.any(-1)
    inside = (dist <= inside_tolerance) & has_contact
    return {
        "J": J,
        "tau_ext_rms": float(terms.tau_ext.detach().pow(2).mean().sqrt()),
        "tau_ext_max": float(terms.tau_ext.detach().abs().max()),
        "balance_rms": float(b.s.detach().norm(dim=-1).pow(2).mean().sqrt()),
        "zmp_inside_fraction": float(inside.sum() / has_contact.sum().clamp(min=1)),
        "force_residual_rms": float(b.force_residual.detach().norm(dim=-1).pow(2).mean().sqrt()),
    }
