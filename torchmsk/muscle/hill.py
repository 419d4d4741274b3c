"""The paper's Hill-type musculotendon model for all muscles at once (§5, eqs. 1–7, Appendix 2).

For each muscle: fibre length l_M, pennation α (constant fibre height l0·sin α0), tendon length
l_T = l_MT − l_M cos α (eq. 1), tendon force f_T = F0 f̃_T(ε) (eq. 5), contractile force
f_ce = F0 s a f̃_L(l̃) f̃_V(ṽ) (eq. 3, with the strength factor s of fatigue (eq. 20) or injury) and
parallel force f_pe = F0 f̃_PE(l̃) (eq. 4), in equilibrium f_T = (f_ce + f_pe) cos α (eq. 2).

- :meth:`HillMuscles.fiber_length`: the equilibrium fibre length (eq. 6's root), batched over
  muscles and frames, by a safeguarded Newton iteration with a fixed number of vectorised steps;
  differentiable by the implicit-function theorem (one Newton step through the converged root,
  not an unrolled loop). ``tendon="rigid"`` uses l_T = l_TS instead.
- :meth:`HillMuscles.bounds`: f_min (a = 0) and f_max (a = 1) of eq. 7.
- :meth:`HillMuscles.activation`: the activation that gives a tendon force (Appendix 2).

Fibre velocity. The paper takes v_M from the previous frame's fibre length (eq. 6), which makes
frames sequential; :meth:`fiber_length` accepts ``l_prev, dt`` for exactly that. By default
(``l_prev=None``) the fibre velocity is the rigid-tendon value v_M = v_MT cos α from the
musculotendon velocity v_MT = −r·q̇ — what OpenSim's static optimisation uses — so that all
frames are independent and solve in parallel.
"""
from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence

import torch
from torch import Tensor, nn

from ..errors import ConfigError, ModelError
from .curves import make_curves

__all__ = ["MUSCLE_FAMILY", "model_family", "HillMuscles", "select_muscles"]

_EPS_COS = 1e-6
# Tendon strains beyond this are non-physical (tendons rupture near 10%); clamping keeps the
# exponential tendon curves finite for wildly wrong poses an optimiser may try.
MAX_TENDON_STRAIN = 0.5


def select_muscles(names: Sequence[str], muscles=None, pattern: str | None = None,
                   side: str | None = None) -> list[int]:
    """Indices of muscles chosen by name (exact), by a regular expression, or by side
    (``"right"``/``"left"``: OpenSim's ``_r``/``_l`` suffixes). Unknown names are an error."""
    chosen: set[int] = set()
    index = {n: i for i, n in enumerate(names)}
    for n in muscles or []:
        if n not in index:
            raise ConfigError(f"no muscle named {n!r} (the model has {len(names)} muscles, e.g. "
                              f"{', '.join(list(names)[:4])})")
        chosen.add(index[n])
    if pattern:
        hits = [i for i, n in enumerate(names) if re.search(pattern, n)]
        if not hits:
            raise ConfigError(f"muscle pattern {pattern!r} matches no muscle")
        chosen.update(hits)
    if side:
        suffix = {"right": "_r", "left": "_l"}.get(side)
        if suffix is None:
            raise ConfigError(f"side must be 'right' or 'left', got {side!r}")
        hits = [i for i, n in enumerate(names) if n.endswith(suffix)]
        if not hits:
            raise ConfigError(f"no muscle name ends with {suffix!r}")
        chosen.update(hits)
    return sorted(chosen)


# OpenSim's lower activation (and control) bound of each muscle class when the file gives none
_DEFAULT_MIN_ACTIVATION = {"Thelen2003Muscle": 0.01, "Millard2012EquilibriumMuscle": 0.01,
                           "Millard2012AccelerationMuscle": 0.01}


def _min_activation(m) -> float:
    for key in ("min_control", "minimum_activation"):
        value = m.params.get(key)
        if isinstance(value, float) and math.isfinite(value):
            return max(0.0, value)
    return _DEFAULT_MIN_ACTIVATION.get(m.type, 0.0)


MUSCLE_FAMILY = {"Thelen2003Muscle": "thelen2003", "Millard2012EquilibriumMuscle": "millard2012",
                 "Millard2012AccelerationMuscle": "millard2012", "DeGrooteFregly2016Muscle": "degroote2016",
                 "RigidTendonMuscle": "degroote2016"}


def model_family(model) -> str:
    """The curve family of the model's own muscle class (:data:`MUSCLE_FAMILY`)."""
    types = sorted({m.type for m in model.spec.muscles})
    families = {MUSCLE_FAMILY[t] for t in types}              # the reader admits these classes only
    if len(families) > 1:
        raise ConfigError(f"model {model.spec.name!r} mixes muscle classes {types}: pass family= "
                          f"(degroote2016, thelen2003 or millard2012)")
    return families.pop() if families else "degroote2016"


class HillMuscles(nn.Module):
    """Hill-type musculotendon units of a model.

    Args:
        muscles: the model's :class:`~torchmsk.model.spec.MuscleSpec` list.
        family: curve family, ``"degroote2016"`` (smooth: the default for optimisation),
            ``"thelen2003"`` or ``"millard2012"`` (see :mod:`torchmsk.muscle.curves`).
        tendon: ``"elastic"`` (equilibrium with tendon compliance) or ``"rigid"``.
        passive: include the parallel elastic element (OpenSim's SO leaves it out).
        iterations: Newton steps of the equilibrium solve.
    """

    def __init__(self, muscles: Sequence, family: str = "degroote2016", tendon: str = "elastic",
                 passive: bool = True, iterations: int = 50):
        super().__init__()
        if tendon not in ("elastic", "rigid"):
            raise ConfigError(f"tendon must be 'elastic' or 'rigid', got {tendon!r}")
        if not muscles:
            raise ModelError("the model has no muscles")
        self.names = [m.name for m in muscles]
        self.family, self.tendon, self.passive, self.iterations = family, tendon, passive, iterations
        self.curves = make_curves(family, [{"name": m.name, **m.params, **m.curves} for m in muscles])
        f64 = torch.float64
        F0 = torch.tensor([m.max_isometric_force for m in muscles], dtype=f64)
        l0 = torch.tensor([m.optimal_fiber_length for m in muscles], dtype=f64)
        lts = torch.tensor([m.tendon_slack_length for m in muscles], dtype=f64)
        a0 = torch.tensor([m.pennation_angle_at_optimal for m in muscles], dtype=f64)
        self.register_buffer("max_isometric_force", F0)
        self.register_buffer("optimal_fiber_length", l0)
        self.register_buffer("tendon_slack_length", lts)
        self.register_buffer("pennation_at_optimal", a0)
        self.register_buffer("fiber_height", l0 * torch.sin(a0))
        self.register_buffer("strength", torch.ones_like(F0))
        self.register_buffer("min_activation", torch.tensor(
            [_min_activation(m) for m in muscles], dtype=f64))

    @property
    def n_muscles(self) -> int:
        return len(self.names)

    # ---- strength: injury and fatigue ---------------------------------------------------------
    def set_strength(self, factor: Tensor | float, muscles: Iterable[int] | None = None) -> None:
        """Scale the contractile force of the chosen muscles (all by default): the peak force
        F0 s a f̃_L f̃_V of eq. 3, as fatigue (eq. 20) or injury change it. Factors in [0, 1]."""
        idx = list(range(self.n_muscles)) if muscles is None else list(muscles)
        f = torch.as_tensor(factor, dtype=self.strength.dtype, device=self.strength.device)
        if bool((f < 0).any()) or bool((f > 1).any()):
            raise ConfigError(f"strength factors must lie in [0, 1], got {f.tolist()}")
        s = self.strength.clone()
        s[idx] = f
        self.strength.copy_(s)

    # ---- geometry ---------------------------------------------------------------------------------
    def _cos_alpha(self, l_M: Tensor) -> Tensor:
        sin = (self.fiber_height / l_M).clamp(max=1.0 - _EPS_COS)
        return torch.sqrt(1.0 - sin * sin)

    def rigid_fiber_length(self, l_MT: Tensor) -> Tensor:
        """l_M with a rigid tendon: l_M cos α = l_MT − l_TS at constant fibre height."""
        along = (l_MT - self.tendon_slack_length).clamp(min=1e-6 * self.optimal_fiber_length)
        return torch.sqrt(along * along + self.fiber_height ** 2)

    def normalized_velocity(self, v_M: Tensor) -> Tensor:
        return self.curves.normalized_fiber_velocity(v_M, self.optimal_fiber_length)

    # ---- equilibrium (eqs. 1–6) ----------------------------------------------------------------------
    def _residual(self, lt: Tensor, l_MT, a, fv, l_prev, dt):
        """Normalised force imbalance f̃_T − (f̃_ce + f̃_pe) cos α and its derivative in l̃.

        ``fv``: the force–velocity factor (fixed when the fibre velocity comes from v_MT); with
        ``l_prev`` it is computed from the finite-difference fibre velocity instead (eq. 6)."""
        l0, lts, h = self.optimal_fiber_length, self.tendon_slack_length, self.fiber_height
        l_M = lt * l0
        cos = self._cos_alpha(l_M)
        dcos = (h * h / (l_M ** 3 * cos)) * l0
        eps = ((l_MT - l_M * cos - lts) / lts).clamp(max=MAX_TENDON_STRAIN)
        deps = -(l0 * cos + l_M * dcos) / lts
        fl, dfl = self.curves.active_force_length(lt), self.curves.active_force_length_derivative(lt)
        if l_prev is not None:
            v_norm = self.normalized_velocity((l_M - l_prev) / dt)
            fv = self.curves.force_velocity(v_norm, a).clamp(min=0.0)
            dfv = self.curves.force_velocity_derivative(v_norm, a) / (dt * self.curves.max_contraction_velocity)
            dfv = torch.where(fv > 0, dfv, torch.zeros_like(dfv))
        sa = a * self.strength
        act = sa * fl * fv
        dact = sa * dfl * fv if l_prev is None else sa * (dfl * fv + fl * dfv)
        fpe = self.curves.passive_force_length(lt) if self.passive else torch.zeros_like(lt)
        dfpe = self.curves.passive_force_length_derivative(lt) if self.passive else torch.zeros_like(lt)
        ft = self.curves.tendon_force(eps)
        dft = self.curves.tendon_force_derivative(eps) * deps
        g = ft - (act + fpe) * cos
        dg = dft - (dact + dfpe) * cos - (act + fpe) * dcos
        return g, dg

    def fiber_length(self, l_MT: Tensor, activation: Tensor | float, v_MT: Tensor | None = None, *,
                     l_prev: Tensor | None = None, dt: float | None = None,
                     guess: Tensor | None = None, tol: float = 1e-10) -> Tensor:
        """Equilibrium fibre length ``(..., n_muscles)``.

        Args:
            l_MT: musculotendon lengths ``(..., n_muscles)``; v_MT: their velocities (default 0).
            activation: scalar or ``(..., n_muscles)``.
            l_prev, dt: the previous frame's fibre length and the time step, for the paper's
                finite-difference fibre velocity (eq. 6) instead of v_MT.
            guess: a starting fibre length (e.g. the last solution of a nearby problem).
            tol: stop once every residual is below ``tol`` newtons.
        """
        a = torch.as_tensor(activation, dtype=l_MT.dtype, device=l_MT.device).expand_as(l_MT)
        l0 = self.optimal_fiber_length
        rigid = self.rigid_fiber_length(l_MT)
        if self.tendon == "rigid":
            return rigid
        if v_MT is None:
            v_MT = torch.zeros_like(l_MT)
        v_norm = self.normalized_velocity(v_MT * self._cos_alpha(rigid))
        fv = self.curves.force_velocity(v_norm, a).clamp(min=0.0)   # no pushing beyond v_max
        with torch.no_grad():
            # Bracket: at hi the tendon is slack (f_T = 0 <= fibre force); at lo the tendon is
            # stretched to a force no fibre can match (its strain from the inverse tendon curve),
            # so the search spans only the tendon's few per cent of strain.
            hi = (rigid / l0).detach()
            cap = (a * self.strength * 1.8 + 0.1).detach()
            if self.passive:
                cap = cap + self.curves.passive_force_length(hi)
            stretched = self.tendon_slack_length * (1.0 + self.curves.tendon_strain(cap))
            along = (l_MT.detach() - stretched).clamp(min=0.0)
            lo = torch.sqrt(along * along + self.fiber_height ** 2) / l0
            lo = torch.maximum(lo, torch.full_like(lo, 1e-3))
            x = 0.5 * (lo + hi)
            if guess is not None and guess.shape == x.shape:
                x = torch.where((guess / l0 > lo) & (guess / l0 < hi), guess / l0, x)
            args = (l_MT.detach(), a.detach(), fv.detach(),
                    None if l_prev is None else l_prev.detach(), dt)
            # slack: even with a slack tendon the fibre pushes (g >= 0 at hi) -> f_T = 0 at hi
            slack = self._residual(hi, *args)[0] >= 0
            F0 = self.max_isometric_force
            for it in range(self.iterations):
                g, dg = self._residual(x, *args)
                if it % 3 == 2 and bool((((g * F0).abs() <= tol) | slack).all()):
                    break
                lo = torch.where(g > 0, x, lo)                           # g decreases with l̃
                hi = torch.where(g > 0, hi, x)
                newton = x - g / torch.where(dg < 0, dg, -torch.ones_like(dg))
                ok = (newton > lo) & (newton < hi) & (dg < 0)
                x = torch.where(ok, newton, 0.5 * (lo + hi))
            for _ in range(2):  # Newton polish: accept a step only where it reduces |g|
                g, dg = self._residual(x, *args)
                trial = (x - g / torch.where(dg < 0, dg, -torch.ones_like(dg))).clamp(min=1e-3)
                x = torch.where(self._residual(trial, *args)[0].abs() < g.abs(), trial, x)
            x = torch.where(slack, hi, x)
            _, dg = self._residual(x, *args)
        # implicit-function gradient dl/dθ = -g_θ / g_l: the Newton correction's derivative,
        # added with zero value so the converged root is returned exactly
        g, _ = self._residual(x, l_MT, a, fv, l_prev, dt)
        step = -g / torch.where(dg.abs() > 1e-12, dg, -torch.ones_like(dg)).detach()
        lt = x + (step - step.detach())
        lt = torch.where(slack, rigid / l0, lt)
        return lt * l0

    # ---- forces --------------------------------------------------------------------------------------
    def tendon_force(self, l_MT: Tensor, activation: Tensor | float, v_MT: Tensor | None = None, *,
                     l_prev: Tensor | None = None, dt: float | None = None) -> Tensor:
        """Musculotendon (tendon) force f_T ``(..., n_muscles)`` in newtons."""
        a = torch.as_tensor(activation, dtype=l_MT.dtype, device=l_MT.device).expand_as(l_MT)
        l_M = self.fiber_length(l_MT, a, v_MT, l_prev=l_prev, dt=dt)
        F0 = self.max_isometric_force
        if self.tendon == "elastic":
            cos = self._cos_alpha(l_M)
            eps = ((l_MT - l_M * cos - self.tendon_slack_length) / self.tendon_slack_length).clamp(max=MAX_TENDON_STRAIN)
            return F0 * self.curves.tendon_force(eps)
        return F0 * self._fiber_force(l_M, a, v_MT)

    def _fiber_force(self, l_M: Tensor, a: Tensor, v_MT: Tensor | None) -> Tensor:
        """(f̃_ce + f̃_pe) cos α along the tendon, normalised, with v_M = v_MT cos α."""
        cos = self._cos_alpha(l_M)
        lt = l_M / self.optimal_fiber_length
        v = torch.zeros_like(l_M) if v_MT is None else v_MT * cos
        fv = self.curves.force_velocity(self.normalized_velocity(v), a).clamp(min=0.0)
        f = a * self.strength * self.curves.active_force_length(lt) * fv
        if self.passive:
            f = f + self.curves.passive_force_length(lt)
        return f * cos

    def bounds(self, l_MT: Tensor, v_MT: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """f_min (a = 0) and f_max (a = 1), eq. 7, each ``(..., n_muscles)`` in newtons."""
        f_min, f_max, _ = self.bounds_and_fibers(l_MT, v_MT)
        return f_min, f_max

    def bounds_and_fibers(self, l_MT: Tensor, v_MT: Tensor | None = None, *,
                          guess: Tensor | None = None, compiled: bool = False
                          ) -> tuple[Tensor, Tensor, Tensor]:
        """f_min, f_max and their fibre lengths ``(2, ..., n_muscles)``, solved in one batch;
        ``guess``: fibre lengths of the same shape to start the equilibrium from (e.g. the last
        call's, inside an optimisation loop); ``compiled``: a rigid tendon's bounds through
        ``torch.compile`` (:mod:`torchmsk.compiling`)."""
        if self.tendon == "rigid":
            if not compiled:
                return self._rigid_bounds(l_MT, v_MT)
            from ..compiling import compiled_method
            return compiled_method(self, "_rigid_bounds")(l_MT, v_MT)
        a = torch.stack([torch.zeros_like(l_MT), torch.ones_like(l_MT)])
        both = torch.stack([l_MT, l_MT])
        v = None if v_MT is None else torch.stack([v_MT, v_MT])
        l_M = self.fiber_length(both, a, v, guess=guess)
        F0 = self.max_isometric_force
        if self.tendon == "elastic":
            eps = ((both - l_M * self._cos_alpha(l_M) - self.tendon_slack_length)
                   / self.tendon_slack_length).clamp(max=MAX_TENDON_STRAIN)
            f = F0 * self.curves.tendon_force(eps)
        else:
            f = F0 * self._fiber_force(l_M, a, v)
        return f[0], f[1], l_M

    def _rigid_bounds(self, l_MT: Tensor, v_MT: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`bounds_and_fibers` with a rigid tendon: one fibre length for both bounds, and
        f_min the passive force alone."""
        l_M = self.rigid_fiber_length(l_MT)
        cos = self._cos_alpha(l_M)
        lt = l_M / self.optimal_fiber_length
        v = torch.zeros_like(l_M) if v_MT is None else v_MT * cos
        fv = self.curves.force_velocity(self.normalized_velocity(v), torch.ones_like(l_M)).clamp(min=0.0)
        fpe = self.curves.passive_force_length(lt) if self.passive else torch.zeros_like(lt)
        F0_cos = self.max_isometric_force * cos
        f_max = F0_cos * (self.strength * self.curves.active_force_length(lt) * fv + fpe)
        return F0_cos * fpe, f_max, torch.stack([l_M, l_M])

    def active_force_per_activation(self, l_MT: Tensor, v_MT: Tensor | None = None) -> Tensor:
        """Rigid-tendon active force per unit activation along the tendon,
        F0 s f̃_L f̃_V(a=1) cos α (OpenSim's ``calcInextensibleTendonActiveFiberForce(s, 1)``)."""
        l_M = self.rigid_fiber_length(l_MT)
        cos = self._cos_alpha(l_M)
        v = torch.zeros_like(l_MT) if v_MT is None else v_MT * cos
        one = torch.ones_like(l_MT)
        fv = self.curves.force_velocity(self.normalized_velocity(v), one)
        fl = self.curves.active_force_length(l_M / self.optimal_fiber_length)
        return self.max_isometric_force * self.strength * fl * fv * cos

    def activation(self, force: Tensor, l_MT: Tensor, v_MT: Tensor | None = None, *,
                   clamp: bool = False, tol: float = 1e-6) -> Tensor:
        """The activation that produces tendon force ``force`` (Appendix 2), ``(..., n_muscles)``.

        Raises ConfigError for forces outside [f_min, f_max] (beyond ``tol`` in activation)
        unless ``clamp`` (then the activation is clipped into [0, 1]). The activation dependence
        of Thelen's force–velocity curve is neglected here (its value at a = 1 is used).
        """
        F0 = self.max_isometric_force
        if self.tendon == "elastic":
            eps = self.curves.tendon_strain((force / F0).clamp(min=0.0))
            l_T = self.tendon_slack_length * (1.0 + eps)
            along = (l_MT - l_T).clamp(min=1e-6 * self.optimal_fiber_length)
            l_M = torch.sqrt(along * along + self.fiber_height ** 2)
        else:
            l_M = self.rigid_fiber_length(l_MT)
        cos = self._cos_alpha(l_M)
        lt = l_M / self.optimal_fiber_length
        # the same fibre velocity estimate as the forward model: v_MT cos α of the rigid tendon
        v = torch.zeros_like(l_M) if v_MT is None else v_MT * self._cos_alpha(self.rigid_fiber_length(l_MT))
        fv = self.curves.force_velocity(self.normalized_velocity(v), torch.ones_like(l_M)).clamp(min=0.0)
        fpe = self.curves.passive_force_length(lt) if self.passive else torch.zeros_like(lt)
        active = force / (F0 * cos) - fpe
        a = active / (self.strength * self.curves.active_force_length(lt) * fv).clamp(min=1e-12)
        if clamp:
            return a.clamp(0.0, 1.0)
        bad = (a < -tol) | (a > 1.0 + tol) | ~torch.isfinite(a)
        if bool(bad.any()):
            i = int(bad.reshape(-1, a.shape[-1]).any(0).nonzero()[0, 0])
            raise ConfigError(
                f"muscle {self.names[i]!r}: the requested force lies outside [f_min, f_max] "
                f"(activation {float(a.reshape(-1, a.shape[-1])[:, i].min()):.3g}.."
                f"{float(a.reshape(-1, a.shape[-1])[:, i].max()):.3g}); pass clamp=True to clip")
        return a.clamp(0.0, 1.0)
