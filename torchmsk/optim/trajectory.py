"""Motion trajectories as cubic B-splines with a free end time (paper §7, eqs. 9 and 12).

Each coordinate i is θ_i(t) = Σ_j c_i^j B^j(u), u = (t − t0) / (t_f − t0) ∈ [0, 1], on a clamped
uniform cubic knot vector with m control points. The optimisation variables are the coefficients
c ``(m, n_q)`` and the end time t_f. The motion is sampled at T fixed normalised times, so the basis
matrices are constant and derivatives are analytic: θ̇ = Σ c B'(u) / (t_f − t0) and
θ̈ = Σ c B''(u) / (t_f − t0)² — changing t_f slows down or speeds up the whole motion.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy.interpolate import BSpline
from torch import nn

from ..errors import ConfigError, MotionError

__all__ = ["BSplineTrajectory", "bspline_basis"]


def bspline_basis(u: np.ndarray, n_ctrl: int, degree: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clamped uniform B-spline basis on [0, 1] and its first two derivatives at ``u (T,)``:
    three ``(T, n_ctrl)`` matrices."""
    if n_ctrl < degree + 1:
        raise ConfigError(f"a degree-{degree} B-spline needs at least {degree + 1} control points")
    inner = np.linspace(0.0, 1.0, n_ctrl - degree + 1)
    knots = np.concatenate([np.zeros(degree), inner, np.ones(degree)])
    out = []
    for nu in range(3):
        cols = []
        for j in range(n_ctrl):
            c = np.zeros(n_ctrl)
            c[j] = 1.0
            cols.append(BSpline(knots, c, degree, extrapolate=False)(u, nu=nu))
        out.append(np.nan_to_num(np.stack(cols, -1)))
    return tuple(out)


class BSplineTrajectory(nn.Module):
    """q(t) of all coordinates as cubic B-splines, with the end time as a parameter.

    Args:
        coefficients: initial control points ``(m, n_q)``.
        t0, tf: start and end time of the motion (s); ``tf`` is optimised unless ``fixed_tf``.
        n_frames: number of samples T of the motion over [t0, tf].
    """

    def __init__(self, coefficients: torch.Tensor, t0: float, tf: float, n_frames: int, *,
                 fixed_tf: bool = False, scale: torch.Tensor | None = None):
        super().__init__()
        if not tf > t0:
            raise MotionError(f"the end time {tf} must be after the start time {t0}")
        m = coefficients.shape[0]
        u = np.linspace(0.0, 1.0, n_frames)
        B0, B1, B2 = bspline_basis(u, m)
        dt = coefficients.dtype
        self.register_buffer("B0", torch.tensor(B0, dtype=dt, device=coefficients.device))
        self.register_buffer("B1", torch.tensor(B1, dtype=dt, device=coefficients.device))
        self.register_buffer("B2", torch.tensor(B2, dtype=dt, device=coefficients.device))
        # the optimisation variable is a scaled change of the coefficients: equal steps in it move
        # each coordinate by its own typical amount (e.g. less for translations than rotations)
        self.register_buffer("base", coefficients.detach().clone())
        self.register_buffer("scale", torch.ones(coefficients.shape[-1], dtype=dt, device=coefficients.device)
                             if scale is None else scale.to(dt).clone())
        self.delta = nn.Parameter(torch.zeros_like(coefficients))
        self.t0 = float(t0)
        # optimise log(duration): keeps t_f > t0 without a constraint
        self.log_duration = nn.Parameter(torch.tensor(math.log(tf - t0), dtype=dt, device=coefficients.device),
                                         requires_grad=not fixed_tf)

    @classmethod
    def fit(cls, times, q: torch.Tensor, n_ctrl: int | None = None, *, knot_spacing: float = 0.05,
            smoothing: float = 1e-8, fixed_tf: bool = False, scale: torch.Tensor | None = None
            ) -> "BSplineTrajectory":
        """Least-squares fit to a captured motion ``q (T, n_q)`` at uniform ``times (T,)``.

        ``n_ctrl`` defaults to one control point per ``knot_spacing`` seconds (+3). A captured
        motion shorter than one spline span (fewer frames than control points) is an error.
        """
        times = np.asarray(times, float)
        if len(times) < 2 or not np.all(np.diff(times) > 0):
            raise MotionError("the motion's time stamps must increase")
        steps = np.diff(times)
        if steps.max() - steps.min() > 1e-6 * max(steps.mean(), 1e-12) + 1e-9:
            raise MotionError("the motion must be sampled uniformly in time to fit a trajectory")
        duration = times[-1] - times[0]
        m = n_ctrl or max(4, int(math.ceil(duration / knot_spacing)) + 3)
        if len(times) < m or m < 4:
            raise MotionError(f"the motion has {len(times)} frames over {duration:.3f} s, fewer than "
                              f"one cubic spline span needs ({m} control points); give a longer motion "
                              f"or a larger knot spacing")
        B0, _, _ = bspline_basis((times - times[0]) / duration, m)
        A = torch.tensor(B0, dtype=q.dtype, device=q.device)
        # ridge on second differences of the coefficients: a stable, smooth least-squares fit
        D = torch.diff(torch.eye(m, dtype=q.dtype, device=q.device), n=2, dim=0)
        lhs = A.T @ A + smoothing * len(times) * (D.T @ D)
        c = torch.linalg.solve(lhs, A.T @ q.detach())
        return cls(c, times[0], times[-1], len(times), fixed_tf=fixed_tf, scale=scale)

    @property
    def coefficients(self) -> torch.Tensor:
        """Control points ``(m, n_q)``."""
        return self.base + self.delta * self.scale

    @property
    def tf(self) -> torch.Tensor:
        return self.t0 + self.log_duration.exp()

    @property
    def n_frames(self) -> int:
        return self.B0.shape[0]

    def times(self) -> torch.Tensor:
        """Sample times ``(T,)`` (they follow t_f)."""
        u = torch.linspace(0.0, 1.0, self.n_frames, dtype=self.B0.dtype, device=self.B0.device)
        return self.t0 + u * self.log_duration.exp()

    def forward(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """q, q̇, q̈ ``(T, n_q)`` at the sample times."""
        T = self.log_duration.exp()
        c = self.coefficients
        return self.B0 @ c, (self.B1 @ c) / T, (self.B2 @ c) / (T * T)
