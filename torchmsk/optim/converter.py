"""The motion converter: spacetime optimisation of a motion until the body can perform it
(paper §7, eqs. 9–13).

Minimise, over the B-spline coefficients and the end time (eq. 12),

    J = ∫ ‖τ_ext‖² + ‖s‖² dt                                                   (eq. 11)

plus what keeps the answer the *same motion*: stance-foot contact points stay on their captured
footprints, coordinates stay inside their ranges, and a weak pull toward the reference motion. A
pulling or flight ground force counts in J as a moment with a 0.1 m lever.

The objective is a sum of squared per-frame residuals (:meth:`MotionConverter.residuals`), so
three optimisers apply, in this order: Adam (robust to the kinks of contact and bounds, and to a
poor start), Levenberg–Marquardt on the Gauss–Newton model (fast near a solution and on the
large posture changes an effect asks for: the Jacobian comes from one backward pass per
residual column, since frames are independent given their q, q̇, q̈), and L-BFGS through autograd.
Each stage stops once the motion is feasible (the ``target_*`` settings).

The three optimisers are stage functions of one signature (:mod:`torchmsk.optim.optimizers`:
``adam``, ``levenberg_marquardt``, ``lbfgs`` on a ``ConversionRun``: the inputs, best parameters,
history and stopping test they share). After every
iteration the caller's ``checkpoint`` may take the run's state (trajectory, optimiser state,
damping, best value, history, the feasibility module's warm starts); ``convert(resume=state)``
continues from it exactly, to the result the uninterrupted conversion has.

The optional terms (the friction cone, the lean a turned gravity asks for and its leaning start,
muscle effort, the trunk's orientation, comfort bands) are methods of the mixin
:class:`~torchmsk.optim.converter_terms.ConverterTerms`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch

from ..dynamics.rnea import coupled_derivatives
from ..errors import ConfigError
from .converter_terms import TORSO_BODIES, ConverterTerms, _rotation_between
from .feasibility import PULL_LEVER, Feasibility, FeasibilityTerms, feasibility_metrics
from .optimizers import PHASES, STAGES, ConversionRun, cpu_state
from .trajectory import BSplineTrajectory

__all__ = ["ConvertSettings", "Conversion", "MotionConverter", "feasibility_metrics", "cpu_state"]


@dataclass(frozen=True)
class ConvertSettings:
    """Optimisation settings (the ``optim`` config group). Their defaults are those of
    ``configs/optim/default.yaml`` (:func:`torchmsk.pipeline.config.default_settings`); the
    metadata give each value's range (checked where the config is parsed)."""
    adam_steps: int = field(metadata={"ge": 0})            # Adam steps first
    adam_lr: float = field(metadata={"gt": 0.0})
    lm_steps: int = field(metadata={"ge": 0})              # then Levenberg–Marquardt iterations
    lm_damping: float = field(metadata={"gt": 0.0})        # its initial damping (relative to the Gauss–Newton diagonal)
    lbfgs_steps: int = field(metadata={"ge": 0})           # then L-BFGS
    lbfgs_history: int = field(metadata={"ge": 1})
    footprint_weight: float = field(metadata={"ge": 0.0})  # (N·m)² per m² of footprint drift (and of swing depth below ground), per contact point
    tracking_weight: float = field(metadata={"ge": 0.0})   # (N·m)² per rad² (or m²) away from the reference
    acceleration_weight: float = field(metadata={"ge": 0.0})  # (N·m)² per (rad/s²)² of acceleration away from the reference
    limit_weight: float = field(metadata={"ge": 0.0})      # (N·m)² per rad² beyond a coordinate's range
    time_weight: float = field(metadata={"ge": 0.0})       # (N·m)² per relative change² of the duration
    free_end_time: bool
    translation_scale: float = field(metadata={"gt": 0.0})  # m of a translation per rad of a rotation in the variables
    target_tau_ext_rms: float = field(metadata={"ge": 0.0})  # stop early once all three targets are met
    target_balance_rms: float = field(metadata={"ge": 0.0})
    target_inside: float = field(metadata={"ge": 0.0, "le": 1.0})
    inside_tolerance: float = field(metadata={"ge": 0.0})  # m: a ZMP this close to the support polygon counts as inside
    friction_coefficient: float = field(metadata={"ge": 0.0})  # μ > 0: a ground force outside the friction cone
                                        # |f_t| <= μ f_n costs like a pulling force (0: no friction limit, the paper's ground)
    lean_weight: float = field(metadata={"ge": 0.0})       # (N·m)² per m² of the centre of mass's ground point along the
                                        # world's gravity away from the reference's along the model's own gravity
                                        # (0: off; a rotated gravity, a slope, then asks for the lean it needs)
    lean_start_steps: int = field(metadata={"ge": 0})      # with lean_weight > 0: L-BFGS iterations on the kinematic
                                        # residuals alone (footprints, ranges, reference, accelerations, lean) before the
                                        # optimisation: a leaning initial guess (0: off)
    effort_weight: float = field(metadata={"ge": 0.0})     # (N·m)² per unit Σ (f/F0)² of the QP's muscle forces (0: off)
    trunk_weight: float = field(metadata={"ge": 0.0})      # (N·m)² per unit² of the torso's up axis away from the
                                        # reference's, each against its own gravity (≈ per rad² of tilt; 0: off)
    comfort_weight: float = field(metadata={"ge": 0.0})    # (N·m)² per rad² (or m²) outside a coordinate's comfort band (0: off)
    comfort_fraction: float = field(metadata={"gt": 0.0, "le": 1.0})  # the band: this central fraction of the range
    comfort_bands: dict                                    # coordinate -> [lo, hi] in degrees (m for translations):
                                        # explicit bands, replacing the fraction's for those coordinates
    comfort_bands_about_mean: dict                         # coordinate -> X in degrees (m for translations): the band
                                        # [mean − X, mean + X] about the reference motion's mean (replacing the fraction's)
    lbfgs_max_step: float = field(metadata={"gt": 0.0})    # L-BFGS: largest change of any variable per iteration
                                        # (rad; translations in rad × translation_scale m, the duration relative)
    progress: bool = field(metadata={"hash": False})

    def validate(self, key: str) -> None:
        """The explicit comfort bands: finite ``[lo, hi]`` pairs with lo < hi; the bands about the
        reference's mean: finite half-widths > 0, each coordinate given one band only (names are
        checked against the model by :class:`MotionConverter`)."""
        def number(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        for name, band in self.comfort_bands.items():
            where = f"{key}.comfort_bands.{name}"
            if not (isinstance(band, (list, tuple)) and len(band) == 2 and all(number(v) for v in band)):
                raise ConfigError(f"{where}={band!r}: must be two finite numbers [lo, hi]")
            if not band[0] < band[1]:
                raise ConfigError(f"{where}={list(band)}: lo must be below hi")
        for name, half in self.comfort_bands_about_mean.items():
            where = f"{key}.comfort_bands_about_mean.{name}"
            if not (number(half) and half > 0):
                raise ConfigError(f"{where}={half!r}: must be a finite half-width > 0 (degrees; m for a translation)")
            if name in self.comfort_bands:
                raise ConfigError(f"{where}: {name} also has an explicit band ({key}.comfort_bands.{name}); give one")


# (N·m)²: the feasibility QP's Tikhonov term ½ ε Σ (f/F0)² while effort is optimised. It makes the
# QP's forces unique — for ε → 0 the least-effort forces among those making the QP's torque A f* —
# and smooth in the motion (the pure QP's f* is one point of a face of many: its effort jumps with
# the solver's tie-breaking, and finite differences of it do not converge). J then carries ε Σ (f/F0)²
# (~2e-3 (N·m)² per second on the captured walk); τ_ext moves by less than 1e-4 N·m there.
EFFORT_REGULARIZATION = 1e-4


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


class MotionConverter(ConverterTerms):
    """Converts motions for one :class:`~torchmsk.optim.feasibility.Feasibility` (model, muscles,
    world).

    Args:
        feasibility: the feasibility module.
        settings: :class:`ConvertSettings` (the shipped ones: :func:`torchmsk.pipeline.config.default_settings`).
    """

    def __init__(self, feasibility: Feasibility, settings: ConvertSettings):
        self.feasibility = feasibility
        self.settings = settings
        m = feasibility.model
        self._lo = m.range_lo
        self._hi = m.range_hi
        free = ~(m.locked | m.dependent)
        self._free = free
        self._rot = torch.tensor([c.motion_type == "rotational" for c in m.spec.coordinates],
                                 device=m.device)
        if settings.effort_weight > 0 and not feasibility.regularization > 0:
            raise ConfigError(f"optim.effort_weight={settings.effort_weight:g} needs the feasibility QP's Tikhonov term "
                              f"(Feasibility(..., regularization=EFFORT_REGULARIZATION)): without it the QP's "
                              f"muscle forces are not unique where muscles are redundant, and their effort is no "
                              f"function of the motion")
        if settings.comfort_weight > 0:
            self._comfort_lo, self._comfort_hi = self.comfort_band()
        if settings.trunk_weight > 0:
            self._torso = next((m.body_index[b] for b in TORSO_BODIES if b in m.body_index), None)
            if self._torso is None:
                raise ConfigError(f"optim.trunk_weight={settings.trunk_weight:g}: the model has no torso body "
                                  f"(none of {', '.join(TORSO_BODIES)}); set optim.trunk_weight=0")
            self._gravity_turn = _rotation_between(-feasibility.gravity, -m.gravity.to(feasibility.gravity))

    def residuals(self, q, qd, qdd, q_ref, contact, footprints, qdd_ref=None):
        """Per-frame residuals ``ρ (T, R)`` whose weighted squares make the objective:
        Σ_t w_t ‖ρ_t‖² with trapezoid weights w_t (s). Each frame's ρ_t depends on that frame's
        q, q̇, q̈ only. Columns: τ_ext (N·m), s with the margin (N·m), lever × pulling force (and,
        with ``friction_coefficient`` > 0, lever × the force outside the friction cone), then
        √weight × footprint drift (stance contact points) and depth below the ground (the others:
        a swing foot may not pass through the floor), range violation, distance to the reference,
        acceleration change and, with ``lean_weight`` > 0, the lean offset
        (:meth:`lean_offset`). Returns (ρ, terms)."""
        blocks, terms = self.residual_blocks(q, qd, qdd, q_ref, contact, footprints, qdd_ref)
        return torch.cat(blocks, -1), terms

    def residual_blocks(self, q, qd, qdd, q_ref, contact, footprints, qdd_ref=None):
        """:meth:`residuals` as separate blocks ``[(T, R_i)]`` (each with its own autograd graph:
        the feasibility terms, the footprints, then the cheap kinematic ones)."""
        s = self.settings
        terms = self.feasibility(q, qd, qdd, contact)
        b = terms.balance
        cols = [terms.tau_ext, b.s_margin, PULL_LEVER * b.force_residual]
        if s.friction_coefficient > 0:
            cols.append(PULL_LEVER * self.friction_excess(b, contact)[..., None])
        if s.effort_weight > 0:
            cols.append(math.sqrt(s.effort_weight) * self.effort(terms))
        cols += self.kinematic_blocks(terms.kin, q, qdd, q_ref, contact, footprints, qdd_ref)
        return [torch.cat(cols[:3], -1)] + cols[3:], terms

    def kinematic_blocks(self, kin, q, qdd, q_ref, contact, footprints, qdd_ref=None):
        """The residual blocks that need no dynamics ``[(T, R_i)]``: footprints and ground depth,
        range violation, reference, acceleration change and (``lean_weight`` > 0) lean."""
        s = self.settings
        cols = []
        x = self.feasibility.contact.positions(kin)
        stance = contact[..., None].to(x.dtype)
        below = torch.relu(-self.feasibility.contact.plane.height(x)) * (1.0 - stance[..., 0])
        cols.append(math.sqrt(s.footprint_weight) * torch.cat([((x - footprints) * stance).flatten(-2), below], -1))
        over = torch.relu(q - self._hi) + torch.relu(self._lo - q)
        cols.append(math.sqrt(s.limit_weight) * over[:, self._free])
        cols.append(math.sqrt(s.tracking_weight) * (q - q_ref)[:, self._free])
        if s.acceleration_weight and qdd_ref is not None:  # keeps the motion as smooth as its reference
            cols.append(math.sqrt(s.acceleration_weight) * (qdd - qdd_ref)[:, self._free])
        if s.lean_weight > 0:
            cols.append(math.sqrt(s.lean_weight) * self.lean_offset(q, q_ref, kin))
        if s.trunk_weight > 0:
            cols.append(math.sqrt(s.trunk_weight) * self.trunk_offset(kin, q_ref))
        if s.comfort_weight > 0:
            lo, hi = self.comfort_limits(q_ref)
            out = torch.relu(q - hi) + torch.relu(lo - q)
            cols.append(math.sqrt(s.comfort_weight) * out[:, self._free])
        return cols

    @staticmethod
    def _frame_weights(times: torch.Tensor) -> torch.Tensor:
        """Trapezoid weights ``(T,)`` of a uniform grid (they follow the end time)."""
        T = len(times)
        dt = (times[-1] - times[0]) / (T - 1)
        w = torch.ones(T, dtype=times.dtype, device=times.device)
        w[0] = w[-1] = 0.5
        return w * dt

    def _time_residual(self, traj: BSplineTrajectory, tf_ref: float) -> torch.Tensor:
        return math.sqrt(self.settings.time_weight) * (traj.tf - tf_ref) / (tf_ref - traj.t0)

    def objective(self, traj: BSplineTrajectory, q_ref, contact, footprints, tf_ref, qdd_ref=None):
        """The objective and J (eq. 11); returns (total, J, terms, q, qd, qdd, times), with q, q̇, q̈
        of the coupled coordinates following their couplers (the spline's own values for them are
        no variables: no residual depends on them, so no optimiser moves them)."""
        q, qd, qdd = coupled_derivatives(self.feasibility.model, *traj())
        rho, terms = self.residuals(q, qd, qdd, q_ref, contact, footprints, qdd_ref)
        times = traj.times()
        w = self._frame_weights(times)
        total = (w * (rho ** 2).sum(-1)).sum()
        if traj.log_duration.requires_grad:
            total = total + self._time_residual(traj, tf_ref) ** 2
        J = (w * terms.integrand()).sum()
        return total, J, terms, q, qd, qdd, times

    def _gauss_newton_system(self, traj: BSplineTrajectory, q_ref, contact, footprints, tf_ref, qdd_ref):
        """The objective's Gauss–Newton matrix ``H = JᵀJ`` and gradient ``g = Jᵀr`` over the
        trajectory's variables (``delta`` flattened, then ``log_duration`` if free).

        Frames are independent given their q, q̇, q̈, so the Jacobian of every residual column
        with respect to all frames' (q, q̇, q̈) is the gradient of the column's sum: one backward
        pass per residual block, batched over the block's columns (``is_grads_batched``: the
        columns' passes as one, a few large ops instead of a pass of ~10⁴ small ones per column);
        the B-spline basis (four control points per frame) and the end time's scaling of q̇, q̈
        chain it to the variables, and each frame adds its local 4·n_q (+1) block to H."""
        with torch.no_grad():
            q0, qd0, qdd0 = traj()
        q, qd, qdd = (t.detach().clone().requires_grad_() for t in (q0, qd0, qdd0))
        with torch.enable_grad():
            blocks, _ = self.residual_blocks(q, qd, qdd, q_ref, contact, footprints, qdd_ref)
            rho = torch.cat(blocks, -1).detach()
            R = rho.shape[-1]
            jac = torch.zeros(rho.shape[0], R, 3, q.shape[-1], dtype=q.dtype, device=q.device)
            col = 0
            for block in blocks:      # one batched backward pass per block, through its graph only
                width = block.shape[-1]
                if block.requires_grad:   # cotangent i: the sum of column i over the frames
                    eye = torch.eye(width, dtype=block.dtype, device=block.device)[:, None, :].expand(width, *block.shape)
                    grads = torch.autograd.grad(block, (q, qd, qdd), eye, allow_unused=True, retain_graph=True,
                                                is_grads_batched=True)
                    for k, g in enumerate(grads):                       # g (width, T, n_q)
                        if g is not None:
                            jac[:, col:col + width, k] = g.transpose(0, 1)
                col += width
        with torch.no_grad():
            T, n = q.shape
            D = traj.log_duration.exp()
            sw = self._frame_weights(traj.times()).sqrt()                   # (T,)
            basis = torch.stack([traj.B0, traj.B1 / D, traj.B2 / (D * D)], 1)   # (T, 3, m)
            m = basis.shape[-1]
            support = (basis.abs().sum(1) > 0).to(torch.int64)
            j0 = support.argmax(-1).clamp(max=m - 4)                           # first of 4 control points
            local = torch.gather(basis, 2, (j0[:, None, None] + torch.arange(4, device=q.device)).expand(T, 3, 4))
            # ∂r_t/∂delta[j0+a, i] = √w_t Σ_k jac[t, :, k, i] · basis_k[t, j0+a] · scale_i
            Ld = torch.einsum("trki,tka->trai", jac, local) * traj.scale * sw[:, None, None, None]
            Ld = Ld.reshape(T, R, 4 * n)
            r = sw[:, None] * rho                                               # (T, R)
            idx = ((j0[:, None] + torch.arange(4, device=q.device)[None]) * n)[:, :, None] + torch.arange(n, device=q.device)
            idx = idx.reshape(T, 4 * n)
            P = m * n
            free_time = traj.log_duration.requires_grad
            if free_time:   # ∂q̇/∂log D = −q̇, ∂q̈/∂log D = −2q̈, and √w ∝ √D
                dx = torch.stack([torch.zeros_like(qd0), -qd0, -2 * qdd0], 1)   # (T, 3, n)
                Lt = 0.5 * r + sw[:, None] * torch.einsum("trki,tki->tr", jac, dx)
                Ld = torch.cat([Ld, Lt[..., None]], -1)
                idx = torch.cat([idx, torch.full((T, 1), P, dtype=idx.dtype, device=idx.device)], -1)
                P += 1
            H = torch.zeros(P, P, dtype=q.dtype, device=q.device)
            g = torch.zeros(P, dtype=q.dtype, device=q.device)
            Hl = Ld.transpose(-1, -2) @ Ld                                      # (T, L, L)
            gl = (Ld.transpose(-1, -2) @ r[..., None])[..., 0]                  # (T, L)
            H.index_put_((idx[:, :, None].expand_as(Hl), idx[:, None, :].expand_as(Hl)), Hl, accumulate=True)
            g.index_put_((idx,), gl, accumulate=True)
            if free_time:
                rt = self._time_residual(traj, tf_ref)
                dt_dlog = math.sqrt(self.settings.time_weight) * D / (tf_ref - traj.t0)
                H[-1, -1] += dt_dlog ** 2
                g[-1] += dt_dlog * rt
        return H, g

    def _lm_step(self, traj, H, g, damping: float) -> list[torch.Tensor]:
        """The Levenberg–Marquardt step ``(H + λ diag(H)) Δ = −g`` as parameter changes."""
        d = H.diagonal()
        A = H + torch.diag(damping * d + 1e-12 * float(d.max().clamp(min=1e-30)))
        step = -torch.linalg.solve(A, g)
        n = traj.delta.numel()
        out = [step[:n].reshape(traj.delta.shape)]
        if traj.log_duration.requires_grad:
            out.append(step[n].reshape(()))
        return out

    def _warm_start(self) -> dict:
        """The feasibility module's warm starts (the last QP forces and fibre lengths): the next
        evaluation starts from them, so an exact continuation needs them too."""
        return {k: getattr(self.feasibility, k, None) for k in _WARM}

    def _set_warm_start(self, warm: dict | None) -> None:
        for k in _WARM:
            if hasattr(self.feasibility, k):
                setattr(self.feasibility, k, None if warm is None else warm.get(k))

    def convert(self, times, q_init: torch.Tensor, q_ref: torch.Tensor, contact: torch.Tensor,
                footprints: torch.Tensor, *, knot_spacing: float = 0.05,
                trajectory: BSplineTrajectory | None = None, label: str = "convert",
                resume: dict | None = None, checkpoint=None) -> Conversion:
        """Convert a motion.

        Args:
            times: ``(T,)`` sample times (uniform).
            q_init: ``(T, n_q)`` starting motion (e.g. the captured one, or a previous result).
            q_ref: ``(T, n_q)`` reference the weak pull tracks (the motion that must stay recognisable).
            contact: ``(T, K)`` bool contact of the contact points (held fixed).
            footprints: ``(T, K, 3)`` where the contact points must stay while in contact.
            trajectory: continue from this trajectory instead of fitting ``q_init``.
            resume: a state that ``checkpoint`` was given by an interrupted conversion of the same
                inputs and settings: the conversion continues from it exactly (same iterations,
                same result as if it had not been interrupted).
            checkpoint: called after every iteration as ``checkpoint(state)`` with a function
                that returns the conversion's state (trajectory, optimiser state, damping, best
                value, history, warm starts); the caller decides when to build and keep it.

        The final motion is evaluated from cold warm starts, so a conversion's reported terms equal
        a fresh evaluation of its trajectory (what a resumed run computes).
        """
        s = self.settings
        t0 = time.perf_counter()
        # a locked coordinate is no variable: its scale 0 holds it at the start's values (a free one
        # that no term costs, a locked mtp or subtalar, would turn the toes through whole turns)
        scale = torch.where(self._rot, 1.0, s.translation_scale) * (~self.feasibility.model.locked)
        traj = trajectory or BSplineTrajectory.fit(times, q_init, knot_spacing=knot_spacing,
                                                   fixed_tf=not s.free_end_time, scale=scale.to(q_init.dtype))
        if not s.free_end_time:
            traj.log_duration.requires_grad_(False)
        contact = contact.bool()
        with torch.no_grad():  # the reference's accelerations, from its own spline fit
            qdd_ref = BSplineTrajectory.fit(times, q_ref, knot_spacing=knot_spacing)()[2]
        run = ConversionRun(self, traj, q_ref, contact, footprints, float(times[-1]), qdd_ref, label, checkpoint)
        steps = s.adam_steps + s.lm_steps + s.lbfgs_steps
        if resume is not None:
            run.restore(resume)
        else:
            if run.params and s.lean_weight > 0 and s.lean_start_steps > 0 and steps:
                self.lean_start(traj, q_ref, contact, footprints, qdd_ref)
            self._set_warm_start(None)
            with torch.no_grad():
                initial = run.objective()
            run.start(float(initial[0]), float(initial[1]))
        if s.progress and steps:
            from tqdm import tqdm
            run.bar = tqdm(total=steps, desc=label, unit="it", leave=False, initial=len(run.history))
        for phase in PHASES:
            if run.stop or not run.params:
                break
            if run.resumed_phase is None or PHASES.index(phase) >= PHASES.index(run.resumed_phase):
                STAGES[phase](self, run)
        with torch.no_grad():            # the best parameters seen (optimisers may end worse)
            for p, b in zip(run.params, run.best):
                p.copy_(b)
        if run.bar is not None:
            run.bar.close()
        if steps == 0 and resume is None:    # nothing moved: the first (cold) evaluation is the last
            total, J, terms, q, qd, qdd, times_ = initial
        else:
            self._set_warm_start(None)
            with torch.no_grad():
                total, J, terms, q, qd, qdd, times_ = run.objective()
        metrics = feasibility_metrics(terms, contact, times_, s.inside_tolerance)
        return Conversion(traj, times_, q, qd, qdd, terms, run.J0, float(J), run.total0,
                          float(total), len(run.history), run.elapsed + time.perf_counter() - t0,
                          run.history, metrics)


_WARM = ("_x0", "_fibers")
