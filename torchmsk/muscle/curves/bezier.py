"""OpenSim's quintic Bézier smooth segmented functions (``SmoothSegmentedFunction``), built in numpy
and evaluated in torch."""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from ...errors import ModelError


_SQRT_EPS = math.sqrt(np.finfo(float).eps)
# Power-basis coefficients of the Bernstein basis of degree 5: a = _BEZIER_TO_POWER @ p.
_BEZIER_TO_POWER = np.array([[math.comb(5, i) * math.comb(5 - i, k - i) * (-1) ** (k - i) if k >= i else 0.0
                              for i in range(6)] for k in range(6)], dtype=np.float64)


def _scale_curviness(curviness: float) -> float:
    # SmoothSegmentedFunctionFactory::scaleCurviness
    return 0.1 + 0.8 * curviness


def _corner(x0: float, y0: float, dydx0: float, x1: float, y1: float, dydx1: float, c: float,
            where: str) -> tuple[list[float], list[float]]:
    """The 6 control points of a C-shaped quintic Bézier corner from (x0, y0) with slope dydx0 to
    (x1, y1) with slope dydx1 (SegmentedQuinticBezierToolkit::calcQuinticBezierCornerControlPoints)."""
    if abs(dydx0 - dydx1) > _SQRT_EPS:
        xc = (y1 - y0 - x1 * dydx1 + x0 * dydx0) / (dydx0 - dydx1)
    else:
        xc = 0.5 * (x1 + x0)
    yc = (xc - x1) * dydx1 + y1
    a = (xc - x0) ** 2 + (yc - y0) ** 2
    b = (xc - x1) ** 2 + (yc - y1) ** 2
    d = (x1 - x0) ** 2 + (y1 - y0) ** 2
    if not (d > a and d > b):
        raise ModelError(f"{where}: the curve parameters do not form a C-shaped Bezier corner between "
                         f"({x0:.6g}, {y0:.6g}) and ({x1:.6g}, {y1:.6g}); use OpenSim-valid parameter values")
    x0m, y0m = x0 + c * (xc - x0), y0 + c * (yc - y0)
    x1m, y1m = x1 + c * (xc - x1), y1 + c * (yc - y1)
    return [x0, x0m, x0m, x1m, x1m, x1], [y0, y0m, y0m, y1m, y1m, y1]


class _BezierSpec:
    """One muscle's curve: control points (n_segments, 6) and the linear extrapolation outside."""

    def __init__(self, corners: list[tuple[list[float], list[float]]], x0: float, x1: float, y0: float,
                 y1: float, dydx0: float, dydx1: float) -> None:
        self.px = np.array([c[0] for c in corners], dtype=np.float64)
        self.py = np.array([c[1] for c in corners], dtype=np.float64)
        self.ends = (x0, x1, y0, y1, dydx0, dydx1)

    def swapped(self) -> _BezierSpec:
        """The inverse function x(y): the same control points with x and y exchanged; an end slope
        of 0 becomes a held (constant) end, since the inverse has no slope there."""
        x0, x1, y0, y1, s0, s1 = self.ends
        spec = _BezierSpec([], y0, y1, x0, x1, 1.0 / s0 if s0 != 0 else 0.0, 1.0 / s1 if s1 != 0 else 0.0)
        spec.px, spec.py = self.py.copy(), self.px.copy()
        return spec


class _SegmentedQuinticBezier(nn.Module):
    """Per-muscle quintic Bézier spline y(x), evaluated batched over ``(..., n_muscles)``.

    Buffers: ``ax``, ``ay`` (6, n_muscles·n_segments) power-basis coefficients of x(u) and y(u)
    (coefficient k of muscle m's segment s at column m·n_segments + s); ``starts``
    (n_muscles, n_segments) the first x of each segment; ``ends`` (6, n_muscles) = x0, x1, y0, y1,
    dydx0, dydx1. Inside [x0, x1] the segment's u is solved from x(u) = x by bisection then Newton
    (no graph), then two differentiable Newton steps restore exact first and second derivatives
    through autograd; outside, y is linear (SmoothSegmentedFunction).
    """

    # 16 bisections bracket u to 1.5e-5, so that Newton converges even next to an inverse curve's
    # end (a near-triple root, where it gains only a factor 2/3 per step until close).
    BISECTION_STEPS = 16
    NEWTON_STEPS = 5

    def __init__(self, specs: list[_BezierSpec]) -> None:
        super().__init__()
        n_seg = {s.px.shape[0] for s in specs}
        assert len(n_seg) == 1, "all muscles' curves of one kind have the same number of segments"
        self.n_segments = n_seg.pop()
        px = np.stack([s.px for s in specs])
        py = np.stack([s.py for s in specs])
        # Coefficient-major layout: each gathered coefficient is a contiguous (..., n_muscles) tensor.
        self.register_buffer("ax", torch.as_tensor((px @ _BEZIER_TO_POWER.T).reshape(-1, 6).T.copy()))
        self.register_buffer("ay", torch.as_tensor((py @ _BEZIER_TO_POWER.T).reshape(-1, 6).T.copy()))
        self.register_buffer("starts", torch.as_tensor(px[:, :, 0].copy()))
        self.register_buffer("ends", torch.as_tensor(np.array([s.ends for s in specs], dtype=np.float64).T.copy()))

    @staticmethod
    def _poly(a: Tensor, u: Tensor) -> Tensor:
        out = a[5]
        for k in (4, 3, 2, 1, 0):
            out = out * u + a[k]
        return out

    @staticmethod
    def _poly_du(a: Tensor, u: Tensor) -> Tensor:
        out = 5.0 * a[5]
        for k in (4, 3, 2, 1):
            out = out * u + k * a[k]
        return out

    def _segment_coefficients(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The power-basis coefficients ``(6, ..., n_muscles)`` of the segment holding each x."""
        starts = self.starts.to(dtype=x.dtype, device=x.device)
        segment = (x.unsqueeze(-1) >= starts[:, 1:]).sum(-1)  # (..., n_muscles)
        column = segment + self.n_segments * torch.arange(x.shape[-1], device=x.device)
        ax = self.ax.to(dtype=x.dtype, device=x.device)[:, column]
        ay = self.ay.to(dtype=x.dtype, device=x.device)[:, column]
        return ax, ay

    def _solve_u(self, ax: Tensor, x: Tensor) -> Tensor:
        with torch.no_grad():
            xd = x.detach()
            u = torch.full_like(xd, 0.5)
            step = 0.25
            for _ in range(self.BISECTION_STEPS):  # x(u) increases on every segment
                u = u + torch.where(self._poly(ax, u) < xd, step, -step)
                step *= 0.5
            for _ in range(self.NEWTON_STEPS):
                u = (u - (self._poly(ax, u) - xd) / self._poly_du(ax, u)).clamp(0.0, 1.0)
        for _ in range(2):  # differentiable: du/dx = 1/x'(u) and d2u/dx2 exact at convergence
            u = u - (self._poly(ax, u) - x) / self._poly_du(ax, u)
        return u

    @staticmethod
    def _inside(x: Tensor, x0: Tensor, x1: Tensor) -> Tensor:
        # torch.where rather than min/max, whose gradient is halved at x == x0 or x1.
        return torch.where(x < x0, x0, torch.where(x > x1, x1, x))

    def _end(self, i: int, x: Tensor) -> Tensor:
        return self.ends[i].to(dtype=x.dtype, device=x.device)

    def forward(self, x: Tensor) -> Tensor:
        """y(x), ``(..., n_muscles)``."""
        x0, x1, y0, y1, s0, s1 = (self._end(i, x) for i in range(6))
        inside = self._inside(x, x0, x1)
        ax, ay = self._segment_coefficients(inside)
        y = self._poly(ay, self._solve_u(ax, inside))
        # The ends themselves take the linear branch: exact y0, y1 there, where an inverse curve
        # (whose end slope was 0) has a triple root in u that Newton would approach only linearly.
        return torch.where(x <= x0, y0 + s0 * (x - x0), torch.where(x >= x1, y1 + s1 * (x - x1), y))

    def derivative(self, x: Tensor) -> Tensor:
        """dy/dx = y'(u)/x'(u) inside, the end slopes outside; ``(..., n_muscles)``."""
        x0, x1, _, _, s0, s1 = (self._end(i, x) for i in range(6))
        inside = self._inside(x, x0, x1)
        ax, ay = self._segment_coefficients(inside)
        u = self._solve_u(ax, inside)
        d = self._poly_du(ay, u) / self._poly_du(ax, u)
        return torch.where(x <= x0, s0.expand_as(d), torch.where(x >= x1, s1.expand_as(d), d))
