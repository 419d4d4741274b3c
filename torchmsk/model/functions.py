"""OpenSim's scalar functions, evaluated for many functions and frames at once.

Every function an OpenSim model uses to drive a joint axis, a moving path point or a coupled
coordinate (``Constant``, ``LinearFunction``, ``PolynomialFunction``, ``SimmSpline``,
``NaturalCubicSpline``, ``PiecewiseLinearFunction``, ``PiecewiseConstantFunction`` and
``MultiplierFunction`` of any of them) is a piecewise polynomial in its argument. They are
compiled once into one padded table — breakpoints ``(F, K)`` and coefficients ``(F, K+1, D+1)``
about each segment's left breakpoint — so a :class:`FunctionBank` evaluates all ``F`` functions,
with their first and second derivatives, in one vectorised pass (no loop over functions).

Splines follow OpenSim exactly: SimmSpline and NaturalCubicSpline use the Forsythe–Malcolm–Moler
cubic (end conditions from third divided differences, as OpenSim's ``calcCoefficients``; the two
classes share that code in OpenSim), with linear extrapolation by the end slopes outside the knots.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from ..errors import ModelError
from .spec import Constant, Function, Linear, Multiplier, Polynomial, Spline

__all__ = ["FunctionBank", "piecewise_polynomial", "fmm_cubic_coefficients"]

_TINY = 1e-10  # OpenSim's TINY_NUMBER guard on knot spacing


def fmm_cubic_coefficients(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coefficients (b, c, d) of OpenSim's SimmSpline: y_k + b_k dx + c_k dx² + d_k dx³ on [x_k, x_k+1].

    Forsythe, Malcolm & Moler (1977) ``spline``: a cubic interpolant whose end third derivatives
    match those of the cubics through the first / last four points.
    """
    n = len(x)
    b, c, d = np.zeros(n), np.zeros(n), np.zeros(n)
    if n == 2:
        b[:] = (y[1] - y[0]) / max(_TINY, x[1] - x[0])
        return b, c, d
    nm1, nm2 = n - 1, n - 2
    d[0] = max(_TINY, x[1] - x[0])
    c[1] = (y[1] - y[0]) / d[0]
    for i in range(1, nm1):
        d[i] = max(_TINY, x[i + 1] - x[i])
        b[i] = 2.0 * (d[i - 1] + d[i])
        c[i + 1] = (y[i + 1] - y[i]) / d[i]
        c[i] = c[i + 1] - c[i]
    b[0], b[nm1] = -d[0], -d[nm2]
    c[0] = c[nm1] = 0.0
    if n > 3:
        d31 = max(_TINY, x[3] - x[1])
        d20 = max(_TINY, x[2] - x[0])
        d1 = max(_TINY, x[nm1] - x[n - 3])
        d2 = max(_TINY, x[nm2] - x[n - 4])
        d30 = max(_TINY, x[3] - x[0])
        d3 = max(_TINY, x[nm1] - x[n - 4])
        c[0] = (c[2] / d31 - c[1] / d20) * d[0] * d[0] / d30
        c[nm1] = -(c[nm2] / d1 - c[n - 3] / d2) * d[nm2] * d[nm2] / d3
    for i in range(1, n):  # forward elimination of the tridiagonal system
        t = d[i - 1] / b[i - 1]
        b[i] -= t * d[i - 1]
        c[i] -= t * c[i - 1]
    c[nm1] /= b[nm1]
    for i in range(nm2, -1, -1):  # back substitution
        c[i] = (c[i] - d[i] * c[i + 1]) / b[i]
    b[nm1] = (y[nm1] - y[nm2]) / d[nm2] + d[nm2] * (c[nm2] + 2.0 * c[nm1])
    for i in range(nm1):
        b[i] = (y[i + 1] - y[i]) / d[i] - d[i] * (c[i + 1] + 2.0 * c[i])
        d[i] = (c[i + 1] - c[i]) / d[i]
        c[i] *= 3.0
    c[nm1] *= 3.0
    d[nm1] = d[nm2]
    return b, c, d


def piecewise_polynomial(f: Function) -> tuple[np.ndarray, np.ndarray]:
    """A function as (breaks (K,), coeffs (K+1, D+1)): segment s covers [breaks[s-1], breaks[s])
    (segment 0 everything below breaks[0], segment K everything from breaks[K-1] up), and is
    ``sum_k coeffs[s, k] * (x - base_s)**k`` with base_s = breaks[max(s-1, 0)]."""
    if isinstance(f, Constant):
        return np.zeros(0), np.array([[f.value]])
    if isinstance(f, Linear):
        # base of the single segment is breaks[max(-1,0)] -> use a break at 0 so base = 0
        return np.array([0.0]), np.array([[f.intercept, f.slope], [f.intercept, f.slope]])
    if isinstance(f, Polynomial):
        coeffs = np.array(f.coefficients[::-1], dtype=float)  # increasing powers about x = 0
        return np.array([0.0]), np.stack([coeffs, coeffs])
    if isinstance(f, Multiplier):
        breaks, coeffs = piecewise_polynomial(f.function)
        return breaks, coeffs * f.scale
    if isinstance(f, Spline):
        x, y = np.asarray(f.x, float), np.asarray(f.y, float)
        n = len(x)
        if n == 1:
            return np.zeros(0), np.array([[y[0]]])
        if f.kind in ("simm", "natural_cubic"):
            b, c, d = fmm_cubic_coefficients(x, y)
            inner = np.stack([y[:-1], b[:-1], c[:-1], d[:-1]], axis=1)
            left = np.array([[y[0], b[0], 0.0, 0.0]])     # extrapolate with the end slopes
            right = np.array([[y[-1], b[-1], 0.0, 0.0]])
            return x, np.concatenate([left, inner, right])
        if f.kind == "piecewise_linear":
            slope = np.diff(y) / np.diff(x)
            inner = np.stack([y[:-1], slope], axis=1)
            return x, np.concatenate([[[y[0], slope[0]]], inner, [[y[-1], slope[-1]]]])
        if f.kind == "piecewise_constant":
            # OpenSim's PiecewiseConstantFunction holds y[k] on (x[k-1], x[k]]; the half-open
            # convention here differs only exactly at knots.
            vals = np.concatenate([[y[0]], y[1:], [y[-1]]])
            return x, vals[:, None]
    raise ModelError(f"cannot compile function {f!r}")


class FunctionBank(nn.Module):
    """F scalar functions, each of one coordinate (or of nothing: a constant), evaluated together.

    Args:
        functions: the F function specs.
        inputs: for each function the index of the coordinate it reads in ``q`` (``-1``: none,
            the function is evaluated at 0 — how OpenSim treats axes without coordinates).
    """

    def __init__(self, functions: Sequence[Function], inputs: Sequence[int]):
        super().__init__()
        if len(functions) != len(inputs):
            raise ValueError("one input index per function")
        tables = [piecewise_polynomial(f) for f in functions]
        F = len(tables)
        K = max([len(b) for b, _ in tables], default=0)
        D = max([c.shape[1] for _, c in tables], default=1)
        breaks = np.full((F, max(K, 1)), np.inf)
        coeffs = np.zeros((F, max(K, 1) + 1, D))
        base = np.zeros((F, max(K, 1) + 1))
        for i, (b, c) in enumerate(tables):
            breaks[i, :len(b)] = b
            coeffs[i, :len(c), :c.shape[1]] = c
            if len(b):
                base[i, 1:len(b) + 1] = b
                base[i, 0] = b[0]
        self.register_buffer("breaks", torch.tensor(breaks, dtype=torch.float64))
        self.register_buffer("coeffs", torch.tensor(coeffs, dtype=torch.float64))
        self.register_buffer("base", torch.tensor(base, dtype=torch.float64))
        self.register_buffer("inputs", torch.tensor(list(inputs), dtype=torch.long))
        # OpenSim evaluates x == last knot on the last inner segment (it matters for d²f only)
        last = [b[-1] if len(b) > 1 else np.nan for b, _ in tables]
        self.register_buffer("last_break", torch.tensor(last, dtype=torch.float64))
        self.register_buffer("_powers", torch.arange(D, dtype=torch.float64))
        self.n_functions = F

    def forward(self, q: torch.Tensor, order: int = 0) -> list[torch.Tensor]:
        """Values and derivatives of all functions at the coordinates ``q``.

        Args:
            q: ``(..., n_q)`` coordinates.
            order: highest derivative (0, 1 or 2) to return.
        Returns:
            ``[f, df/dx, d²f/dx²][:order + 1]``, each ``(..., F)``.
        """
        F = self.n_functions
        if F == 0:
            z = q.new_zeros(q.shape[:-1] + (0,))
            return [z] * (order + 1)
        zero = q.new_zeros(q.shape[:-1] + (1,))
        x = torch.cat([q, zero], dim=-1).index_select(-1, torch.where(self.inputs < 0, q.shape[-1], self.inputs))
        lead = x.shape[:-1]
        xf = x.reshape(-1, F).transpose(0, 1).contiguous()              # (F, N)
        seg = torch.searchsorted(self.breaks, xf.detach(), right=True)   # (F, N) in [0, K]
        seg = seg - (xf.detach() == self.last_break[:, None]).long()
        D = self.coeffs.shape[-1]
        c = torch.gather(self.coeffs, 1, seg[..., None].expand(F, seg.shape[1], D))   # (F, N, D)
        dx = xf - torch.gather(self.base, 1, seg)
        # Horner for value and derivatives
        out = []
        for k in range(order + 1):
            if k:
                c = c[..., 1:] * self._powers[1:D - k + 1]
            if c.shape[-1] == 0:
                out.append(torch.zeros_like(xf))
                continue
            acc = c[..., -1]
            for j in range(c.shape[-1] - 2, -1, -1):
                acc = acc * dx + c[..., j]
            out.append(acc)
        return [o.transpose(0, 1).reshape(*lead, F) for o in out]
