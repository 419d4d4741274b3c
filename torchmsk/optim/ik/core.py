"""Records, model points and the batched projected Levenberg–Marquardt of :mod:`torchmsk.optim.ik`."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ...errors import ModelError


@dataclass
class CoordinateTargets:
    """Coordinate tasks: coordinates ``index (K,)`` held near ``value (T, K)`` or ``(K,)`` with
    weights ``weight (K,)`` (OpenSim's ``IKCoordinateTask``)."""
    index: torch.Tensor
    value: torch.Tensor
    weight: torch.Tensor


#: Per-frame outcomes of :func:`~torchmsk.optim.ik.solve_ik` (``IKResult.status``):
#:
#: - ``solved``: the visible markers (and coordinate tasks) determine the pose, the solver
#:   converged, and the frame's error does not stand out from the trial's (no detectable local
#:   minimum);
#: - ``undetermined``: too few visible markers to determine the pose (a free coordinate that no
#:   visible marker moves, or a rank-deficient Gauss–Newton matrix at the solution); ``q`` is
#:   NaN there (``undetermined="skip"``);
#: - ``interpolated``: an undetermined frame in a short gap, filled from the solved frames on
#:   either side (``undetermined="interpolate"``);
#: - ``suspect``: solved, but the error stands out from the trial's even after restarts from the
#:   neighbours, the default pose and a coarse global solve (a local minimum that could not be
#:   left, or a frame whose markers disagree with the model);
#: - ``not_converged``: the iteration limit came first.
STATUSES = ("solved", "undetermined", "interpolated", "suspect", "not_converged")


@dataclass
class IKResult:
    """``q (T, n_q)`` (rad, m, model order; couplers enforced; NaN rows for frames left out),
    per-frame marker errors (m) over the markers seen in that frame — ``errors (T, M)`` (NaN
    where unseen), ``rms (T,)``, ``max (T,)`` (NaN where no marker is seen) — the objective
    ``cost (T,)``, ``converged (T,)`` (True only for ``solved`` frames), the LM ``iterations``
    run, ``status (T,)`` (strings of :data:`STATUSES`), ``seen (T,)`` the number of weighted
    markers seen per frame, ``unobserved`` the coordinates no marker or task observes in any
    frame (held at ``q0``), and ``time (T,)``."""
    q: torch.Tensor
    errors: torch.Tensor
    rms: torch.Tensor
    max: torch.Tensor
    cost: torch.Tensor
    converged: torch.Tensor
    iterations: int
    marker_names: list[str] = field(default_factory=list)
    time: np.ndarray | None = None
    status: np.ndarray | None = None
    seen: torch.Tensor | None = None
    unobserved: list[str] = field(default_factory=list)

    @property
    def solved(self) -> np.ndarray:
        """``(T,)`` True where :attr:`status` is ``solved``."""
        return self.status == "solved"

    def summary(self) -> dict:
        """Frame counts per status, and the marker error over the ``solved`` frames only
        (``rms_mean``, ``max``; m; NaN when none is solved)."""
        counts = {s: int((self.status == s).sum()) for s in STATUSES}
        ok = torch.as_tensor(self.solved, device=self.rms.device)
        rms = self.rms[ok]
        return {"frames": len(self.status), **counts,
                "rms_mean": float(rms.mean()) if len(rms) else math.nan,
                "max": float(self.max[ok].max()) if len(rms) else math.nan}


# ---- model side ------------------------------------------------------------------------------------
def model_marker_points(model, names) -> tuple[torch.Tensor, torch.Tensor]:
    """Body indices ``(M,)`` and body-frame locations ``(M, 3)`` of the model markers ``names``.

    Raises:
        ModelError naming the markers the model does not have.
    """
    index = {n: i for i, n in enumerate(model.marker_names)}
    missing = [n for n in names if n not in index]
    if missing:
        raise ModelError(f"model {model.spec.name!r} ({model.spec.file}) has no markers {missing}; "
                         f"its markers are {model.marker_names}")
    idx = torch.tensor([index[n] for n in names], dtype=torch.long, device=model.device)
    return model.marker_body[idx], model.marker_local[idx]


def _points(model, q, body, local, jacobians: bool):
    if jacobians:
        return model.point_kinematics(q, body, local)
    kin = model.kinematics(q)
    return kin.q, model.points_in_ground(kin.R, kin.p, body, local), None


def marker_errors(model, q: torch.Tensor, targets: torch.Tensor, body: torch.Tensor,
                  local: torch.Tensor) -> torch.Tensor:
    """Distances ``(..., M)`` between model points at ``q (..., n_q)`` and ``targets (..., M, 3)``
    (NaN where the target is NaN)."""
    _, x, _ = _points(model, q, body, local, False)
    return (x - targets).norm(dim=-1)


# ---- the batched projected Levenberg–Marquardt ---------------------------------------------------------
@dataclass
class _Problem:
    targets: torch.Tensor        # (T, M, 3), NaN = unseen
    body: torch.Tensor           # (M,)
    local: torch.Tensor          # (M, 3)
    sqrt_w: torch.Tensor         # (T, M) sqrt of normalised weights (0 where unseen)
    coords: CoordinateTargets | None
    lo: torch.Tensor             # (n_q,) bounds (+-inf where free)
    hi: torch.Tensor
    smoothness: float


def _normalised_weights(targets: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    seen = torch.isfinite(targets).all(-1)                                  # (T, M)
    w = torch.where(seen, weights.expand_as(seen), torch.zeros((), dtype=weights.dtype,
                                                               device=weights.device))
    total = w.sum(-1, keepdim=True)
    return torch.where(total > 0, w / total.clamp_min(1e-300), w)


def _evaluate(model, q, prob: _Problem, rows: torch.Tensor | None = None):
    """Cost ``(B,)``, gradient ``(B, n_q)`` and Gauss–Newton matrix ``(B, n_q, n_q)`` at ``q``."""
    y = prob.targets if rows is None else prob.targets[rows]
    sw = prob.sqrt_w if rows is None else prob.sqrt_w[rows]

    q, x, J = _points(model, q, prob.body, prob.local, True)
    # rows ordered (component, marker): point_kinematics' Jacobian memory is (B, 3, M, n), so
    # the stacked Jacobian is a view, not a copy
    e = (torch.nan_to_num(x - y) * sw[..., None]).transpose(-1, -2).flatten(-2)   # (B, 3M)
    Jf = (J.transpose(-3, -2) * sw[..., None, :, None]).flatten(-3, -2)          # (B, 3M, n)
    H = Jf.transpose(-1, -2) @ Jf
    g = (Jf.transpose(-1, -2) @ e[..., None])[..., 0]
    cost = 0.5 * (e * e).sum(-1)
    c = prob.coords
    if c is not None and len(c.index):
        v = c.value if c.value.dim() == 1 or rows is None else c.value[rows]
        d = q[..., c.index] - v
        cost = cost + 0.5 * (c.weight * d * d).sum(-1)
        g = g.index_add(-1, c.index, c.weight * d)
        diag = torch.zeros_like(g).index_add(-1, c.index, c.weight.expand_as(d))
        H = H + torch.diag_embed(diag)
    return q, cost, g, H


def _lm(model, q: torch.Tensor, prob: _Problem, free: torch.Tensor, iterations: int,
        tolerance: float, rows: torch.Tensor | None = None, gauss_newton: bool = False):
    """Projected LM from ``q (B, n_q)`` with the coordinates ``free (n_q,)`` (or per guess,
    ``(B, n_q)``) optimised; ``rows``
    are the frames of ``prob`` that the ``B`` guesses belong to (default: all frames).

    Frames that have converged drop out of the batch, so late iterations cost little.
    Returns (q, cost, converged, iterations run), and with ``gauss_newton`` the Gauss–Newton
    matrices ``(B, n_q, n_q)`` at the returned ``q``."""
    B, n = q.shape
    frames = torch.arange(B, device=q.device) if rows is None else rows
    q, cost, g, H = _evaluate(model, q, prob, frames)
    mu = torch.full((B,), 1e-3, dtype=q.dtype, device=q.device)
    converged = torch.zeros(B, dtype=torch.bool, device=q.device)
    it = 0
    for it in range(1, iterations + 1):
        idx = torch.nonzero(~converged)[:, 0]
        qa, ga, Ha, mua = q[idx], g[idx], H[idx], mu[idx]
        at_lo = (qa <= prob.lo + 1e-12) & (ga > 0)
        at_hi = (qa >= prob.hi - 1e-12) & (ga < 0)
        fa = free if free.dim() == 1 else free[idx]
        m = (fa & ~at_lo & ~at_hi).to(q.dtype)                             # (b, n) active set
        Hm = Ha * m[:, :, None] * m[:, None, :]
        d = torch.diagonal(Hm, dim1=-2, dim2=-1)
        A = Hm + torch.diag_embed(mua[:, None] * (d + 1e-9) + (1.0 - m) + 1e-12)
        rhs = -(ga * m)
        L, info = torch.linalg.cholesky_ex(A)
        step = torch.cholesky_solve(rhs[..., None], L)[..., 0]
        bad = info != 0
        if bool(bad.any()):
            step = torch.where(bad[:, None], torch.linalg.lstsq(A, rhs[..., None]).solution[..., 0],
                               step)
        step = step * m
        # converged where the (nearly undamped) Gauss–Newton model predicts a negligible
        # decrease: no trial evaluation needed
        predicted = -(ga * step).sum(-1) - 0.5 * (step * (Hm @ step[..., None])[..., 0]).sum(-1)
        settled = (predicted <= tolerance * (cost[idx] + 1e-12)) & (mua <= 1e-2)
        if bool(settled.any()):
            converged = converged.index_copy(0, idx, settled)
            keep = torch.nonzero(~settled)[:, 0]
            if len(keep) == 0:
                break
            idx, qa, ga, Ha, mua, step = idx[keep], qa[keep], ga[keep], Ha[keep], mua[keep], step[keep]
        trial = torch.minimum(torch.maximum(qa + step, prob.lo), prob.hi)
        qt, ct, gt, Ht = _evaluate(model, model.enforce_couplers(trial), prob, frames[idx])
        ca = cost[idx]
        ok = torch.isfinite(ct) & (ct <= ca)
        gain = (ca - ct).clamp_min(0)
        small = (gain <= tolerance * (ca + 1e-12)) | (step.abs().amax(-1) < 1e-9)
        done = (ok & small) | (~ok & (mua > 1e7))
        q = q.index_copy(0, idx, torch.where(ok[:, None], qt, qa))
        cost = cost.index_copy(0, idx, torch.where(ok, ct, ca))
        g = g.index_copy(0, idx, torch.where(ok[:, None], gt, ga))
        H = H.index_copy(0, idx, torch.where(ok[:, None, None], Ht, Ha))
        mu = mu.index_copy(0, idx, torch.where(ok, (mua / 3).clamp_min(1e-9),
                                               (mua * 4).clamp_max(1e8)))
        converged = converged.index_copy(0, idx, converged[idx] | done)
        if bool(converged.all()):
            break
    return (q, cost, converged, it, H) if gauss_newton else (q, cost, converged, it)


# ---- temporal smoothness: all frames coupled ------------------------------------------------------------
def _second_difference(v: torch.Tensor) -> torch.Tensor:
    """``(L v)_t = sum over neighbours s of (v_t - v_s)`` for ``v (T, n)``: the gradient of
    1/2 sum_t |v_t - v_(t-1)|^2."""
    out = torch.zeros_like(v)
    d = v[1:] - v[:-1]
    out[1:] += d
    out[:-1] -= d
    return out


def _pcg(matvec, rhs: torch.Tensor, precond, iterations: int = 60, tol: float = 1e-12):
    """Preconditioned conjugate gradients on ``(T, n)`` vectors (one global system)."""
    x = torch.zeros_like(rhs)
    r = rhs.clone()
    z = precond(r)
    p = z.clone()
    rz = (r * z).sum()
    base = rz.abs().clamp_min(1e-300)
    for _ in range(iterations):
        Ap = matvec(p)
        alpha = rz / (p * Ap).sum().clamp_min(1e-300)
        x = x + alpha * p
        r = r - alpha * Ap
        z = precond(r)
        rz_new = (r * z).sum()
        if float(rz_new.abs() / base) < tol:
            break
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x


def _lm_smooth(model, q: torch.Tensor, prob: _Problem, free: torch.Tensor, iterations: int,
               tolerance: float):
    """Levenberg–Marquardt on the whole trial with ``1/2 lambda sum |q_t - q_(t-1)|^2``: the
    normal equations are block tridiagonal (per-frame Gauss–Newton blocks plus the smoothness
    coupling); they are solved by conjugate gradients preconditioned with the per-frame blocks'
    Cholesky factors, all frames batched. Steps are accepted on the total objective."""
    lam = prob.smoothness
    frames = torch.arange(q.shape[0], device=q.device)
    alone = _Problem(prob.targets, prob.body, prob.local, prob.sqrt_w, prob.coords, prob.lo,
                     prob.hi, 0.0)

    def total(qq, cost):
        d = qq[1:] - qq[:-1]
        return cost.sum() + 0.5 * lam * (d * d).sum()

    q, cost, g, H = _evaluate(model, q, alone, frames)
    f = total(q, cost)
    mu = 1e-3
    converged = False
    it = 0
    for it in range(1, iterations + 1):
        G = g + lam * _second_difference(q)
        at_lo = (q <= prob.lo + 1e-12) & (G > 0)
        at_hi = (q >= prob.hi - 1e-12) & (G < 0)
        m = (free & ~at_lo & ~at_hi).to(q.dtype)
        Hm = H * m[:, :, None] * m[:, None, :]
        d = torch.diagonal(Hm, dim1=-2, dim2=-1)
        block = Hm + torch.diag_embed(mu * (d + 1e-9) + 2 * lam * m + (1.0 - m) + 1e-12)
        L, _ = torch.linalg.cholesky_ex(block)

        def matvec(v, Hm=Hm, d=d, m=m):
            own = (Hm @ v[..., None])[..., 0] + (mu * (d + 1e-9) + (1.0 - m) + 1e-12) * v
            return own + lam * m * _second_difference(v * m)

        def precond(r, L=L):
            return torch.cholesky_solve(r[..., None], L)[..., 0]

        step = _pcg(matvec, -(G * m), precond) * m
        trial = model.enforce_couplers(torch.minimum(torch.maximum(q + step, prob.lo), prob.hi))
        qt, ct, gt, Ht = _evaluate(model, trial, alone, frames)
        ft = total(qt, ct)
        if bool(torch.isfinite(ft)) and float(ft) <= float(f):
            small = (float(f - ft) <= tolerance * (float(f) + 1e-12)
                     or float(step.abs().max()) < tolerance)
            q, cost, g, H, f = qt, ct, gt, Ht, ft
            mu = max(mu / 3, 1e-9)
            if small:
                converged = True
                break
        else:
            mu = mu * 4
            if mu > 1e7:
                converged = True
                break
    return q, cost, torch.full((q.shape[0],), converged, device=q.device), it


