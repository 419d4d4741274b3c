"""Polynomial muscle paths: each musculotendon length as a polynomial of the coordinates it spans.

The exact path (:class:`~torchmsk.model.paths.MusclePaths`) costs a gather, the wrapping and one
reverse pass per evaluation, and its moment arms a contraction with every body's Jacobian; a
learning loop that differentiates through the moment arms pays all of it twice. A polynomial
surrogate — OpenSim 4.5+'s ``FunctionBasedPath`` with a ``MultivariatePolynomialFunction``, as
its ``PolynomialPathFitter`` makes them — gives lengths and moment arms (its exact derivative)
from a few small matrix products, with second derivatives for free.

The fit (:meth:`PolynomialPaths.fit`): sample the coordinates (near a reference motion's frames,
or uniformly over the model's coordinate ranges); take the
exact lengths and moment arms there; find the coordinates each muscle spans (a moment arm above
0.01 mm anywhere); group muscles that span the same coordinates; and fit each group's lengths and
moment arms together by least squares in the monomials of total degree <= d of the normalised
coordinates, raising d from ``min_degree`` until held-out samples meet the tolerances (or
``max_degree``). The held-out errors per muscle are kept in :attr:`PolynomialPaths.errors`.

Differences from the exact path: conditional path points switch discontinuously and wrapping can
kink a moment arm; a polynomial smooths both (the errors record where). Outside the sampled box
a polynomial would extrapolate wildly, so there each length is continued linearly from the box's
boundary (the moment arms held at their boundary values), and every length is held within the
sampled lengths' span widened by half of it on each side (above half the shortest: no negative lengths, no passive forces
overflowing for a wild network output); fit around the motions it will see. The errors are measured on
held-out samples drawn the same way — near the reference, not everywhere in its span.
"""
from __future__ import annotations

import itertools
import logging
import math

import torch
from torch import nn

__all__ = ["PolynomialPaths"]

log = logging.getLogger("torchmsk.paths")

SPAN_THRESHOLD = 1e-5   # m: a muscle spans a coordinate if its moment arm exceeds this somewhere
_GROUP_KEYS = ("coordinates", "muscles", "exponents", "coefficients", "center", "half", "length_bounds")


def _exponents(k: int, degree: int) -> torch.Tensor:
    """All exponent tuples of k variables with total degree <= degree ``(P, k)``, by degree."""
    rows = [e for d in range(degree + 1) for e in itertools.product(range(d + 1), repeat=k) if sum(e) == d]
    return torch.tensor(rows, dtype=torch.long).reshape(len(rows), k)


def _monomials(u: torch.Tensor, E: torch.Tensor, degree: int | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Monomials of ``u (N, k)`` with exponents ``E (P, k)`` ``(N, P)`` and their derivatives
    with respect to each variable ``(N, k, P)``; ``degree``: the largest exponent, if known (read
    from E otherwise, a host sync that torch.compile cannot trace through)."""
    N, k = u.shape
    d = degree if degree is not None else (int(E.max()) if E.numel() else 0)
    powers = [torch.ones_like(u)]
    for _ in range(d):
        powers.append(powers[-1] * u)
    pw = torch.stack(powers, -1)                                         # (N, k, d+1)
    dpw = torch.cat([torch.zeros_like(pw[..., :1]),
                     pw[..., :-1] * torch.arange(1, d + 1, dtype=u.dtype, device=u.device)], -1)
    var = torch.arange(k, device=u.device).expand_as(E)
    flat = (var * (d + 1) + E).reshape(-1)          # index_select: its backward is an index_add
    f = pw.flatten(-2).index_select(-1, flat).unflatten(-1, E.shape)       # (N, P, k)
    df = dpw.flatten(-2).index_select(-1, flat).unflatten(-1, E.shape)
    if k == 0:
        phi = f.new_ones(N, E.shape[0])
        return phi, phi.new_zeros(N, 0, phi.shape[-1])
    # products over the k (few) variables as plain multiplications: autograd's prod backward
    # (cumulative products, flips) costs more than the products themselves
    factors = f.unbind(-1)
    phi = math.prod(factors[1:], start=factors[0])
    dphi = torch.stack([math.prod([df[..., i] if i == j else factors[i] for i in range(k)])
                        for j in range(k)], 1)
    return phi, dphi


class PolynomialPaths(nn.Module):
    """Lengths and moment arms of a model's muscles from fitted polynomials (see the module doc).

    Build with :meth:`fit`. Called like :meth:`torchmsk.Model.moment_arms`: ``q (..., n_q)`` →
    ``l_MT (..., M)``, ``r (..., M, n_q)`` with r = −∂l/∂q (columns of dependent coordinates 0:
    the fit is over the independent ones, the couplers folded in, as the exact model does).

    Attributes:
        errors: muscle name -> held-out ``{"length_rms", "length_max", "moment_arm_rms",
            "moment_arm_max"}`` (m), and ``"coordinates"`` and ``"degree"`` of its polynomial.
    """

    def __init__(self, names: list[str], n_q: int, groups: list[dict], errors: dict):
        super().__init__()
        self.names, self.n_q, self.errors = list(names), int(n_q), errors
        self.n_groups = len(groups)
        for g, grp in enumerate(groups):
            for key in _GROUP_KEYS:
                self.register_buffer(f"g{g}_{key}", grp[key])
        device = groups[0]["muscles"].device if groups else None     # the index buffers go where the groups are
        order = torch.cat([grp["muscles"].cpu() for grp in groups]) if groups else torch.zeros(0, dtype=torch.long)
        self.register_buffer("order", torch.argsort(order).to(device))
        # each flattened ∂l/∂q entry (group by group, coordinate-major): its muscle and coordinate;
        # the moment arms go into the (M, n_q) matrix by one scatter for all groups (per-group zero
        # blocks, a concatenation and a reordering cost several times the polynomials themselves)
        muscle = [grp["muscles"].cpu()[None, :].expand(len(grp["coordinates"]), -1).flatten() for grp in groups]
        coord = [grp["coordinates"].cpu()[:, None].expand(-1, len(grp["muscles"])).flatten() for grp in groups]
        none = torch.zeros(0, dtype=torch.long)
        self.register_buffer("_entry_muscle", (torch.cat(muscle) if groups else none).to(device))
        self.register_buffer("_entry_coordinate", (torch.cat(coord) if groups else none).to(device))
        self.register_buffer("moment_arm_slot", self._entry_muscle * self.n_q + self._entry_coordinate)
        self.n_muscles = len(self.names)
        self._row_cache: dict = {}
        self._degrees = [int(grp["exponents"].max()) if grp["exponents"].numel() else 0 for grp in groups]

    def _group(self, g: int) -> tuple[torch.Tensor, ...]:
        return tuple(getattr(self, f"g{g}_{k}") for k in _GROUP_KEYS)

    def _evaluate(self, qf: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every group's lengths ``(N, M)`` in group order, and ∂l/∂q of each group flattened
        coordinate-major and concatenated ``(N, Σ k·M_g)``."""
        ls, dls = [], []
        for g in range(self.n_groups):
            coords, _, E, C, center, half, bounds = self._group(g)
            u = (qf.index_select(-1, coords) - center) / half
            inside = u.clamp(-1.0, 1.0)          # beyond the fitted box: continued linearly
            phi, dphi = _monomials(inside, E, self._degrees[g])
            slope = dphi @ C                                                # (N, k, M_g) ∂l/∂u
            l = phi @ C + ((u - inside)[..., None] * slope).sum(-2)         # (N, M_g)
            held = (l < bounds[0]) | (l > bounds[1])   # far out: the length held, no moment arm
            ls.append(torch.minimum(torch.maximum(l, bounds[0]), bounds[1]))
            dl = torch.where(held[:, None, :], torch.zeros_like(slope), slope) / half[:, None]
            dls.append(dl.flatten(-2))                                      # (N, k * M_g)
        return torch.cat(ls, -1), torch.cat(dls, -1)

    def forward(self, q: torch.Tensor, *, create_graph: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """``q (..., n_q)`` → lengths ``(..., M)`` and moment arms ``(..., M, n_q)`` (``create_graph``
        is accepted for the exact model's signature: the polynomials are always differentiable).
        Outside the fitted coordinate box the lengths continue linearly, and far out they are
        held within the sampled lengths' widened span (see the module doc)."""
        lead = q.shape[:-1]
        qf = q.reshape(-1, q.shape[-1])
        l, dl = self._evaluate(qf)
        r = qf.new_zeros(qf.shape[0], self.n_muscles * self.n_q).index_copy(-1, self.moment_arm_slot, -dl)
        l = l.index_select(-1, self.order)
        return l.reshape(lead + l.shape[-1:]), r.reshape(lead + (self.n_muscles, self.n_q))

    def muscle_kinematics(self, q: torch.Tensor, qd: torch.Tensor, coordinates: torch.Tensor, *,
                          kin=None, create_graph: bool = False, compiled: bool = False
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What a feasibility QP needs, without the dense moment-arm matrix: lengths ``(..., M)``,
        lengthening speeds ∂l/∂q q̇ ``(..., M)`` and the moment arms about ``coordinates`` (C,)
        as rows ``(..., C, M)`` (the same numbers as :meth:`forward`'s, transposed and selected).
        ``compiled``: the polynomials through ``torch.compile`` (:mod:`torchmsk.compiling`).
        ``kin`` and ``create_graph`` are accepted for the signature the exact paths share
        (:meth:`torchmsk.Model.muscle_kinematics`): polynomials need no kinematics and are always
        differentiable."""
        lead = q.shape[:-1]
        qf, qdf = q.reshape(-1, q.shape[-1]), qd.reshape(-1, qd.shape[-1])
        if compiled:
            from ..compiling import compiled_method
            l, dl = compiled_method(self, "_evaluate")(qf)
        else:
            l, dl = self._evaluate(qf)
        take, row_slot = self._rows(coordinates)
        v = dl * qdf.index_select(-1, self._entry_coordinate)
        v = qf.new_zeros(qf.shape[0], self.n_muscles).index_add(-1, self._entry_muscle, v)
        A = qf.new_zeros(qf.shape[0], len(coordinates) * self.n_muscles).index_copy(
            -1, row_slot, -dl.index_select(-1, take))
        l = l.index_select(-1, self.order)
        return (l.reshape(lead + l.shape[-1:]), v.reshape(lead + v.shape[-1:]),
                A.reshape(lead + (len(coordinates), self.n_muscles)))

    def _rows(self, coordinates: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Which flattened ∂l/∂q entries are about ``coordinates`` (C,), and their places in the
        flattened (C, M) rows (cached per coordinate list and device)."""
        key = (tuple(int(c) for c in coordinates), str(self._entry_muscle.device))
        if key not in self._row_cache:
            muscle, coord = self._entry_muscle.cpu(), self._entry_coordinate.cpu().tolist()
            row = {c: i for i, c in enumerate(key[0])}
            take = [e for e, c in enumerate(coord) if c in row]
            rows = torch.tensor([row[coord[e]] for e in take], dtype=torch.long)
            device = self._entry_muscle.device
            self._row_cache[key] = (torch.tensor(take, dtype=torch.long, device=device),
                                    (rows * self.n_muscles + muscle[take]).to(device))
        return self._row_cache[key]

    def box_excess(self, q: torch.Tensor) -> torch.Tensor:
        """How far each frame of ``q (..., n_q)`` lies outside the coordinate box the polynomials
        were fitted in, ``(...,)``: the largest (|q_k − c_k| − h_k) / h_k over every fitted
        coordinate k (box centre c, half-width h), 0 inside. Beyond the box the lengths only
        continue linearly: a motion that leaves it (an effect's conversion, a network's output)
        should be checked, or the paths refitted around it."""
        qf = q.reshape(-1, q.shape[-1])
        out = qf.new_zeros(qf.shape[0])
        for g in range(self.n_groups):
            coords, *_, center, half, _ = self._group(g)
            if len(coords):
                u = ((qf.index_select(-1, coords) - center).abs() - half) / half
                out = torch.maximum(out, u.amax(-1).clamp(min=0.0))
        return out.reshape(q.shape[:-1])

    @property
    def worst(self) -> dict:
        """The largest held-out errors over all muscles (m)."""
        keys = ("length_rms", "length_max", "moment_arm_rms", "moment_arm_max")
        return {k: max(e[k] for e in self.errors.values()) for k in keys}

    @classmethod
    @torch.no_grad()
    def fit(cls, model, *, around: torch.Tensor | None = None, margin: float = 0.35,
            samples: int = 3000, min_degree: int = 2, max_degree: int = 8,
            length_tolerance: float = 5e-4, moment_arm_tolerance: float = 1e-3,
            seed: int = 0, chunk: int = 1000) -> "PolynomialPaths":
        """Fit polynomial paths to ``model``'s exact ones.

        Args:
            model: a :class:`torchmsk.Model` with muscles.
            around: a reference motion ``(..., n_q)``: sample near its frames (each coordinate of a
                random frame moved uniformly by up to ``margin``, rad or m, within its range), as
                OpenSim's PolynomialPathFitter samples around a reference trajectory; None:
                uniformly over the whole coordinate ranges.
            samples: fitting samples (as many again are held out for the errors).
            min_degree, max_degree: the degrees tried, lowest first.
            length_tolerance, moment_arm_tolerance: held-out RMS (m) every muscle of a group must
                meet for its degree to be accepted.
            seed: of the sampling.
        """
        dtype, device = model.dtype, model.device
        free = (~model.dependent).cpu()      # the samples are drawn and fitted on the CPU, float64
        lo, hi = model.range_lo.to(torch.float64).cpu().clone(), model.range_hi.to(torch.float64).cpu().clone()
        gen = torch.Generator().manual_seed(seed)
        ref = None
        if around is not None:
            ref = torch.as_tensor(around, dtype=torch.float64).reshape(-1, model.n_q).cpu()
            if not torch.isfinite(ref).all():
                raise ValueError("the reference motion for the polynomial paths has NaN/inf values")
            lo = torch.maximum(lo, ref.min(0).values - margin)
            hi = torch.maximum(torch.minimum(hi, ref.max(0).values + margin), lo)

        def draw(n):
            if ref is None:         # uniform in the coordinate ranges
                q = lo + (hi - lo) * torch.rand(n, model.n_q, generator=gen, dtype=torch.float64, device="cpu")
            else:                   # the reference's frames, each coordinate moved by up to ±margin
                pick = torch.randint(len(ref), (n,), generator=gen, device="cpu")
                u = torch.rand(n, model.n_q, generator=gen, dtype=torch.float64, device="cpu")
                step = (2 * u - 1) * margin
                q = torch.minimum(torch.maximum(ref[pick] + step, lo), hi)
            q = torch.where(free, q, torch.zeros_like(q))
            return model.enforce_couplers(q.to(dtype=dtype, device=device))

        def exact(q):
            parts = [model.moment_arms(c) for c in q.split(chunk)]
            return (torch.cat([p[0] for p in parts]).to(torch.float64).cpu(),
                    torch.cat([p[1] for p in parts]).to(torch.float64).cpu())

        q_fit, q_test = draw(samples), draw(samples)
        l_fit, r_fit = exact(q_fit)
        l_test, r_test = exact(q_test)
        q_fit, q_test = q_fit.to(torch.float64).cpu(), q_test.to(torch.float64).cpu()
        span = (r_fit.abs().amax(0) > SPAN_THRESHOLD) & free.cpu()[None, :]   # (M, n_q)
        names = list(model.muscle_names)
        by_coords: dict[tuple, list[int]] = {}
        for m in range(len(names)):
            by_coords.setdefault(tuple(span[m].nonzero().flatten().tolist()), []).append(m)
        groups, errors = [], {}
        for coords, muscles in by_coords.items():
            grp, err, degree = _fit_group(q_fit, l_fit, r_fit, q_test, l_test, r_test, list(coords), muscles,
                                  lo, hi, min_degree, max_degree, length_tolerance, moment_arm_tolerance,
                                  [names[i] for i in muscles])
            groups.append({k: (v.to(device=device, dtype=dtype) if v.is_floating_point() else v.to(device))
                           for k, v in grp.items()})
            coord_names = [model.coordinate_names[c] for c in coords]
            for m, e in zip(muscles, err):
                errors[names[m]] = {**e, "coordinates": coord_names, "degree": degree}
        out = cls(names, model.n_q, groups, errors)
        w = out.worst
        log.info("polynomial paths: %d muscles in %d coordinate groups; held-out worst RMS: length "
                 "%.2g mm, moment arm %.2g mm", len(names), len(groups), 1e3 * w["length_rms"],
                 1e3 * w["moment_arm_rms"])
        return out


def _rms_max(x: torch.Tensor) -> tuple[float, float]:
    """RMS and largest magnitude of ``x`` (0, 0 when empty: a muscle spanning no coordinate)."""
    return (float(x.pow(2).mean().sqrt()), float(x.abs().max())) if x.numel() else (0.0, 0.0)


def _fit_group(q_fit, l_fit, r_fit, q_test, l_test, r_test, coords, muscles, lo, hi,
               min_degree, max_degree, length_tol, arm_tol, names) -> tuple[dict, list[dict], int]:
    """Least-squares fit of one group's lengths and moment arms, degree raised until the held-out
    errors meet the tolerances; float64 throughout. Returns the group's buffers, each muscle's
    held-out errors and the degree."""
    c = torch.tensor(coords, dtype=torch.long)
    m = torch.tensor(muscles, dtype=torch.long)
    k = len(coords)
    center, half = (lo[c] + hi[c]) / 2, ((hi[c] - lo[c]) / 2).clamp(min=1e-9)
    u_fit, u_test = (q_fit[:, c] - center) / half, (q_test[:, c] - center) / half
    r_fit_g = r_fit[:, m][:, :, c].transpose(-1, -2)                       # (S, k, M_g)
    r_test_g = r_test[:, m][:, :, c].transpose(-1, -2)
    best = None
    for degree in range(min_degree if k else 0, (max_degree if k else 0) + 1):
        E = _exponents(k, degree)
        phi, dphi = _monomials(u_fit, E)
        # rows: lengths, then −∂l/∂q_j for each spanned coordinate (both in metres)
        A = torch.cat([phi] + [-dphi[:, j] / half[j] for j in range(k)], 0)
        B = torch.cat([l_fit[:, m]] + [r_fit_g[:, j] for j in range(k)], 0)
        C = torch.linalg.lstsq(A, B, driver="gelsd").solution                 # (P, M_g)
        phi_t, dphi_t = _monomials(u_test, E)
        el = phi_t @ C - l_test[:, m]                                          # (S, M_g)
        er = -(dphi_t @ C) / half[:, None] - r_test_g                          # (S, k, M_g)
        err = []
        for i in range(len(muscles)):
            (l_rms, l_max), (r_rms, r_max) = _rms_max(el[:, i]), _rms_max(er[:, :, i])
            err.append({"length_rms": l_rms, "length_max": l_max, "moment_arm_rms": r_rms,
                        "moment_arm_max": r_max})
        worst = max(max(e["length_rms"] / length_tol, e["moment_arm_rms"] / arm_tol) for e in err)
        if best is None or worst < best[0]:
            best = (worst, E, C, err, degree)
        if worst <= 1.0:
            break
    worst, E, C, err, degree = best
    if not math.isfinite(worst) or worst > 1.0:
        log.warning("polynomial paths: %s miss the tolerances at degree %d (worst %.2g x tolerance)",
                    ", ".join(names), degree, worst)
    lm = l_fit[:, m]
    lmin, lmax = lm.min(0).values, lm.max(0).values
    bounds = torch.stack([torch.maximum(lmin - 0.5 * (lmax - lmin), 0.5 * lmin),
                          lmax + 0.5 * (lmax - lmin)])                                # (2, M_g)
    return {"coordinates": c, "muscles": m, "exponents": E, "coefficients": C, "center": center,
            "half": half, "length_bounds": bounds}, err, degree
