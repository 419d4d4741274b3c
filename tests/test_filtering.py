"""Coordinate filtering and spline derivatives (torchmsk/dynamics/filtering.py).

Independent sources: OpenSim 4.6 itself (Storage::pad, Storage::lowpassIIR, GCVSplineSet(5),
recorded by scripts/make_filter_reference.py in tests/data/filter_reference.json), scipy's
Butterworth design, and analytic cases (Butterworth gain of a sinusoid, polynomials the natural
quintic spline reproduces, derivatives of a smooth function).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.signal import butter

from torchmsk.dynamics.filtering import (
    butterworth_filtfilt,
    lowpass_opensim,
    opensim_butterworth3,
    opensim_lowpass_storage,
    opensim_storage_grid,
    prepare_coordinates,
    spline_derivatives,
)
from torchmsk.errors import ConfigError, MotionError

REFERENCE_FILE = Path(__file__).parent / "data" / "filter_reference.json"
VALUE_TOL = 1e-8       # filtered values: max |error| / range of the OpenSim column
DERIVATIVE_TOL = 1e-6  # derivatives: max |error| / range of the OpenSim column


@pytest.fixture(scope="module")
def reference() -> dict:
    return json.loads(REFERENCE_FILE.read_text(encoding="utf-8"))


def _read_mot(path: Path) -> tuple[list[str], np.ndarray]:
    """Column labels and the (T, 1 + n) numbers of an OpenSim .mot/.sto file."""
    text = path.read_text(encoding="utf-8")
    body = text.split("endheader", 1)[1].strip().splitlines()
    return body[0].split(), np.array([[float(v) for v in line.split()] for line in body[1:]])


@pytest.fixture(scope="module")
def walk(data_root, reference):
    """The gait2392 subject01 walk IK: sample times (T,) and the reference columns (T, n)."""
    labels, table = _read_mot(data_root / reference["gait2392_walk1"]["source"])
    return labels, table[:, 0], table


def _columns(table: dict, names) -> np.ndarray:
    return np.array([table[name] for name in names]).T


def _relative_error(actual, expected) -> np.ndarray:
    """Per column: max |actual - expected| over frames, relative to the expected column's range."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    return np.abs(actual - expected).max(axis=0) / np.ptp(expected, axis=0)


# ------------------------------------------------------------------------------------------
# OpenSim 4.6 itself
# ------------------------------------------------------------------------------------------
@pytest.mark.data
def test_filtered_storage_matches_opensim_gait(walk, reference):
    """OpenSim: the walk IK after Storage::pad(105) + lowpassIIR(6 Hz), resampled grid and values."""
    ref = reference["gait2392_walk1"]
    labels, times, table = walk
    q = table[:, [labels.index(name) for name in ref["columns"]]]
    grid, filtered = opensim_lowpass_storage(times, q, ref["cutoff_hz"])
    ref_grid = np.array(ref["time"])
    # The file's 8-decimal time stamps are not uniform, so OpenSim resampled at the smallest step,
    # starting from the padded first time: its grid is not the padded sample times.
    assert grid.shape == ref_grid.shape == (times.size + 2 * ref["pad"],)
    assert abs(grid[ref["pad"]] - times[0]) > 1e-7
    np.testing.assert_allclose(grid, ref_grid, rtol=0, atol=1e-12)
    np.testing.assert_allclose(opensim_storage_grid(times, ref["cutoff_hz"]), ref_grid, rtol=0, atol=1e-12)
    assert _relative_error(filtered, _columns(ref["values"], ref["columns"])).max() < VALUE_TOL


@pytest.mark.data
def test_prepare_coordinates_matches_opensim_gait(walk, reference):
    """OpenSim: GCVSplineSet(5) of the filtered walk storage, value/1st/2nd derivative at the frames."""
    ref = reference["gait2392_walk1"]
    labels, times, table = walk
    q = table[:, [labels.index(name) for name in ref["columns"]]]
    spline = ref["spline_at_sample_times"]
    np.testing.assert_array_equal(times, spline["time"])
    out = prepare_coordinates(times, q, lowpass_hz=ref["cutoff_hz"])
    for key, actual, tol in zip(("q", "qd", "qdd"), out, (VALUE_TOL, DERIVATIVE_TOL, DERIVATIVE_TOL)):
        error = _relative_error(actual, _columns(spline[key], ref["columns"]))
        assert error.max() < tol, (key, dict(zip(ref["columns"], error)))
    filtered = lowpass_opensim(times, q, ref["cutoff_hz"])
    assert _relative_error(filtered, _columns(spline["q"], ref["columns"])).max() < VALUE_TOL


@pytest.mark.data
def test_unfiltered_spline_matches_opensim_gait(walk, reference):
    """OpenSim: GCVSplineSet(5) of the raw walk storage (ID with its filter off) at the frames."""
    ref = reference["gait2392_walk1_unfiltered"]
    labels, times, table = walk
    q = table[:, [labels.index(name) for name in ref["columns"]]]
    out = spline_derivatives(times, q, orders=(0, 1, 2))
    for key, actual, tol in zip(("q", "qd", "qdd"), out, (VALUE_TOL, DERIVATIVE_TOL, DERIVATIVE_TOL)):
        assert _relative_error(actual, _columns(ref[key], ref["columns"])).max() < tol, key
    same = prepare_coordinates(times, q, lowpass_hz=None)
    for a, b in zip(out, same):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("case", [0, 1], ids=["6Hz", "10Hz"])
def test_uniform_synthetic_matches_opensim(reference, case):
    """OpenSim: pad + lowpassIIR on an exactly uniform grid (no resampling) and its GCVSplineSet(5)."""
    syn = reference["uniform_synthetic"]
    ref = syn["filtered"][case]
    names = list(syn["values"])
    times, values = np.array(syn["time"]), _columns(syn["values"], names)
    expected = _columns(ref["values"], names)
    grid, filtered = opensim_lowpass_storage(times, values, ref["cutoff_hz"])
    np.testing.assert_array_equal(grid, ref["time"])  # uniform: the padded times themselves
    assert _relative_error(filtered, expected).max() < VALUE_TOL
    pad = ref["pad"]
    at_samples = lowpass_opensim(times, values, ref["cutoff_hz"])
    assert _relative_error(at_samples, expected[pad:pad + times.size]).max() < VALUE_TOL
    out = prepare_coordinates(times, values, ref["cutoff_hz"])
    for key, actual, tol in zip(("q", "qd", "qdd"), out, (VALUE_TOL, DERIVATIVE_TOL, DERIVATIVE_TOL)):
        assert _relative_error(actual, _columns(ref["spline_at_sample_times"][key], names)).max() < tol


# ------------------------------------------------------------------------------------------
# scipy and analytic cases
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fs, fc", [(60.0, 6.0), (100.0, 6.0), (200.0, 15.0), (1000.0, 400.0)])
def test_butterworth3_coefficients_match_scipy(fs, fc):
    """scipy.signal.butter(3, fc, fs): Signal::LowpassIIR's coefficients are the same filter."""
    b, a = opensim_butterworth3(1.0 / fs, fc)
    b_ref, a_ref = butter(3, fc, btype="low", fs=fs)
    np.testing.assert_allclose(b, b_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(a, a_ref, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("freq", [1.0, 3.0, 6.0])
def test_sinusoid_gain_of_zero_lag_butterworth(freq):
    """Analytic: forward+backward Butterworth of order N scales a sinusoid by 1/(1 + r^(2N)),
    r = tan(π f T) / tan(π f_c T), with no phase shift (f = f_c: half power)."""
    fs, fc = 128.0, 6.0  # 1/128 s is a binary fraction: exactly uniform steps
    times = np.arange(1024) / fs
    signal = np.sin(2 * np.pi * freq * times + 0.3)
    ratio = np.tan(np.pi * freq / fs) / np.tan(np.pi * fc / fs)
    middle = slice(256, 768)
    opensim = lowpass_opensim(times, signal, fc)
    np.testing.assert_allclose(opensim[middle], signal[middle] / (1 + ratio ** 6), atol=1e-6)
    scipy_2 = butterworth_filtfilt(times, signal, fc, order=2)
    np.testing.assert_allclose(scipy_2[middle], signal[middle] / (1 + ratio ** 4), atol=1e-6)


def test_filtfilt_close_to_opensim_with_same_padding(reference):
    """OpenSim (uniform synthetic, 6 Hz): scipy's zero-lag 3rd-order Butterworth with T//2 odd
    padding differs from Signal::LowpassIIR only in its start-up, which decays in the padding."""
    syn = reference["uniform_synthetic"]
    ref = syn["filtered"][0]
    names = list(syn["values"])
    times, values = np.array(syn["time"]), _columns(syn["values"], names)
    pad = ref["pad"]
    expected = _columns(ref["values"], names)[pad:pad + times.size]
    assert _relative_error(butterworth_filtfilt(times, values, 6.0), expected).max() < 1e-6


def test_quadratic_reproduced_exactly_by_natural_quintic():
    """Analytic: a natural quintic spline (s''' = s'''' = 0 at the ends) reproduces polynomials of
    degree <= 2 exactly, on any knots; a quintic polynomial is not reproduced near the ends."""
    rng = np.random.default_rng(7)
    times = np.sort(rng.uniform(0.0, 2.0, 40))
    c = np.array([[0.4, -1.0], [2.0, 0.5], [-3.0, 1.5]])  # (degree + 1, 2 columns)
    q = c[0] + c[1] * times[:, None] + c[2] * times[:, None] ** 2
    qd = c[1] + 2 * c[2] * times[:, None]
    qdd = np.broadcast_to(2 * c[2], q.shape)
    at = np.linspace(times[0], times[-1], 57)
    s, sd, sdd = spline_derivatives(times, q, at=None)
    np.testing.assert_allclose(s, q, atol=1e-10)
    np.testing.assert_allclose(sd, qd, atol=1e-8)
    np.testing.assert_allclose(sdd, qdd, atol=1e-6)
    (mid,) = spline_derivatives(times, q, orders=(1,), at=at)
    np.testing.assert_allclose(mid, c[1] + 2 * c[2] * at[:, None], atol=1e-8)
    quintic = times ** 5
    (d1,) = spline_derivatives(times, quintic, orders=(1,))
    assert np.abs(d1 - 5 * times ** 4).max() > 1e-3  # the natural end conditions bend it


def test_spline_derivatives_of_smooth_signal_converge():
    """Analytic: d/dt and d²/dt² of sin(2πft) sampled at 100 Hz, away from the natural ends."""
    times = np.arange(301) / 100.0
    f = 1.5
    q = np.sin(2 * np.pi * f * times)
    s, sd, sdd = spline_derivatives(times, q)
    w = 2 * np.pi * f
    inner = slice(50, 251)
    np.testing.assert_allclose(s, q, atol=1e-12)  # interpolating: through every sample
    np.testing.assert_allclose(sd[inner], w * np.cos(w * times[inner]), atol=1e-7 * w)
    np.testing.assert_allclose(sdd[inner], -w * w * q[inner], atol=1e-6 * w * w)


# ------------------------------------------------------------------------------------------
# array kinds and shapes
# ------------------------------------------------------------------------------------------
def test_torch_in_torch_out_and_batch_dims():
    """numpy results (the same code on float64) for torch input and for leading batch dims."""
    times = np.arange(80) / 64.0
    values = np.stack([np.sin(times * k) for k in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)], -1)
    batch = values.reshape(80, 2, 3).transpose(1, 0, 2)  # (2, T, 3)
    expected = prepare_coordinates(times, values, 6.0)
    batched = prepare_coordinates(times, batch, 6.0)
    for flat, b in zip(expected, batched):
        assert b.shape == (2, 80, 3)
        np.testing.assert_array_equal(b.transpose(1, 0, 2).reshape(80, 6), flat)
    tensors = prepare_coordinates(torch.tensor(times), torch.tensor(values, dtype=torch.float32), 6.0)
    for flat, t in zip(expected, tensors):
        assert isinstance(t, torch.Tensor) and t.dtype == torch.float32 and t.shape == (80, 6)
        np.testing.assert_allclose(t.numpy(), flat, rtol=1e-5, atol=1e-5 * np.abs(flat).max())
    one = lowpass_opensim(times, values[:, 0], 6.0)
    assert one.shape == (80,)
    np.testing.assert_array_equal(one, lowpass_opensim(times, values, 6.0)[:, 0])


# ------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------
def _signal(n=40, step=1.0 / 64.0):
    times = np.arange(n) * step
    return times, np.stack([np.sin(3 * times), np.cos(2 * times)], -1)


@pytest.mark.parametrize("fn", [lowpass_opensim, opensim_lowpass_storage, butterworth_filtfilt,
                                lambda t, v, fc: prepare_coordinates(t, v, fc),
                                lambda t, v, fc: spline_derivatives(t, v)])
def test_bad_times_and_values_raise_motion_error(fn):
    """Non-monotonic and repeated times, NaN samples, mismatched lengths: MotionError."""
    times, values = _signal()
    swapped = times.copy()
    swapped[[10, 11]] = swapped[[11, 10]]
    with pytest.raises(MotionError, match="strictly increasing at sample 11"):
        fn(swapped, values, 6.0)
    repeated = times.copy()
    repeated[5] = repeated[4]
    with pytest.raises(MotionError, match="strictly increasing"):
        fn(repeated, values, 6.0)
    holed = values.copy()
    holed[7, 1] = np.nan
    with pytest.raises(MotionError, match="frame 7, column 1"):
        fn(times, holed, 6.0)
    with pytest.raises(MotionError, match="samples along its time axis"):
        fn(times, values[:-1], 6.0)


@pytest.mark.parametrize("fn", [lowpass_opensim, opensim_lowpass_storage, butterworth_filtfilt,
                                lambda t, v, fc: prepare_coordinates(t, v, fc)])
def test_cutoff_at_or_above_nyquist_raises(fn):
    """fs = 64 Hz: a 32 Hz (Nyquist) or 40 Hz cutoff is refused (OpenSim would lower it silently)."""
    times, values = _signal()
    for cutoff in (32.0, 40.0):
        with pytest.raises(MotionError, match="Nyquist"):
            fn(times, values, cutoff)
    for cutoff in (0.0, -6.0, float("nan")):
        with pytest.raises(ConfigError, match="cutoff"):
            fn(times, values, cutoff)
    fn(times, values, 31.0)  # just below Nyquist is accepted


def test_other_misuse_raises():
    """Evaluation outside the samples, impossible derivative orders, non-uniform filtfilt input."""
    times, values = _signal()
    with pytest.raises(MotionError, match="outside the samples' range"):
        spline_derivatives(times, values, at=[times[-1] + 0.01])
    with pytest.raises(MotionError, match="outside the samples' range"):
        prepare_coordinates(times, values, 6.0, at=[times[0] - 0.05])
    with pytest.raises(ConfigError, match="derivative order"):
        spline_derivatives(times, values, orders=(6,))
    jittered = times + np.where(np.arange(times.size) % 2, 1e-4, 0.0)
    with pytest.raises(MotionError, match="not uniformly sampled"):
        butterworth_filtfilt(jittered, values, 6.0)
    lowpass_opensim(jittered, values, 6.0)  # OpenSim's filter resamples instead
    with pytest.raises(MotionError, match="at least 6"):
        spline_derivatives(times[:5], values[:5])
