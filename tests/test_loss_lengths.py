"""Padded batches of motions of different lengths (``lengths=``): the finite differences against
the closed form and the unpadded stencils; PhysiologicalLoss, from_joints and from_humanml3d per
sample and per part against each motion scored alone; the padding, whatever it holds, counts
nowhere (zero parts, zero gradient); bad lengths refused."""
from __future__ import annotations

import pytest
import torch

from torchmsk.adapters.humanml3d import joints_to_features
from torchmsk.adapters.joints import model_joints
from torchmsk.errors import MotionError
from torchmsk.loss import PhysiologicalLoss, finite_differences

PARTS = ("tau_ext", "balance", "pull", "limits", "skate", "penetration", "effort", "zmp_distance")


def _padded(motions, T, fill):
    """(B, T, ...) with each motion in its first frames and ``fill`` after."""
    out = torch.full((len(motions), T) + tuple(motions[0].shape[1:]), fill, dtype=motions[0].dtype)
    for b, m in enumerate(motions):
        out[b, :len(m)] = m
    return out


def test_finite_differences_with_lengths():
    """Closed form: the stencils are exact for quadratics at every sample's own ends (3, 4, 7 and
    11 frames in one padded batch, NaN padding); each sample equals the unpadded stencils on its
    frames alone; the padding gets zero."""
    dt = 0.1
    lengths = [3, 4, 7, 11]
    motions = []
    for k, L in enumerate(lengths):
        t = torch.arange(L, dtype=torch.float64)[:, None] * dt
        motions.append(torch.cat([3 * t ** 2 - 2 * t + 1, (k - 1.5) * t ** 2 + t], -1))
    q = _padded(motions, 11, float("nan"))
    d1, d2 = finite_differences(q.nan_to_num(123.0), dt, torch.tensor(lengths))
    for b, (m, L) in enumerate(zip(motions, lengths)):
        t = torch.arange(L, dtype=torch.float64)[:, None] * dt
        assert torch.allclose(d1[b, :L], torch.cat([6 * t - 2, 2 * (b - 1.5) * t + 1], -1), atol=1e-10)
        assert torch.allclose(d2[b, :L], torch.tensor([6.0, 2 * (b - 1.5)], dtype=torch.float64).expand(L, 2),
                              atol=1e-8)
        a1, a2 = finite_differences(m[None], dt)
        assert torch.equal(d1[b, :L], a1[0]) and torch.allclose(d2[b, :L], a2[0], rtol=0, atol=1e-12)
        assert (d1[b, L:] == 0).all() and (d2[b, L:] == 0).all()


def _check_against_alone(batch, alone, lengths):
    """Per-sample loss and every per-frame part of the padded batch against each motion alone."""
    (value, parts), T = batch, batch[1].tau_ext.shape[1]
    for b, (v, p) in enumerate(alone):
        L = lengths[b]
        assert torch.allclose(value[b], v[0], rtol=1e-9, atol=1e-12), (b, value[b], v)
        for k in PARTS:
            got, want = getattr(parts, k)[b], getattr(p, k)[0]
            assert torch.allclose(got[:L], want, rtol=1e-8, atol=1e-12), (b, k, (got[:L] - want).abs().max())
            assert (got[L:] == 0).all(), (b, k)
        assert torch.equal(parts.contact[b, :L], p.contact[0]) and not parts.contact[b, L:].any()
        assert torch.equal(parts.support[b, :L], p.support[0]) and not parts.support[b, L:].any()
    assert parts.tau_ext.shape[1] == T


def test_loss_lengths_equal_each_motion_alone(gait):
    """Three windows of the walk (4, 11 and 20 frames at 60 fps, ground level and belt estimated
    per sample) padded to 20 frames with an implausible pose: each sample's loss, parts, contact
    and gradient equal the window's alone; the padding gets no gradient."""
    model, q = gait
    loss = PhysiologicalLoss(model, ground_height="auto", ground_velocity="auto")
    motions = [q[40:44], q[10:21], q[70:90]]
    lengths = [len(m) for m in motions]
    x = _padded(motions, 20, 7.0).requires_grad_()        # 7 rad: the guard would refuse it unpadded
    value, parts = loss(x, 60, return_parts=True, lengths=torch.tensor(lengths))
    value.sum().backward()
    alone = []
    for b, m in enumerate(motions):
        y = m[None].clone().requires_grad_()
        v, p = loss(y, 60, return_parts=True)
        v.sum().backward()
        alone.append((v.detach(), p))
        assert torch.allclose(x.grad[b, :len(m)], y.grad[0], rtol=1e-7, atol=1e-10)
        assert (x.grad[b, len(m):] == 0).all()
    _check_against_alone((value.detach(), parts), alone, lengths)


def test_from_joints_and_humanml3d_lengths(gait):
    """from_joints on joints of the walk (20 fps; 6 and 13 frames padded to 13 with zeros) and
    from_humanml3d on their features: per sample and part equal to each motion alone (its IK on
    its own frames)."""
    model, q = gait
    j = model_joints(model, q[::3])                                  # 20 fps
    motions = [j[4:10], j[20:33]]
    lengths = [len(m) for m in motions]
    jl = PhysiologicalLoss.from_joints(model, fps=20)
    batch = jl(_padded(motions, 13, 0.0), return_parts=True, lengths=lengths)
    _check_against_alone(batch, [jl(m[None], return_parts=True) for m in motions], lengths)
    qs = jl.ik(_padded(motions, 13, 0.0), lengths=lengths)
    for b, m in enumerate(motions):
        assert torch.allclose(qs[b, :len(m)], jl.ik(m), atol=1e-12)
        assert torch.equal(qs[b, len(m):], qs[b, len(m) - 1].expand(13 - len(m), -1))
    feats = [joints_to_features(m) for m in motions]                  # T − 1 frames each
    lengths = [len(f) for f in feats]
    h = PhysiologicalLoss.from_humanml3d(model)
    batch = h(_padded(feats, 12, 0.0), return_parts=True, lengths=lengths)
    _check_against_alone(batch, [h(f[None], return_parts=True) for f in feats], lengths)


def test_bad_lengths(gait):
    model, q = gait
    loss = PhysiologicalLoss(model)
    x = q[:10].expand(2, 10, -1)
    for bad, match in (([5], "2 integer"), ([5.0, 6.0], "integer"), ([2, 10], r"lengths\[0\] = 2"),
                       ([10, 11], r"lengths\[1\] = 11")):
        with pytest.raises(MotionError, match=match):
            loss(x, 60, lengths=bad)
