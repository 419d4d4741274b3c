"""The motion converter's optimiser stages — Adam, Levenberg–Marquardt and L-BFGS — as functions of
one signature ``stage(converter, run)``, and :class:`ConversionRun`, the state of a conversion in
progress they share (its inputs, the best parameters seen, the history, the stopping test), which
:meth:`ConversionRun.state` / :meth:`ConversionRun.restore` make resumable to the same result an
uninterrupted conversion has. ``converter`` is the
:class:`~torchmsk.optim.converter.MotionConverter` (its settings, objective, Gauss–Newton system).
"""
from __future__ import annotations

import math
import time

import torch

from .feasibility import feasibility_metrics

__all__ = ["STAGES", "PHASES", "ConversionRun", "adam", "levenberg_marquardt", "lbfgs", "lbfgs_direction",
           "backtracking_line_search", "cpu_state"]


def cpu_state(x):
    """Tensors (in nested containers) detached and copied to the CPU: a checkpoint's state."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().clone()
    if isinstance(x, dict):
        return {k: cpu_state(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(cpu_state(v) for v in x)
    return x


class ConversionRun:
    """One conversion in progress: its inputs, the best parameters seen, the history and the
    stopping test, shared by the three optimiser stages; :meth:`state` and :meth:`restore` make
    it resumable."""

    def __init__(self, converter, traj, q_ref, contact, footprints, tf_ref, qdd_ref,
                 label, checkpoint):
        self.converter, self.traj = converter, traj
        self.q_ref, self.contact, self.footprints, self.tf_ref, self.qdd_ref = q_ref, contact, footprints, tf_ref, qdd_ref
        self.label, self.checkpoint = label, checkpoint
        self.params = [p for p in traj.parameters() if p.requires_grad]
        self.history: list[dict] = []
        self.stop, self.bar, self.elapsed = False, None, 0.0
        self.resumed_phase, self._resume, self._t0 = None, None, time.perf_counter()

    def objective(self):
        return self.converter.objective(self.traj, self.q_ref, self.contact, self.footprints, self.tf_ref,
                                        self.qdd_ref)

    def start(self, total0: float, J0: float) -> None:
        self.total0, self.J0 = total0, J0
        self.best_value, self.best = total0, [p.detach().clone() for p in self.params]

    def keep_best(self, value: float) -> None:
        if math.isfinite(value) and value < self.best_value:
            self.best_value, self.best = value, [p.detach().clone() for p in self.params]

    def record(self, total, J, terms, times_, stage) -> dict:
        s = self.converter.settings
        m = feasibility_metrics(terms, self.contact, times_.detach(), s.inside_tolerance)
        self.history.append({"iteration": len(self.history), "stage": stage, "objective": float(total), **m})
        if self.bar is not None:
            self.bar.set_postfix(J=f"{m['J']:.3g}", tau_ext=f"{m['tau_ext_rms']:.2f}",
                                 s=f"{m['balance_rms']:.2f}", inside=f"{m['zmp_inside_fraction']:.2f}")
            self.bar.update(1)
        return m

    def done(self, m: dict) -> bool:
        s = self.converter.settings
        return (m["tau_ext_rms"] <= s.target_tau_ext_rms and m["balance_rms"] <= s.target_balance_rms
                and m["zmp_inside_fraction"] >= s.target_inside and m["J"] <= 0.01 * self.J0)

    def resumed(self, phase: str) -> dict | None:
        """The resumed state if the conversion was interrupted in ``phase`` (once)."""
        if self._resume is None or self.resumed_phase != phase:
            return None
        r, self._resume = self._resume, None
        return r

    def iterated(self, phase: str, step: int, **optimizer) -> None:
        """An iteration is done: offer the state (``step``: the phase's next iteration)."""
        if self.checkpoint is not None:
            self.checkpoint(lambda: self.state(phase, step, optimizer))

    def state(self, phase: str, step: int, optimizer: dict) -> dict:
        return cpu_state({"label": self.label, "trajectory": self.traj.state_dict(), "phase": phase, "step": step,
                     "stop": self.stop, "J0": self.J0, "total0": self.total0, "best_value": self.best_value,
                     "best": self.best, "history": [dict(h) for h in self.history],
                     "warm": self.converter._warm_start(),
                     "elapsed": self.elapsed + time.perf_counter() - self._t0, **optimizer})

    def restore(self, state: dict) -> None:
        traj, device = self.traj, self.traj.delta.device
        traj.load_state_dict(state["trajectory"])
        self.start(state["total0"], state["J0"])
        self.best_value = state["best_value"]
        self.best = [b.to(device) for b in state["best"]]
        self.history = [dict(h) for h in state["history"]]
        self.stop, self.elapsed = state["stop"], state["elapsed"]
        self.converter._set_warm_start({k: None if v is None else v.to(device)
                                        for k, v in state["warm"].items()})
        self.resumed_phase, self._resume = state["phase"], state


def adam(converter, run: ConversionRun) -> None:
    """Adam steps with a short warm-up, then a cosine decay (large early steps would jolt the
    accelerations)."""
    s = converter.settings
    if not s.adam_steps:
        return
    opt = torch.optim.Adam(run.params, lr=s.adam_lr)
    sched = (torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=s.adam_lr, total_steps=s.adam_steps, pct_start=max(0.1, 2.5 / s.adam_steps),
        final_div_factor=20.0) if s.adam_steps >= 5 else None)
    first = 0
    if (r := run.resumed("adam")) is not None:
        opt.load_state_dict(r["optimizer"])
        if sched is not None:
            sched.load_state_dict(r["scheduler"])
        first = r["step"]
    for k in range(first, s.adam_steps):
        opt.zero_grad()
        total, J, terms, *_rest, times_ = run.objective()
        run.keep_best(float(total.detach()))  # the parameters that gave this value
        total.backward()
        opt.step()
        if sched is not None:
            sched.step()
        run.stop = run.done(run.record(total.detach(), J.detach(), terms, times_, "adam"))
        run.iterated("adam", s.adam_steps if run.stop else k + 1, optimizer=opt.state_dict(),
                     scheduler=None if sched is None else sched.state_dict())
        if run.stop:
            return


def levenberg_marquardt(converter, run: ConversionRun) -> None:
    """Levenberg–Marquardt iterations: a step is accepted when it lowers the objective (the
    damping then shrinks by 3, else grows by 4 and the step is tried again); the stage ends
    at a (local) minimum, on a relative improvement below 1e-6 or once feasible."""
    s = converter.settings
    if not s.lm_steps:
        return
    params = run.params
    if (r := run.resumed("lm")) is not None:
        damping, current, first = r["damping"], r["current"], r["step"]
    else:
        damping, first = s.lm_damping, 0
        with torch.no_grad():
            current = float(run.objective()[0])
    for k in range(first, s.lm_steps):
        H, g = converter._gauss_newton_system(run.traj, run.q_ref, run.contact, run.footprints, run.tf_ref,
                                         run.qdd_ref)
        saved = [p.detach().clone() for p in params]
        accepted = None
        while damping < 1e10:
            with torch.no_grad():
                for p, p0, dp in zip(params, saved, converter._lm_step(run.traj, H, g, damping)):
                    p.copy_(p0 + dp)
                trial = run.objective()
            value = float(trial[0])
            if math.isfinite(value) and value < current:
                accepted = trial
                damping = max(damping / 3.0, 1e-9)
                break
            damping *= 4.0
        if accepted is None:        # no decrease at any damping: a (local) minimum
            with torch.no_grad():
                for p, p0 in zip(params, saved):
                    p.copy_(p0)
            return
        total, J, terms, *_rest, times_ = accepted
        improvement = (current - float(total)) / max(current, 1e-300)
        current = float(total)
        run.keep_best(current)
        run.stop = run.done(run.record(total, J, terms, times_, "lm"))
        last = run.stop or improvement < 1e-6
        run.iterated("lm", s.lm_steps if last else k + 1, damping=damping, current=current)
        if last:
            return


def lbfgs(converter, run: ConversionRun) -> None:
    """L-BFGS iterations through autograd: the two-loop direction (:func:`lbfgs_direction`)
    from the last ``lbfgs_history`` steps, shortened so that no variable moves more than
    ``lbfgs_max_step``, then Armijo backtracking (:func:`backtracking_line_search`) that
    treats a non-finite value or gradient (a trial outside the domain: NaN) as too long a
    step. A direction that finds no decrease is retried as steepest descent with the history
    cleared; if that fails too the stage ends (a local minimum). Each iteration records the
    accepted point."""
    s = converter.settings
    if not s.lbfgs_steps:
        return
    params = run.params
    device = params[0].device
    if (r := run.resumed("lbfgs")) is not None:
        st = {k: [t.to(device) for t in v] if isinstance(v, list) else v.to(device) if torch.is_tensor(v) else v
              for k, v in r["optimizer"].items()}
        first = r["step"]
    else:
        value, (grad, _) = _value_and_gradient(run)
        if not math.isfinite(value):
            return
        st, first = {"s": [], "y": [], "value": value, "grad": grad}, 0
    for k in range(first, s.lbfgs_steps):
        x0 = _flat(p.detach() for p in params)
        found = None
        for history in ((st["s"], st["y"]), ([], [])) if st["s"] else (([], []),):
            d = lbfgs_direction(st["grad"], *history)

            def phi(t):
                with torch.no_grad():
                    _unflat(params, x0 + t * d)
                return _value_and_gradient(run)
            step = min(1.0, s.lbfgs_max_step / max(float(d.abs().max()), 1e-300))
            found = backtracking_line_search(phi, st["value"], float(st["grad"] @ d), step)
            if found is not None:
                break
        if found is None:           # no decrease along any direction: a (local) minimum
            with torch.no_grad():
                _unflat(params, x0)
            return
        t, value, (grad, (total, J, terms, times_)) = found
        if not history[0]:
            st["s"], st["y"] = [], []
        step_taken, change = t * d, grad - st["grad"]
        if float(step_taken @ change) > 1e-10 * float(step_taken.norm() * change.norm()):   # curvature
            st["s"] = (st["s"] + [step_taken])[-s.lbfgs_history:]
            st["y"] = (st["y"] + [change])[-s.lbfgs_history:]
        st["value"], st["grad"] = value, grad
        run.keep_best(value)
        last = run.done(run.record(total, J, terms, times_, "lbfgs"))
        run.iterated("lbfgs", s.lbfgs_steps if last else k + 1, optimizer=dict(st))
        if last:
            return


def _value_and_gradient(run: ConversionRun):
    """The objective at the current parameters and its gradient, flattened: ``(value,
    (gradient (P,), (total, J, terms, times)))``; value is +inf where the value or the
    gradient is not finite."""
    params = run.params
    with torch.enable_grad():
        total, J, terms, *_rest, times_ = run.objective()
        grads = torch.autograd.grad(total, params, allow_unused=True)
    grad = _flat(torch.zeros_like(p) if g is None else g for p, g in zip(params, grads))
    value = float(total.detach())
    if not (math.isfinite(value) and bool(torch.isfinite(grad).all())):
        value = math.inf
    return value, (grad, (total.detach(), J.detach(), terms, times_))


def _flat(tensors) -> torch.Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


def _unflat(params, x: torch.Tensor) -> None:
    """Copy the flat vector ``x`` into ``params`` (in their order)."""
    i = 0
    for p in params:
        p.copy_(x[i:i + p.numel()].reshape(p.shape))
        i += p.numel()


def lbfgs_direction(grad: torch.Tensor, s: list[torch.Tensor], y: list[torch.Tensor]) -> torch.Tensor:
    """The L-BFGS search direction ``−H g (P,)`` by the two-loop recursion (Nocedal & Wright,
    *Numerical Optimization*, Algorithm 7.4) from the steps ``s`` and gradient changes ``y``
    (oldest first, each with ``sᵀy > 0``), with ``H₀ = (sᵀy / yᵀy) I`` of the newest pair
    (``I`` without history: steepest descent)."""
    q = grad.clone()
    rho = [1.0 / (yi @ si) for si, yi in zip(s, y)]
    alpha = []
    for si, yi, ri in zip(reversed(s), reversed(y), reversed(rho)):
        alpha.append(ri * (si @ q))
        q = q - alpha[-1] * yi
    if s:
        q = q * ((s[-1] @ y[-1]) / (y[-1] @ y[-1]))
    for si, yi, ri, ai in zip(s, y, rho, reversed(alpha)):
        q = q + si * (ai - ri * (yi @ q))
    return -q


def backtracking_line_search(phi, value0: float, slope0: float, step: float, *, c1: float = 1e-4,
                             shrink: float = 0.5, max_trials: int = 30):
    """Armijo backtracking on ``φ(t) = f(x + t d)``: the first of ``step, step·shrink,
    step·shrink², …`` whose value is finite and at most ``value0 + c1 t slope0`` (sufficient
    decrease; ``slope0 = ∇f·d``). A non-finite value — a trial outside the objective's domain —
    counts as a failed trial, so the search backs off into the domain instead of stopping.

    ``phi(t)`` returns ``(value, payload)``. Returns ``(t, value, payload)`` of the accepted trial,
    or None if ``d`` is no descent direction (``slope0 >= 0``) or no trial within ``max_trials``
    is accepted."""
    if not slope0 < 0:
        return None
    t = step
    for _ in range(max_trials):
        value, payload = phi(t)
        if math.isfinite(value) and value <= value0 + c1 * t * slope0:
            return t, value, payload
        t *= shrink
    return None


PHASES = ("adam", "lm", "lbfgs")
STAGES = {"adam": adam, "lm": levenberg_marquardt, "lbfgs": lbfgs}
