"""The motion converter: spacetime optimisation of a motion until the body can perform it
(paper §7, eqs. 9–13).

Minimise, over the B-spline coefficients and the end time (eq. 12),

    J = ∫ ‖τ_ext‖² + ‖s‖² dt                                                   (eq. 11)

plus what keeps the answer the *same motion*: stance-foot contact points stay on their captured
footprints, coordinates stay inside their ranges, and a weak pull toward the reference motion. A
pulling or flight ground force counts in J as a moment with a 0.1 m lever. Adam first (robust to
the kinks of contact and bounds), then L-BFGS through autograd.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch

from .feasibility import Feasibility, FeasibilityTerms
from .trajectory import BSplineTrajectory

__all__ = ["ConvertSettings", "Conversion", "MotionConverter", "feasibility_metrics"]


@dataclass
class ConvertSettings:
    """Optimisation settings (the ``optim`` config group)."""
    adam_steps: int = 150
    adam_lr: float = 2e-3
    lbfgs_steps: int = 60
    lbfgs_history: int = 20
    footprint_weight: float = 1e5       # (N·m)² per m² of footprint drift, per contact point
    tracking_weight: float = 10.0       # (N·m)² per rad² (or m²) away from the reference
    acceleration_weight: float = 1e-3   # (N·m)² per (rad/s²)² of acceleration away from the reference
    limit_weight: float = 1e5           # (N·m)² per rad² beyond a coordinate's range
    time_weight: float = 1e4            # (N·m)² per relative change² of the duration
    free_end_time: bool = True
    translation_scale: float = 0.1      # m of a translation per rad of a rotation in the variables
    target_tau_ext_rms: float = 0.5     # stop early once all three targets are met
    target_balance_rms: float = 0.5
    target_inside: float = 0.995
    inside_tolerance: float = 1e-3      # m: a ZMP this close to the support polygon counts as inside
    progress: bool = True


@dataclass
class Conversion:
    """The result of one conversion."""
    trajectory: BSplineTrajectory
    times: torch.Tensor
    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor
    terms: FeasibilityTerms
    J_initial: float
    J_final: float
    objective_initial: float
    objective_final: float
    iterations: int
    wall_s: float
    history: list[dict] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)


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


class MotionConverter:
    """Converts motions for one :class:`~torchmsk.optim.feasibility.Feasibility` (model, muscles,
    world).

    Args:
        feasibility: the feasibility module.
        settings: :class:`ConvertSettings`.
    """

    def __init__(self, feasibility: Feasibility, settings: ConvertSettings | None = None):
        self.feasibility = feasibility
        self.settings = settings or ConvertSettings()
        m = feasibility.model
        self._lo = m.range_lo
        self._hi = m.range_hi
        free = ~(m.locked | m.dependent)
        self._free = free
        self._rot = torch.tensor([c.motion_type == "rotational" for c in m.spec.coordinates],
                                 device=m.device)

    def objective(self, traj: BSplineTrajectory, q_ref, contact, footprints, tf_ref, qdd_ref=None):
        """J and the regularisers for the trajectory; returns (total, J, terms, q, qd, qdd, times)."""
        s = self.settings
        q, qd, qdd = traj()
        terms = self.feasibility(q, qd, qdd, contact)
        times = traj.times()
        dt = (times[-1] - times[0]) / (len(times) - 1)
        f = terms.integrand()
        J = (f.sum() - 0.5 * (f[0] + f[-1])) * dt
        g = terms.integrand(margin=True)          # what the optimiser drives to zero
        J_opt = (g.sum() - 0.5 * (g[0] + g[-1])) * dt
        x = self.feasibility.contact.positions(terms.kin)
        drift = ((x - footprints) ** 2).sum(-1) * contact.to(x.dtype)
        reg = s.footprint_weight * drift.sum() * dt
        over = torch.relu(q - self._hi) + torch.relu(self._lo - q)
        reg = reg + s.limit_weight * (over[:, self._free] ** 2).sum() * dt
        reg = reg + s.tracking_weight * ((q - q_ref)[:, self._free] ** 2).sum() * dt
        if s.acceleration_weight and qdd_ref is not None:  # keeps the motion as smooth as its reference
            reg = reg + s.acceleration_weight * ((qdd - qdd_ref)[:, self._free] ** 2).sum() * dt
        if traj.log_duration.requires_grad:
            reg = reg + s.time_weight * ((traj.tf - tf_ref) / (tf_ref - traj.t0)) ** 2
        return J_opt + reg, J, terms, q, qd, qdd, times

    def convert(self, times, q_init: torch.Tensor, q_ref: torch.Tensor, contact: torch.Tensor,
                footprints: torch.Tensor, *, knot_spacing: float = 0.05,
                trajectory: BSplineTrajectory | None = None, label: str = "convert") -> Conversion:
        """Convert a motion.

        Args:
            times: ``(T,)`` sample times (uniform).
            q_init: ``(T, n_q)`` starting motion (e.g. the captured one, or a previous result).
            q_ref: ``(T, n_q)`` reference the weak pull tracks (the motion that must stay recognisable).
            contact: ``(T, K)`` bool contact of the contact points (held fixed).
            footprints: ``(T, K, 3)`` where the contact points must stay while in contact.
            trajectory: continue from this trajectory instead of fitting ``q_init``.
        """
        s = self.settings
        t0 = time.perf_counter()
        traj = trajectory or BSplineTrajectory.fit(times, q_init, knot_spacing=knot_spacing,
                                                   fixed_tf=not s.free_end_time,
                                                   scale=torch.where(self._rot, 1.0, s.translation_scale).to(q_init.dtype))
        if not s.free_end_time:
            traj.log_duration.requires_grad_(False)
        tf_ref = float(times[-1])
        contact = contact.bool()
        with torch.no_grad():  # the reference's accelerations, from its own spline fit
            qdd_ref = BSplineTrajectory.fit(times, q_ref, knot_spacing=knot_spacing)()[2]
        params = [p for p in traj.parameters() if p.requires_grad]
        history: list[dict] = []
        with torch.no_grad():
            total0, J0, terms0, *_ = self.objective(traj, q_ref, contact, footprints, tf_ref, qdd_ref)
        bar = None
        if s.progress:
            from tqdm import tqdm
            bar = tqdm(total=s.adam_steps + s.lbfgs_steps, desc=label, unit="it", leave=False)

        def record(total, J, terms, times_, stage):
            m = feasibility_metrics(terms, contact, times_.detach(), s.inside_tolerance)
            history.append({"iteration": len(history), "stage": stage, "objective": float(total), **m})
            if bar is not None:
                bar.set_postfix(J=f"{m['J']:.3g}", tau_ext=f"{m['tau_ext_rms']:.2f}",
                                s=f"{m['balance_rms']:.2f}", inside=f"{m['zmp_inside_fraction']:.2f}")
                bar.update(1)
            return m

        def done(m):
            return (m["tau_ext_rms"] <= s.target_tau_ext_rms and m["balance_rms"] <= s.target_balance_rms
                    and m["zmp_inside_fraction"] >= s.target_inside and m["J"] <= 0.01 * float(J0))

        stop = False
        best_value, best = float(total0), [p.detach().clone() for p in params]

        def keep_best(value):
            nonlocal best_value, best
            if math.isfinite(value) and value < best_value:
                best_value, best = value, [p.detach().clone() for p in params]
        if params and s.adam_steps:
            opt = torch.optim.Adam(params, lr=s.adam_lr)
            # a short warm-up, then a cosine decay: large early steps would jolt the accelerations
            sched = (torch.optim.lr_scheduler.OneCycleLR(
                opt, max_lr=s.adam_lr, total_steps=s.adam_steps, pct_start=max(0.1, 2.5 / s.adam_steps),
                final_div_factor=20.0) if s.adam_steps >= 5 else None)
            for _ in range(s.adam_steps):
                opt.zero_grad()
                total, J, terms, *_rest, times_ = self.objective(traj, q_ref, contact, footprints, tf_ref, qdd_ref)
                keep_best(float(total.detach()))  # the parameters that gave this value
                total.backward()
                opt.step()
                if sched is not None:
                    sched.step()
                if done(record(total.detach(), J.detach(), terms, times_, "adam")):
                    stop = True
                    break
        if params and s.lbfgs_steps and not stop:
            opt = torch.optim.LBFGS(params, lr=1.0, max_iter=1, history_size=s.lbfgs_history,
                                    line_search_fn="strong_wolfe")
            for _ in range(s.lbfgs_steps):
                state = {}

                def closure():
                    opt.zero_grad()
                    total, J, terms, *_rest, times_ = self.objective(traj, q_ref, contact, footprints, tf_ref, qdd_ref)
                    total.backward()
                    for p in params:  # L-BFGS flattens gradients with view()
                        p.grad = p.grad.contiguous()
                    state.update(total=total.detach(), J=J.detach(), terms=terms, times=times_)
                    return total
                try:
                    opt.step(closure)
                except ValueError:       # a line-search trial left the feasible domain (NaN)
                    break
                value = float(state["total"])
                if not math.isfinite(value):
                    break
                keep_best(value)
                m = record(state["total"], state["J"], state["terms"], state["times"], "lbfgs")
                if done(m):
                    break
        with torch.no_grad():            # the best parameters seen (optimisers may end worse)
            for p, b in zip(params, best):
                p.copy_(b)
        if bar is not None:
            bar.close()
        with torch.no_grad():
            total, J, terms, q, qd, qdd, times_ = self.objective(traj, q_ref, contact, footprints, tf_ref, qdd_ref)
        metrics = feasibility_metrics(terms, contact, times_, s.inside_tolerance)
        return Conversion(traj, times_, q, qd, qdd, terms, float(J0), float(J), float(total0),
                          float(total), len(history), time.perf_counter() - t0, history, metrics)
