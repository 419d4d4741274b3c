"""The converter's residual terms beyond the paper's J, footprints, ranges and reference: the
friction cone, the lean a turned gravity asks for (with its leaning initial guess), and the
naturalness terms — muscle effort, the trunk's orientation, comfort bands (a mixin of
:class:`~torchmsk.optim.converter.MotionConverter`; it uses the converter's ``settings``,
``feasibility``, coordinate masks and :meth:`~torchmsk.optim.converter.MotionConverter.kinematic_blocks`,
which assembles these terms into residuals).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch

from ..errors import ConfigError
from .feasibility import FeasibilityTerms

if TYPE_CHECKING:
    from .trajectory import BSplineTrajectory

TORSO_BODIES = ("torso", "thorax", "trunk")   # the trunk body, by name (as torchmsk.metrics.naturalness)


class ConverterTerms:
    def comfort_band(self, q_ref: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Each coordinate's comfort band ``(n_q,), (n_q,)``: the central ``comfort_fraction`` of
        a rotational coordinate's range (translations: none), or its explicit ``comfort_bands``
        entry (degrees for rotations, m for translations), which must lie inside the range (the
        hard limits ``limit_weight`` holds), or its ``comfort_bands_about_mean`` entry X: the
        reference motion ``q_ref (T, n_q)``'s mean over its frames ± X, cut to the range (without
        ``q_ref`` those coordinates keep the fraction's band; their names are checked either way)."""
        s, m = self.settings, self.feasibility.model
        mid, half = 0.5 * (m.range_hi + m.range_lo), 0.5 * s.comfort_fraction * (m.range_hi - m.range_lo)
        inf = torch.full_like(mid, math.inf)
        rot = self._rot.to(mid.device)
        lo, hi = torch.where(rot, mid - half, -inf), torch.where(rot, mid + half, inf)

        def index(key, name):
            k = m.coordinate_index.get(name)
            if k is None:
                raise ConfigError(f"optim.{key}.{name}: the model has no such coordinate")
            return k, (math.pi / 180.0 if self._rot[k] else 1.0)
        for name, (a, b) in s.comfort_bands.items():
            k, scale = index("comfort_bands", name)
            a, b = a * scale, b * scale
            if a < float(m.range_lo[k]) or b > float(m.range_hi[k]):
                unit, f = ("deg", 180.0 / math.pi) if self._rot[k] else ("m", 1.0)
                raise ConfigError(f"optim.comfort_bands.{name}=[{a * f:g}, {b * f:g}]: must lie inside the coordinate's "
                                  f"range [{float(m.range_lo[k]) * f:g}, {float(m.range_hi[k]) * f:g}] {unit}")
            lo[k], hi[k] = a, b
        for name, x in s.comfort_bands_about_mean.items():
            k, scale = index("comfort_bands_about_mean", name)
            if q_ref is not None:
                mean = q_ref[..., k].detach().mean().to(lo)
                lo[k] = torch.clamp(mean - x * scale, m.range_lo[k], m.range_hi[k])
                hi[k] = torch.clamp(mean + x * scale, m.range_lo[k], m.range_hi[k])
        return lo, hi

    def comfort_limits(self, q_ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`comfort_band` for the reference ``q_ref (T, n_q)`` (kept while the same
        ``q_ref`` comes back; without ``comfort_bands_about_mean`` the construction's bands)."""
        if not self.settings.comfort_bands_about_mean:
            return self._comfort_lo, self._comfort_hi
        cached = getattr(self, "_comfort_reference", None)
        if cached is None or cached[0] is not q_ref:
            self._comfort_reference = cached = (q_ref, *self.comfort_band(q_ref))
        return cached[1], cached[2]

    def torso_up(self, kin) -> torch.Tensor:
        """The torso body's long (y) axis in ground ``(T, 3)``, turned by the rotation that takes
        the world's gravity onto the model's own: its direction against gravity."""
        return kin.R[..., self._torso, :, 1] @ self._gravity_turn.to(kin.R).transpose(-1, -2)

    def trunk_offset(self, kin, q_ref: torch.Tensor) -> torch.Tensor:
        """``(T, 3)`` the torso's up axis against the world's gravity minus the reference's against
        the model's own gravity (:meth:`torso_up`); the difference of two unit vectors, so
        ``‖·‖ = 2 sin(θ/2)`` for an angle θ between them (≈ θ, rad). The reference's is kept while
        the same ``q_ref`` comes back."""
        cached = getattr(self, "_trunk_reference", None)
        if cached is None or cached[0] is not q_ref:
            model = self.feasibility.model
            with torch.no_grad():
                R = model.kinematics(model.enforce_couplers(q_ref)).R
            self._trunk_reference = (q_ref, R[..., self._torso, :, 1])
        return self.torso_up(kin) - self._trunk_reference[1]

    def effort(self, terms: FeasibilityTerms) -> torch.Tensor:
        """Muscle effort per frame ``(T, 1)``: ``‖f*/F0‖ = (Σ_m (f*_m/F0_m)²)^½`` over the
        feasibility QP's muscle forces (Crowninshield & Brand's criterion; F0 the peak isometric
        forces). Its square is the effort the objective integrates; its gradient comes through the
        QP's implicit gradients of f*, unique with the QP's Tikhonov term
        (:data:`~torchmsk.optim.converter.EFFORT_REGULARIZATION`)."""
        u = terms.muscle_force / self.feasibility.muscles.max_isometric_force.to(terms.muscle_force)
        return torch.linalg.vector_norm(u, dim=-1, keepdim=True)

    def lean_start(self, traj: BSplineTrajectory, q_ref, contact, footprints, qdd_ref=None) -> float:
        """A leaning initial guess: ``lean_start_steps`` L-BFGS iterations on the trajectory's
        coefficients (end time held) minimising the kinematic residuals alone,
        Σ_t w_t ‖ρ_kin,t‖² (:meth:`kinematic_blocks`). The dynamic terms only judge a motion near
        its balance; far from the lean a turned gravity needs (a slope) Levenberg–Marquardt stops
        in a local minimum of them, while the lean itself is a cheap kinematic change (ankles,
        hips and trunk with the feet on their footprints). Returns the final kinematic value."""
        s = self.settings
        model = self.feasibility.model
        w = self._frame_weights(traj.times()).detach()

        def value():
            q, _, qdd = traj()
            kin = model.kinematics(model.enforce_couplers(q))
            blocks = self.kinematic_blocks(kin, q, qdd, q_ref, contact, footprints, qdd_ref)
            return (w * sum((b ** 2).sum(-1) for b in blocks)).sum()

        opt = torch.optim.LBFGS([traj.delta], lr=1.0, max_iter=s.lean_start_steps,
                                history_size=s.lbfgs_history, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            v = value()
            v.backward()
            traj.delta.grad = traj.delta.grad.contiguous()   # L-BFGS flattens gradients with view()
            return v
        with torch.enable_grad():
            opt.step(closure)
        for p in traj.parameters():
            p.grad = None
        with torch.no_grad():
            return float(value())

    def friction_excess(self, balance, contact: torch.Tensor) -> torch.Tensor:
        """Tangential ground force beyond the friction cone, ``max(0, |f_t| − μ f_n)`` (N) per
        frame ``(T,)`` (frames with contact; in flight the whole force is already infeasible)."""
        n = self.feasibility.contact.plane.normal
        f = balance.loads.force.sum(-2)
        fn = f @ n
        ft = ((f - fn[..., None] * n) ** 2).sum(-1).add(1e-12).sqrt()
        excess = torch.relu(ft - self.settings.friction_coefficient * torch.clamp(fn, min=0.0))
        return excess * contact.any(-1).to(f.dtype)

    def lean_offset(self, q: torch.Tensor, q_ref: torch.Tensor, kin=None) -> torch.Tensor:
        """In-plane offset ``(T, 2)`` (m) of the centre of mass projected along the world's gravity
        onto the ground from the reference's centre of mass projected along the model's own gravity
        (the world the reference was made for).

        For a point mass the ZMP is the centre of mass projected along gravity minus a term of its
        acceleration, so keeping that ground point where the reference had it (relative to the
        same footprints) keeps the reference's balance pattern when gravity turns: on a slope of
        angle θ the body leans ahead by its height × tan θ. The ZMP term alone gives no such pull
        once the ZMP is inside the support polygon. Zero at ``q = q_ref`` in an unchanged world.
        ``kin``: the kinematics of ``q`` if already computed; the reference's ground point is kept
        while the same ``q_ref`` comes back (an optimisation's every evaluation)."""
        f = self.feasibility
        if f.contact is None:
            raise ConfigError("optim.lean_weight > 0 needs a ground contact model (the model is held by its root)")
        model, plane = f.model, f.contact.plane
        com = model.center_of_mass(model.enforce_couplers(q), kin=kin)
        cached = getattr(self, "_lean_reference", None)
        if cached is None or cached[0] is not q_ref:
            with torch.no_grad():
                ref = model.center_of_mass(model.enforce_couplers(q_ref))
                self._lean_reference = (q_ref, plane.to_plane(plane.project_along(ref, model.gravity.to(ref))))
        return plane.to_plane(plane.project_along(com, f.gravity.to(com))) - self._lean_reference[1]


def _rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The smallest rotation ``(3, 3)`` taking the direction of ``a (3,)`` onto that of ``b (3,)``
    (Rodrigues; the identity, exactly, for equal directions)."""
    a, b = a / a.norm(), b / b.norm()
    v, c = torch.linalg.cross(a, b), a @ b
    if float(c) <= -1.0 + 1e-12:
        raise ConfigError("the world's gravity is opposite to the model's: no trunk orientation to keep")
    K = torch.zeros(3, 3, dtype=a.dtype, device=a.device)
    K[0, 1], K[0, 2], K[1, 2] = -v[2], v[1], -v[0]
    K = K - K.T
    return torch.eye(3, dtype=a.dtype, device=a.device) + K + K @ K / (1.0 + c)
