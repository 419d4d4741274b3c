"""PhysiologicalLoss: gradcheck (float64) on arm26 and gait2392, captured vs noisy motion, finite
differences against analytic derivatives, batching without per-sample loops, and bad input."""
from __future__ import annotations

import math
import shutil

import numpy as np

import pytest
import torch

import torchmsk
from torchmsk.errors import ConfigError, MotionError
from torchmsk.loss import PhysiologicalLoss, finite_differences

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"


def test_finite_differences_exact_for_quadratics():
    """Analytic: second-order stencils are exact for a quadratic, including the end frames."""
    t = torch.linspace(0, 1, 11, dtype=torch.float64)[:, None]
    q = 3 * t ** 2 - 2 * t + 1
    d1, d2 = finite_differences(q[None], 0.1)
    assert torch.allclose(d1[0], 6 * t - 2, atol=1e-12) and torch.allclose(d2[0], torch.full_like(t, 6.0), atol=1e-9)


def test_gradcheck_arm26(data_root):
    """arm26's triceps heads share a moment arm: the exact QP's minimiser is not unique and its
    value has kinks there; the Tikhonov-regularised QP makes the loss C¹ (see PhysiologicalLoss)."""
    arm = torchmsk.load_model(data_root / "opensim-models/Models/Arm26/arm26.osim")
    loss = PhysiologicalLoss(arm, regularization=1e-4)
    t = torch.linspace(0, 0.1, 5, dtype=torch.float64)
    q = torch.stack([0.6 + 0.4 * t, 1.0 + 2.0 * t], -1)[None].requires_grad_()
    assert torch.autograd.gradcheck(lambda x: loss(x, fps=40.0), (q,), atol=1e-6, rtol=1e-4)


def test_gradcheck_gait2392(gait):
    """A few frames of the walk with fixed contact labels; every loss part differentiated."""
    model, q = gait
    # a fixed ground (the treadmill's level and belt speed); "auto" estimates are labels, not inputs
    loss = PhysiologicalLoss(model, ground_height=0.0196, ground_velocity=(-1.15, 0.0, 0.0),
                             weights={"limits": 1.0, "skate": 1.0})
    x = q[30:34][None].clone()
    with torch.no_grad():
        _, parts = loss(x, fps=60, return_parts=True)
    contact = parts.contact
    x = x.requires_grad_()
    assert torch.autograd.gradcheck(lambda y: loss(y, fps=60, contact=contact), (x,),
                                    eps=1e-6, atol=1e-5, rtol=1e-3, nondet_tol=1e-7)


def test_captured_motion_scores_lower_than_noisy(gait):
    """On real walk windows the captured motion is far more feasible than itself plus noise."""
    model, q = gait
    windows = torch.stack([q[i:i + 60] for i in range(0, 120, 30)])
    loss = PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto")
    with torch.no_grad():
        clean = loss(windows, fps=60)
        noisy = loss(windows + 0.01 * torch.randn(windows.shape, generator=torch.Generator().manual_seed(0),
                                                  dtype=windows.dtype), fps=60)
    assert (noisy > 10 * clean).all()


def test_batched_equals_per_sample(gait):
    """No interaction between samples: the batch gives each sample's own loss."""
    model, q = gait
    loss = PhysiologicalLoss(model, ground_height=0.0196, ground_velocity=(-1.15, 0.0, 0.0))
    windows = torch.stack([q[0:20], q[40:60], q[80:100]])
    with torch.no_grad():
        together = loss(windows, fps=60)
        apart = torch.cat([loss(w[None], fps=60) for w in windows])
    assert torch.allclose(together, apart, rtol=1e-9)


def test_float32(gait):
    model, q = gait
    loss32 = PhysiologicalLoss(model.float(), ground_height=0.0196, ground_velocity=(-1.15, 0.0, 0.0))
    x = q[None, 10:30].float().requires_grad_()
    out = loss32(x, fps=60)
    out.sum().backward()
    assert out.dtype == torch.float32 and torch.isfinite(x.grad).all()
    model.double()


@pytest.mark.skipif(not any(shutil.which(c) for c in ("g++", "c++", "clang++")),
                    reason="torch.compile's inductor needs a C++ compiler on CPU")
def test_compiled_loss_matches_eager(gait):
    """compile=True (the hot functions through torch.compile): the eager loss's values and
    gradients, on polynomial paths (float64; the same computation, fused)."""
    model, q = gait
    paths = torchmsk.PolynomialPaths.fit(model, around=q, samples=600, max_degree=4)
    x = torch.stack([q[10:30], q[40:60]]).requires_grad_()
    out = {}
    for compile in (False, True):
        loss = PhysiologicalLoss(model, ground_height=0.0196, ground_velocity=(-1.15, 0.0, 0.0),
                                 paths=paths, compile=compile)
        value = loss(x, fps=60)
        grad, = torch.autograd.grad(value.sum(), x)
        out[compile] = value.detach(), grad
    assert torch.allclose(out[True][0], out[False][0], rtol=1e-9)
    assert torch.allclose(out[True][1], out[False][1], rtol=1e-7, atol=1e-9 * float(out[False][1].abs().max()))


def test_bad_input(gait):
    model, q = gait
    loss = PhysiologicalLoss(model)
    with pytest.raises(MotionError, match="23"):
        loss(q[None, :10, :20], fps=60)
    bad = q[None, :10].clone()
    bad[0, 3, 5] = math.nan
    with pytest.raises(MotionError, match="frame 3"):
        loss(bad, fps=60)
    with pytest.raises(ConfigError, match="fps"):
        loss(q[None, :10], fps=0)
    with pytest.raises(ConfigError, match="weights"):
        PhysiologicalLoss(model, weights={"tauext": 1.0})


def test_windows_resample_and_fps(data_root, gait):
    """From an OpenSim file to a training batch: resample onto a uniform grid (analytic: a
    quadratic is reproduced by the quintic spline), cut windows (views of the right frames)."""
    model, _ = gait
    mot = torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot")
    assert abs(mot.fps - 60.0) < 0.5
    t = np.linspace(0.0, 1.0, 101)
    quad = torchmsk.Motion(t, ["a"], (3 * t ** 2 - t)[:, None], in_degrees=False)
    r = torchmsk.resample_motion(quad, 60.0)
    assert abs(r.fps - 60.0) < 1e-9 and r.time[-1] <= 1.0 + 1e-12
    np.testing.assert_allclose(r.values[:, 0], 3 * r.time ** 2 - r.time, atol=1e-9)
    with pytest.raises(MotionError, match="uniform"):
        torchmsk.Motion(np.array([0.0, 0.1, 0.3]), ["a"], np.zeros((3, 1)), False).fps
    q = torchmsk.motion_coordinates(torchmsk.lowpass_motion(torchmsk.resample_motion(mot, 60.0), 6.0), model)
    batch = torchmsk.windows(q, 60, 30)
    assert batch.shape == ((q.shape[0] - 60) // 30 + 1, 60, model.n_q)
    assert torch.equal(batch[2], q[60:120])
    with pytest.raises(MotionError, match="fewer than one window"):
        torchmsk.windows(q[:10], 60)
