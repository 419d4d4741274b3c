"""Static optimisation: muscle activations and forces that produce a motion's joint torques.

Per frame, ``min Σ_i w_i x_i²  s.t.  B x = τ,  l <= x <= u`` — muscles (and residual/reserve
actuators) share the generalized forces τ from inverse dynamics (paper, Appendix 1, eq. 14 as
equality constraints). Two criteria:

- ``"activation-squared"`` — OpenSim's StaticOptimization: x are activations (and actuator
  controls), B's muscle columns are moment arm × the rigid-tendon active force per unit activation
  (F0 f̃_L f̃_V cos α, no passive force; without cos α for Millard2012 muscles, as OpenSim 4.6
  computes it: :func:`opensim_force_per_activation`), bounds [min activation (0.01), 1]; the
  rows are the unconstrained coordinates (coupled ones folded, locked ones left out);
- ``"crowninshield"`` — the paper's criterion (Crowninshield & Brand 1981, n = 2): x are tendon
  forces with weights 1/PCSA² (PCSA ∝ F0: the objective is Σ (f/F0)²), bounded by the Hill model's
  f_min/f_max (eq. 7); activations then follow from the forces (Appendix 2).

The QP is solved by :func:`torchmsk.optim.minnorm.solve_min_norm` (a semismooth Newton method on
its dual, batched over frames). No gradient is propagated (the result is data for fatigue or
reporting, not an optimisation variable).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import ConfigError
from .minnorm import solve_min_norm

__all__ = ["StaticOptimizationResult", "static_optimization", "opensim_force_per_activation"]

# muscle classes whose OpenSim 4.6 calcInextensibleTendonActiveFiberForce (SO's force per unit
# activation) is the fibre's active force F0 f_L f_V, not its component along the tendon
FIBRE_FORCE_CLASSES = ("Millard2012EquilibriumMuscle",)


def opensim_force_per_activation(muscles, classes: list[str], l_mt: torch.Tensor, v_mt: torch.Tensor
                                 ) -> torch.Tensor:
    """What each muscle's activation multiplies in OpenSim's StaticOptimization, ``(..., M)``:
    :meth:`HillMuscles.active_force_per_activation` (F0 f̃_L f̃_V cos α of the rigid tendon, as
    Thelen2003Muscle does it), divided by cos α for :data:`FIBRE_FORCE_CLASSES`. Measured with
    OpenSim 4.6 on the scaled Rajagopal2016 (80 Millard2012EquilibriumMuscle) at a walk pose: the
    force per unit activation is F0 f̃_L within 0.25 % for every muscle while cos α goes down to
    0.88 — OpenSim's SO takes Millard muscles to be up to 1/cos α stronger along the tendon than
    they are; torchmsk reproduces that so that its SO is OpenSim's.

    Args:
        muscles: :class:`~torchmsk.muscle.hill.HillMuscles` (rigid tendon); classes: OpenSim class
            of each of its muscles; l_mt, v_mt: ``(..., M)`` lengths and lengthening speeds.
    """
    unit = muscles.active_force_per_activation(l_mt, v_mt)
    fibre = torch.tensor([c in FIBRE_FORCE_CLASSES for c in classes], device=unit.device)
    if not bool(fibre.any()):
        return unit
    l_m = muscles.rigid_fiber_length(l_mt)
    cos = torch.sqrt(1.0 - (muscles.fiber_height / l_m) ** 2)
    return torch.where(fibre, unit / cos, unit)


@dataclass
class StaticOptimizationResult:
    time: object                   # (T,) numpy
    activation: torch.Tensor       # (T, n_muscles)
    force: torch.Tensor            # (T, n_muscles) tendon forces, N
    controls: torch.Tensor         # (T, n_actuators) residual / reserve controls
    actuator_force: torch.Tensor   # (T, n_actuators) controls × optimal force
    residual: torch.Tensor         # (T, n_q) generalized force not produced (~0; 0 on coupled and locked coordinates)
    converged: torch.Tensor        # (T,) bool
    actuator_names: list[str]
    muscle_names: list[str]


def static_optimization(model, prepared, tau: torch.Tensor, *, muscles=None, actuators=None,
                        criterion: str = "activation-squared") -> StaticOptimizationResult:
    """Static optimisation over a prepared motion.

    Args:
        model: the :class:`torchmsk.Model`.
        prepared: :class:`~torchmsk.dynamics.tool.PreparedMotion` (q, q̇ at the solve times).
        tau: generalized forces ``(T, n_q)`` from inverse dynamics (with the external loads).
        muscles: a :class:`~torchmsk.muscle.hill.HillMuscles`; default the model's curve family
            with OpenSim SO's rigid tendon and no passive force for ``activation-squared``, and
            the paper's elastic tendon with passive force for ``crowninshield``.
        actuators: residual/reserve :class:`~torchmsk.dynamics.actuators.Actuator` list; default
            the model's own plus :func:`~torchmsk.dynamics.actuators.default_reserves`.
        criterion: ``"activation-squared"`` (OpenSim) or ``"crowninshield"`` (the paper).
    """
    from ..dynamics.actuators import check_actuators, default_reserves, from_model, generalized_columns
    from ..dynamics.rnea import fold_generalized
    from ..muscle.hill import HillMuscles, model_family
    if criterion not in ("activation-squared", "crowninshield"):
        raise ConfigError(f"criterion must be 'activation-squared' or 'crowninshield', got {criterion!r}")
    if muscles is None:
        family = model_family(model)
        paper = criterion == "crowninshield"
        muscles = HillMuscles(model.spec.muscles, family=family, tendon="elastic" if paper else "rigid",
                              passive=paper).to(device=model.device, dtype=model.dtype)
    if actuators is None:
        actuators = from_model(model) + default_reserves(model)
    check_actuators(model, actuators)
    q, qd = prepared.q, prepared.qd
    kin = model.kinematics(q, jacobians=True)
    l_mt, r = model.moment_arms(q, kin=kin)
    v_mt = -(r @ qd[..., None])[..., 0]
    tau = fold_generalized(model, q, tau)
    cols = generalized_columns(model, actuators, kin)                         # (T, n_q, n_a), folded
    # OpenSim's SO matches the accelerations of unconstrained coordinates only: coupled ones are
    # folded into their independent ones, locked ones held by their constraint's force
    locked = torch.tensor([c.locked for c in model.spec.coordinates], device=q.device)
    keep = ~model.dependent & ~locked
    lo_a = torch.tensor([a.min_control for a in actuators], dtype=q.dtype, device=q.device)
    hi_a = torch.tensor([a.max_control for a in actuators], dtype=q.dtype, device=q.device)
    T, M = l_mt.shape
    if criterion == "activation-squared":
        classes = {m.name: m.type for m in model.spec.muscles}
        unit = opensim_force_per_activation(muscles, [classes[n] for n in muscles.names], l_mt, v_mt)
        Bm = r.transpose(-1, -2) * unit[..., None, :]
        lo_m = muscles.min_activation.expand(T, M)
        hi_m = torch.ones_like(lo_m)
        wm = torch.ones_like(lo_m)
    else:
        f_min, f_max = muscles.bounds(l_mt, v_mt)
        Bm = r.transpose(-1, -2)
        lo_m, hi_m = f_min, torch.maximum(f_max, f_min)
        wm = (1.0 / muscles.max_isometric_force ** 2).expand(T, M)
    B = torch.cat([Bm, cols], -1)[:, keep]
    lo = torch.cat([lo_m, lo_a.expand(T, -1)], -1)
    hi = torch.cat([hi_m, hi_a.expand(T, -1)], -1)
    w = torch.cat([wm, torch.ones(T, len(actuators), dtype=q.dtype, device=q.device)], -1)
    sol = solve_min_norm(B.contiguous(), tau[:, keep].contiguous(), lo.contiguous(), hi.contiguous(),
                         w.contiguous())
    x = sol.x
    if criterion == "activation-squared":
        act = x[:, :M]
        force = act * unit
    else:
        force = x[:, :M]
        act = muscles.activation(force, l_mt, v_mt, clamp=True)
    controls = x[:, M:]
    residual = tau.new_zeros(tau.shape)
    residual[:, keep] = sol.residual
    return StaticOptimizationResult(prepared.time, act, force, controls,
                                    controls * torch.tensor([a.optimal_force for a in actuators],
                                                            dtype=q.dtype, device=q.device),
                                    residual, sol.converged, [a.name for a in actuators],
                                    list(muscles.names))
