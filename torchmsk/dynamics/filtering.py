"""Low-pass filtering and smooth derivatives of captured coordinates, as OpenSim's tools do them.

OpenSim's ``InverseDynamicsTool::run()`` (and the AnalyzeTool that runs static optimisation)
prepares the coordinates of a ``.mot`` file in this order, in the file's own units:

1. ``Storage::pad(size / 2)`` — ``Signal::Pad``: every column, the time column included, is
   extended at each end by ``size // 2`` samples reflected about the end sample and negated
   (``2 x[0] - x[k]``), which keeps the end value and slope;
2. ``Storage::lowpassIIR(cutoff)`` — if the padded time column is not uniform
   (``mean step - smallest step > SimTK::Eps``, which any text file with rounded time stamps
   triggers), the padded data are resampled at the smallest step with interpolating quintic
   GCV splines (``Storage::resample``: grid ``t0, t0 + dt, ...`` accumulated step by step up to the
   last time); then ``Signal::LowpassIIR`` runs a 3rd-order Butterworth (bilinear transform with
   frequency pre-warping) forward and backward. Each pass copies the first three samples to the
   output and starts the recursion from them. The padding is *not* removed afterwards;
3. degrees become radians (a scaling, so it commutes with 1–2);
4. ``GCVSplineSet(5, storage)`` — Woltring's GCVSPL with error variance 0, i.e. the interpolating
   *natural* quintic spline through every sample (third and fourth derivatives zero at both
   ends); its value and first two derivatives are q, q̇, q̈ at the solver's times.

The natural quintic interpolant is the unique quintic spline through the samples with those end
conditions, so scipy's ``make_interp_spline(k=5)`` with them is the same spline (checked against
OpenSim to ~1e-12 of the range). All functions here are data preparation on float64
numpy/scipy; they accept numpy arrays or torch tensors and return the same kind (tensors keep the
input's dtype and device).
They are not differentiable: the motion they prepare is data, not a parameter.

Shapes: ``times`` is ``(T,)`` and strictly increasing; ``values`` is ``(T,)`` or
``(..., T, n)`` (time on the second-last axis, any leading batch dims).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from scipy.interpolate import BSpline, make_interp_spline
from scipy.signal import butter, lfilter, sosfiltfilt

from ..errors import ConfigError, MotionError
from ..io.motion import Motion

__all__ = [
    "resample_motion",
    "lowpass_motion",
    "lowpass_opensim",
    "opensim_lowpass_storage",
    "opensim_storage_grid",
    "spline_derivatives",
    "prepare_coordinates",
    "butterworth_filtfilt",
    "opensim_butterworth3",
]

SIMTK_EPS = float(np.finfo(np.float64).eps)  # SimTK::Eps, Storage::lowpassIIR's uniformity test
MAX_RESAMPLE_SIZE = 100000                   # Storage::MAX_RESAMPLE_SIZE
SPLINE_DEGREE = 5                            # GCVSplineSet(5, ...) in InverseDynamicsTool
_NATURAL_END_ORDERS = (3, 4)  # natural spline of half order m = 3: s^(m..2m-2) = 0 at the ends


# ---------------------------------------------------------------------------------------------
# array plumbing: numpy / torch in, the same kind out; values (T,) or (..., T, n)
# ---------------------------------------------------------------------------------------------
def _numpy64(x, what: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MotionError(f"{what}: expected a numeric array, got {type(x).__name__} ({exc})") from exc


def _like(result: np.ndarray, template):
    """`result` as the kind of array `template` is (torch: same dtype and device)."""
    if isinstance(template, torch.Tensor):
        dtype = template.dtype if template.is_floating_point() else torch.get_default_dtype()
        return torch.as_tensor(result, dtype=dtype, device=template.device)
    return result


def _columns(values: np.ndarray, n_times: int, what: str) -> tuple[np.ndarray, tuple]:
    """(T, m) view of `values` with the time axis first, and what is needed to restore it."""
    if values.ndim == 0:
        raise MotionError(f"{what}: expected shape (T,) or (..., T, n), got a scalar")
    time_axis = 0 if values.ndim == 1 else values.ndim - 2
    if values.shape[time_axis] != n_times:
        raise MotionError(f"{what}: has {values.shape[time_axis]} samples along its time axis "
                          f"(shape {tuple(values.shape)}), but times has {n_times}; values must be "
                          f"(T,) or (..., T, n) with T = len(times)")
    moved = np.moveaxis(values, time_axis, 0)
    return moved.reshape(n_times, -1), (time_axis, moved.shape[1:])


def _restore(cols: np.ndarray, layout: tuple) -> np.ndarray:
    time_axis, rest = layout
    return np.moveaxis(cols.reshape(cols.shape[0], *rest), 0, time_axis)


def _check_times(times: np.ndarray, what: str = "times", minimum: int = 2) -> None:
    if times.ndim != 1:
        raise MotionError(f"{what}: expected a 1-D array of sample times, got shape {times.shape}")
    if times.size < minimum:
        raise MotionError(f"{what}: {times.size} samples, at least {minimum} are needed")
    bad = np.flatnonzero(~np.isfinite(times))
    if bad.size:
        raise MotionError(f"{what}: sample {bad[0]} is {times[bad[0]]}; times must be finite")
    steps = np.diff(times)
    bad = np.flatnonzero(steps <= 0.0)
    if bad.size:
        i = bad[0] + 1
        raise MotionError(f"{what}: not strictly increasing at sample {i} (t={times[i]!r} after "
                          f"t={times[i - 1]!r}); sort the frames and drop duplicated time stamps")


def _check_finite(cols: np.ndarray, what: str) -> None:
    bad = np.argwhere(~np.isfinite(cols))
    if bad.size:
        frame, column = bad[0]
        raise MotionError(f"{what}: {cols[frame, column]} at frame {frame}, column {column} "
                          f"(flattened); fill or drop gaps (NaN/inf) before filtering")


def _check_cutoff(cutoff_hz, step: float, what: str) -> float:
    try:
        cutoff = float(cutoff_hz)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"low-pass cutoff: expected a frequency in Hz, got {cutoff_hz!r}") from exc
    if not np.isfinite(cutoff) or cutoff <= 0.0:
        raise ConfigError(f"low-pass cutoff: {cutoff_hz!r} Hz; expected a positive frequency "
                          f"(leave the filter off with None instead)")
    nyquist = 0.5 / step
    if cutoff >= nyquist:
        # OpenSim's Signal::LowpassIIR silently lowers it to 0.49 fs; we refuse instead.
        raise MotionError(f"{what}: low-pass cutoff {cutoff:g} Hz is not below the Nyquist "
                          f"frequency {nyquist:g} Hz of its sampling step {step:g} s; choose a "
                          f"cutoff below {nyquist:g} Hz")
    return cutoff


# ---------------------------------------------------------------------------------------------
# OpenSim's pieces
# ---------------------------------------------------------------------------------------------
def _pad_reflect_negate(cols: np.ndarray, pad: int) -> np.ndarray:
    """``Signal::Pad``: `pad` samples before and after, ``2 x[0] - x[pad..1]`` and
    ``2 x[-1] - x[-2..-1-pad]``. (T, m) -> (T + 2 pad, m)."""
    if pad == 0:
        return cols
    head = 2.0 * cols[:1] - cols[pad:0:-1]
    tail = 2.0 * cols[-1:] - cols[-2:-2 - pad:-1]
    return np.concatenate([head, cols, tail], axis=0)


def _natural_quintic(times: np.ndarray, cols: np.ndarray) -> BSpline:
    """GCVSPL with error variance 0 (``GCVSpline(5, ...)``): the interpolating natural quintic."""
    zeros = np.zeros(cols.shape[1:])
    ends = [(order, zeros) for order in _NATURAL_END_ORDERS]
    return make_interp_spline(times, cols, k=SPLINE_DEGREE, bc_type=(ends, ends), axis=0)


def _resample_grid(t_first: float, t_last: float, step: float) -> tuple[np.ndarray, float]:
    """``Storage::resample`` / ``GCVSplineSet::constructStorage``: t0, t0+dt, ... accumulated one
    step at a time (so rounding matches OpenSim's ``x += dt``) while <= the last time."""
    if (t_last - t_first) / step > MAX_RESAMPLE_SIZE:
        step = (t_last - t_first) / MAX_RESAMPLE_SIZE
    count = int((t_last - t_first) / step) + 3
    increments = np.full(count, step)
    increments[0] = t_first
    grid = np.add.accumulate(increments)  # sequential, unlike a pairwise sum
    return grid[grid <= t_last], step


def opensim_butterworth3(step: float, cutoff_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """``Signal::LowpassIIR``'s 3rd-order Butterworth: numerator b (4,), denominator a (4,).

    Bilinear transform of 1/((s+1)(s²+s+1)) with the cutoff pre-warped, ω_a = tan(π f_c T).
    Equal to ``scipy.signal.butter(3, f_c, fs=1/T)``.
    """
    wa = np.tan(np.pi * float(cutoff_hz) * float(step))
    wa2, wa3 = wa * wa, wa * wa * wa
    denom = (wa + 1.0) * (wa2 + wa + 1.0)
    b = np.array([1.0, 3.0, 3.0, 1.0]) * (wa3 / denom)
    a = np.array([1.0,
                  (3 * wa3 + 2 * wa2 - 2 * wa - 3) / denom,
                  (3 * wa3 - 2 * wa2 - 2 * wa + 3) / denom,
                  (wa - 1) * (wa2 - wa + 1) / denom])
    return b, a


def _iir_pass(cols: np.ndarray, b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """One causal pass as Signal::LowpassIIR runs it: y[:3] = x[:3], then the difference
    equation y[i] = Σ b_k x[i-k] - Σ_{k>=1} a_k y[i-k] from i = 3. (T, m) -> (T, m).

    scipy's ``lfilter`` runs the recursion, started from the state that those first three
    inputs and outputs leave in its transposed direct form II (what ``lfiltic`` computes).
    """
    past = cols[2::-1]  # x[2], x[1], x[0]: most recent first; y equals x there
    order = b.size - 1
    state = np.stack([((b[m + 1:, None] - a[m + 1:, None]) * past[:order - m]).sum(axis=0)
                      for m in range(order)])
    y = np.empty_like(cols)
    y[:3] = cols[:3]
    y[3:], _ = lfilter(b, a, cols[3:], axis=0, zi=state)
    return y


def _lowpass_iir(cols: np.ndarray, step: float, cutoff_hz: float) -> np.ndarray:
    """``Signal::LowpassIIR``: the 3rd-order pass forward, then on the reversed result."""
    b, a = opensim_butterworth3(step, cutoff_hz)
    forward = _iir_pass(cols, b, a)
    return _iir_pass(forward[::-1], b, a)[::-1].copy()


def _padded_grid(times: np.ndarray, what: str):
    """The time part of Storage::pad(T/2) + resampling: (padded times (T + 2 pad,), grid (G,),
    step, resampled, pad)."""
    if times.shape[0] < 4:
        raise MotionError(f"{what}: {times.shape[0]} frames; OpenSim's low-pass needs at least 4")
    pad = times.shape[0] // 2
    t_pad = _pad_reflect_negate(times[:, None], pad)[:, 0]
    step = float(np.min(np.diff(t_pad)))
    if step < SIMTK_EPS:
        raise MotionError(f"{what}: smallest time step {step!r} s; OpenSim cannot resample it")
    mean_step = (t_pad[-1] - t_pad[0]) / (t_pad.size - 1)
    resampled = bool(mean_step - step > SIMTK_EPS)
    grid = t_pad
    if resampled:
        grid, step = _resample_grid(float(t_pad[0]), float(t_pad[-1]), step)
    return t_pad, grid, step, resampled, pad


def _opensim_filter(times: np.ndarray, cols: np.ndarray, cutoff_hz, what: str):
    """Storage::pad(T/2) + Storage::lowpassIIR on (T,) times and (T, m) columns.

    Returns (grid (G,), filtered (G, m), resampled: bool, pad: int).
    """
    t_pad, grid, step, resampled, pad = _padded_grid(times, what)
    v_pad = _pad_reflect_negate(cols, pad)
    if resampled:
        v_pad = _natural_quintic(t_pad, v_pad)(grid)
    cutoff = _check_cutoff(cutoff_hz, step, what)
    return grid, _lowpass_iir(v_pad, step, cutoff), resampled, pad


def opensim_storage_grid(times, cutoff_hz: float) -> np.ndarray:
    """The time column (G,) of :func:`opensim_lowpass_storage` without filtering any values."""
    t = _numpy64(times, "times")
    _check_times(t)
    _, grid, step, _, _ = _padded_grid(t, "times")
    _check_cutoff(cutoff_hz, step, "times")
    return grid


# ---------------------------------------------------------------------------------------------
# public functions
# ---------------------------------------------------------------------------------------------
def opensim_lowpass_storage(times, values, cutoff_hz: float):
    """The coordinate storage exactly as OpenSim's InverseDynamicsTool holds it after filtering.

    ``Storage::pad(T // 2)`` then ``Storage::lowpassIIR(cutoff_hz)`` (see the module docstring):
    padded by T//2 reflected-negated samples at each end, resampled at the smallest step when the
    padded time column is not uniform, filtered forward and backward by the 3rd-order Butterworth.

    Args:
        times: (T,) strictly increasing sample times, s.
        values: (T,) or (..., T, n) samples (any units; OpenSim filters the file's units).
        cutoff_hz: cutoff frequency, Hz; must be below the Nyquist frequency of the (resampled)
            step — OpenSim would silently lower it to 0.49·fs, this raises MotionError.

    Returns:
        (grid, filtered): grid (G,) — OpenSim's time column, padding included (G = T + 2·(T//2)
        without resampling); filtered (G,) or (..., G, n). These are what ``GCVSplineSet(5)``
        is built on; :func:`spline_derivatives` on them gives ID's q, q̇, q̈. ID solves at the
        grid times from the last one <= its start time to the last one <= its end time, which is
        why its output time stamps are offset from the file's by up to a step's rounding (e.g.
        0.4999993 s for 0.5 s in the gait2392 walk).
    """
    t = _numpy64(times, "times")
    _check_times(t)
    v = _numpy64(values, "values")
    cols, layout = _columns(v, t.size, "values")
    _check_finite(cols, "values")
    grid, filtered, _, _ = _opensim_filter(t, cols, cutoff_hz, "values")
    return _like(grid, times), _like(_restore(filtered, layout), values)


def lowpass_opensim(times, values, cutoff_hz: float):
    """Coordinates low-pass filtered as OpenSim's InverseDynamicsTool does, at the input times.

    The filter is :func:`opensim_lowpass_storage` (pad T//2 reflected-negated, resample if the
    time stamps are not exactly uniform, 3rd-order Butterworth forward and backward, i.e. a
    zero-lag 6th-order magnitude response |H|² = 1/(1 + (tan(πfT)/tan(πf_cT))⁶), half power
    at f_c). When OpenSim did not resample, the result is its filtered samples with the padding
    cut off; when it did, it is OpenSim's spline of the filtered storage (what ID evaluates) at
    the input times.

    Args:
        times: (T,) strictly increasing sample times, s.
        values: (T,) or (..., T, n) samples.
        cutoff_hz: cutoff frequency, Hz, below the Nyquist frequency.

    Returns:
        (T,) or (..., T, n) filtered values, same kind (numpy / torch) as `values`.
    """
    t = _numpy64(times, "times")
    _check_times(t)
    v = _numpy64(values, "values")
    cols, layout = _columns(v, t.size, "values")
    _check_finite(cols, "values")
    grid, filtered, resampled, pad = _opensim_filter(t, cols, cutoff_hz, "values")
    if resampled:
        at_times = _natural_quintic(grid, filtered)(t)
    else:
        at_times = filtered[pad:pad + t.size]
    return _like(_restore(at_times, layout), values)


def spline_derivatives(times, values, orders: Sequence[int] = (0, 1, 2), at=None) -> tuple:
    """Value and derivatives of OpenSim's ``GCVSplineSet(5, storage)`` of the samples.

    The interpolating natural quintic spline through (times, values) — GCVSPL with error
    variance 0, as InverseDynamicsTool and static optimisation build it: 3rd and 4th derivatives
    zero at both ends.

    Args:
        times: (T,) strictly increasing knot times, s; T >= 6 (a quintic needs 6 points).
        values: (T,) or (..., T, n) samples.
        orders: derivative orders to return, each in 0..5 (0 = the spline's value).
        at: (S,) times to evaluate at, within [times[0], times[-1]]; default: `times`.

    Returns:
        tuple with one array per order, each (S,) or (..., S, n), in the units of `values` per
        second^order; same kind (numpy / torch) as `values`.
    """
    t = _numpy64(times, "times")
    _check_times(t, minimum=SPLINE_DEGREE + 1)
    v = _numpy64(values, "values")
    cols, layout = _columns(v, t.size, "values")
    _check_finite(cols, "values")
    where = t if at is None else _numpy64(at, "at").reshape(-1)
    if at is not None:
        _check_within(where, t)
    orders = tuple(orders)
    for order in orders:
        if int(order) != order or not 0 <= order <= SPLINE_DEGREE:
            raise ConfigError(f"spline_derivatives: derivative order {order!r}; expected an "
                              f"integer in 0..{SPLINE_DEGREE} (the spline is quintic)")
    spline = _natural_quintic(t, cols)
    return tuple(_like(_restore(spline(where, nu=int(order)), layout), values) for order in orders)


def _check_within(where: np.ndarray, knots: np.ndarray) -> None:
    if not np.all(np.isfinite(where)):
        raise MotionError("at: evaluation times must be finite")
    slack = 8 * SIMTK_EPS * max(abs(knots[0]), abs(knots[-1]), knots[-1] - knots[0])
    outside = np.flatnonzero((where < knots[0] - slack) | (where > knots[-1] + slack))
    if outside.size:
        i = outside[0]
        raise MotionError(f"at: time {where[i]!r} (index {i}) is outside the samples' range "
                          f"[{knots[0]!r}, {knots[-1]!r}]; the spline is not extrapolated")


def prepare_coordinates(times, q, lowpass_hz: float | None = None, at=None) -> tuple:
    """q, q̇, q̈ of captured coordinates, prepared exactly as OpenSim's InverseDynamicsTool does.

    With `lowpass_hz`: :func:`opensim_lowpass_storage` (pad, resample if needed, 3rd-order
    Butterworth forward-backward), then the natural quintic spline of the filtered, padded
    storage. Without (None, ID's default of no filtering): the natural quintic spline of the
    samples themselves. The spline's value, first and second derivative are returned.

    Units follow `q`: ID converts degrees to radians after filtering, which commutes with every
    step here, so converting before or after gives the same numbers.

    Args:
        times: (T,) strictly increasing sample times, s.
        q: (T,) or (..., T, n) generalized coordinates.
        lowpass_hz: cutoff frequency in Hz, or None for no filtering.
        at: (S,) times to evaluate at, within [times[0], times[-1]]; default: `times`.

    Returns:
        (q, qd, qdd), each (S,) or (..., S, n), same kind (numpy / torch) as `q`.
    """
    t = _numpy64(times, "times")
    _check_times(t, minimum=SPLINE_DEGREE + 1)
    v = _numpy64(q, "q")
    cols, layout = _columns(v, t.size, "q")
    _check_finite(cols, "q")
    where = t if at is None else _numpy64(at, "at").reshape(-1)
    knots, samples = t, cols
    if lowpass_hz is not None:
        knots, samples, _, _ = _opensim_filter(t, cols, lowpass_hz, "q")
    # ID's grid times may precede the data by a rounding of one step; allow one step either side
    step = float(np.min(np.diff(t)))
    _check_within(where, np.array([t[0] - step, t[-1] + step]))
    spline = _natural_quintic(knots, samples)
    return tuple(_like(_restore(spline(where, nu=order), layout), q) for order in (0, 1, 2))


def butterworth_filtfilt(times, values, cutoff_hz: float, order: int = 3, padlen: int | None = None,
                         rtol: float = 1e-6):
    """Zero-lag Butterworth low-pass for general use: ``scipy.signal.butter`` + ``sosfiltfilt``.

    A `order`-th order digital Butterworth run forward and backward (magnitude response
    1/(1 + (tan(πfT)/tan(πf_cT))^(2·order)), half power at f_c, no phase lag). Padding: `padlen`
    samples at each end reflected about the end sample and negated (scipy's ``padtype='odd'``,
    the same extension as OpenSim's ``Signal::Pad``), default T//2 like OpenSim (capped at T-1).

    It differs from :func:`lowpass_opensim` only in how each pass starts: scipy starts from the
    filter's steady state for the first padded sample (``sosfilt_zi``), OpenSim copies the first
    three samples and starts its recursion from them. With T//2 padding the start-up transients
    decay inside the padding, so the two agree closely on the samples themselves (order 3).
    Unlike OpenSim's, this does not resample: the times must be uniform to within `rtol` of the
    mean step.

    Args:
        times: (T,) uniformly spaced, strictly increasing sample times, s.
        values: (T,) or (..., T, n) samples.
        cutoff_hz: cutoff frequency, Hz, below the Nyquist frequency.
        order: order of the Butterworth of each pass (the zero-lag response has twice the order).
        padlen: samples of padding at each end; default T//2.
        rtol: allowed spread of the time steps, relative to the mean step.

    Returns:
        (T,) or (..., T, n) filtered values, same kind (numpy / torch) as `values`.
    """
    t = _numpy64(times, "times")
    _check_times(t, minimum=4)
    v = _numpy64(values, "values")
    cols, layout = _columns(v, t.size, "values")
    _check_finite(cols, "values")
    steps = np.diff(t)
    step = float(steps.mean())
    spread = float(np.max(np.abs(steps - step)))
    if spread > rtol * step:
        raise MotionError(f"times: not uniformly sampled (steps {steps.min():.9g}..{steps.max():.9g}"
                          f" s, spread {spread / step:.2g} of the mean step > rtol {rtol:g}); "
                          f"resample the motion first, or use lowpass_opensim, which resamples "
                          f"as OpenSim does")
    cutoff = _check_cutoff(cutoff_hz, step, "values")
    if int(order) != order or order < 1:
        raise ConfigError(f"butterworth_filtfilt: order {order!r}; expected a positive integer")
    pad = t.size // 2 if padlen is None else int(padlen)
    if not 0 <= pad < t.size:
        raise ConfigError(f"butterworth_filtfilt: padlen {padlen!r}; expected 0 <= padlen < "
                          f"{t.size} (the number of samples)")
    sos = butter(int(order), cutoff, btype="low", fs=1.0 / step, output="sos")
    filtered = sosfiltfilt(sos, cols, axis=0, padtype="odd" if pad else None, padlen=pad)
    return _like(_restore(filtered, layout), values)


# ---------------------------------------------------------------------------------------------
# a Motion record (io/) in, a Motion record out
# ---------------------------------------------------------------------------------------------
def resample_motion(motion: Motion, fps: float) -> Motion:
    """``motion`` on a uniform grid from its first frame at ``fps``, evaluated on OpenSim's GCV
    quintic spline of the samples (what InverseDynamicsTool interpolates): :func:`spline_derivatives`.

    Values ``(T, n)`` become ``(T', n)`` with ``T' = floor((t_last - t_first) * fps) + 1``, in the
    file's units (as read).
    """
    if not fps > 0:
        raise MotionError(f"fps must be positive, got {fps}")
    n = int(np.floor((motion.time[-1] - motion.time[0]) * fps + 1e-9)) + 1
    grid = motion.time[0] + np.arange(n) / fps
    (values,) = spline_derivatives(motion.time, motion.values.astype(float), orders=(0,), at=grid)
    return Motion(grid, motion.labels, values, motion.in_degrees, motion.name, motion.file)


def lowpass_motion(motion: Motion, cutoff_hz: float) -> Motion:
    """``motion`` low-pass filtered as OpenSim's tools do (zero-lag Butterworth,
    :func:`lowpass_opensim`), at its own times; values ``(T, n)`` in the file's units."""
    return Motion(motion.time, motion.labels,
                  lowpass_opensim(motion.time, motion.values.astype(float), cutoff_hz),
                  motion.in_degrees, motion.name, motion.file)
