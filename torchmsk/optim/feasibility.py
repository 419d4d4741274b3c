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

Everything is differentiable with respect to q, q̇, q̈ (moment arms with their second derivatives,
implicit gradients through the muscle equilibrium, envelope gradients through the QP).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..dynamics.contact import Balance, GroundContact
from ..dynamics.rnea import BodyLoads, body_wrenches, generalized_forces
from ..muscle.hill import HillMuscles
from .minnorm import regularized_feasibility
from .qp import solve_box_lsq

__all__ = ["Feasibility", "FeasibilityTerms", "actuated_coordinates", "PULL_LEVER"]

PULL_LEVER = 0.1  # m: a pulling / flight force counts like a moment with this lever in J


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
        actuators: the model's ideal coordinate actuators (name -> (coordinate index, min force,
            max force)) that share the QP with the muscles (e.g. torque-driven arms).
        regularization: ε (N·m)² of the Tikhonov term on normalised forces; 0 (default) solves the
            paper's QP exactly; ``qp_value`` carries its objective V/2.
        paths: where lengths and moment arms come from: None (default) the model's exact paths, or
            a :class:`~torchmsk.model.polynomial_paths.PolynomialPaths` fitted to them.
        compiled: run the hot functions through ``torch.compile`` (:mod:`torchmsk.compiling`):
            the QP's interior-point step, forward kinematics, both inverse-dynamics passes, the
            polynomial paths and rigid-tendon bounds.
    """

    def __init__(self, model, muscles: HillMuscles, contact: GroundContact | None, *, gravity=None,
                 loads: list[nn.Module] | None = None, actuators: list | None = None,
                 regularization: float = 0.0, paths: nn.Module | None = None, compiled: bool = False):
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
        cols, lo, hi = [], [], []
        for a in actuators or []:
            if a.type != "CoordinateActuator" or a.coordinate not in model.coordinate_index:
                continue
            k = model.coordinate_index[a.coordinate]
            if k not in act:
                continue
            cols.append(act.index(k))
            lo.append(a.min_control * a.optimal_force)
            hi.append(a.max_control * a.optimal_force)
        self.register_buffer("actuator_row", torch.tensor(cols, dtype=torch.long, device=model.device))
        self.register_buffer("actuator_lo", torch.tensor(lo, dtype=model.dtype, device=model.device))
        self.register_buffer("actuator_hi", torch.tensor(hi, dtype=model.dtype, device=model.device))
        self._x0 = None          # warm starts inside an optimisation: QP forces, fibre lengths
        self._fibers = None

    def kinematics(self, q: torch.Tensor):
        """The model's forward kinematics of ``q`` (compiled with ``compiled``)."""
        return self._kinematics(q)

    def external_loads(self, kin) -> BodyLoads | None:
        return BodyLoads.cat([f(kin) for f in self.loads])

    def forward(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, contact: torch.Tensor,
                warm_start: bool = True, kin=None) -> FeasibilityTerms:
        """Feasibility terms of the motion ``q, qd, qdd (T, n_q)`` with contact ``(T, K)`` bool;
        ``kin``: the model's :meth:`~torchmsk.Model.kinematics` of ``q`` if already computed."""
        model = self.model
        q = model.enforce_couplers(q)
        # one forward Newton–Euler pass; the ground's and other loads enter its backward pass
        wrenches = self._body_wrenches(model, q, qd, qdd, gravity=self.gravity, kin=kin)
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
        if self.paths is None:
            l_mt, r = model.moment_arms(q, create_graph=torch.is_grad_enabled())
            v_mt = -(r @ qd[..., None])[..., 0]
            A = r.index_select(-1, self.actuated).transpose(-1, -2)           # (T, n_act, M)
        else:   # the same, without the dense (T, M, n_q) moment arms
            l_mt, v_mt, A = self.paths.muscle_kinematics(q, qd, self.actuated, compiled=self.compiled)
        guess = self._fibers if (warm_start and self._fibers is not None
                                 and self._fibers.shape[1:] == l_mt.shape) else None
        f_min, f_max, fibers = self.muscles.bounds_and_fibers(l_mt, v_mt, guess=guess, compiled=self.compiled)
        self._fibers = fibers.detach()
        lo, hi = f_min, torch.maximum(f_max, f_min)
        if len(self.actuator_row):
            T = q.shape[0]
            cols = torch.zeros(T, len(self.actuated), len(self.actuator_row), dtype=q.dtype, device=q.device)
            cols[:, self.actuator_row, torch.arange(len(self.actuator_row))] = 1.0
            A = torch.cat([A, cols], -1)
            lo = torch.cat([lo, self.actuator_lo.expand(T, -1)], -1)
            hi = torch.cat([hi, self.actuator_hi.expand(T, -1)], -1)
        M = f_min.shape[-1]
        b = tau.index_select(-1, self.actuated)
        if self.regularization > 0:
            F0 = self.muscles.max_isometric_force
            scale = torch.cat([F0, torch.maximum(self.actuator_hi.abs(), self.actuator_lo.abs())])
            reg = regularized_feasibility(A, b, lo, hi, scale, self.regularization)
            return FeasibilityTerms(kin, tau, reg.residual, reg.x[..., :M], f_min, f_max, balance, extra,
                                    qp_value=reg.value)
        x0 = self._x0 if (warm_start and self._x0 is not None and self._x0.shape == lo.shape) else None
        sol = solve_box_lsq(A, b, lo, hi, x0=x0, on_fail="ignore", compiled=self.compiled)
        self._x0 = sol.x.detach()
        return FeasibilityTerms(kin, tau, sol.residual, sol.x[..., :M], f_min, f_max, balance, extra,
                                qp_value=0.5 * sol.value)
