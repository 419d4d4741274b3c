"""HumanML3D features ⇄ joints: round trips on real motions (subject01 walk through gait2392's joint
centres, a CMU BVH clip), closed-form features of hand-built motions, HumanML3D's own published
sample where present, batching/dtype, gradients (gradcheck) and bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchmsk
from torchmsk.adapters.humanml3d import (FPS, canonicalize, features_to_joints, heading,
                                         joints_to_features)
from torchmsk.adapters.joints import bvh_joints, model_joints
from torchmsk.adapters.skeletons import SMPL22
from torchmsk.errors import MotionError
from torchmsk.io.bvh import read_bvh

PIPE = "opensim-models/Pipelines/Gait2392_Simbody/"


@pytest.fixture(scope="module")
def walk_joints(data_root):
    """(T, 22, 3) joints of the subject01 walk at 20 fps: the model's joint centres, spine/neck/head/
    arms rigidly on the torso."""
    model = torchmsk.load_model(data_root / PIPE / "OutputReference/subject01_simbody.osim")
    motion = torchmsk.read_motion(data_root / PIPE / "subject01_walk1_ik.mot")
    q = torchmsk.motion_coordinates(torchmsk.resample_motion(motion, FPS), model)
    return model_joints(model, q)


@pytest.fixture(scope="module", params=["cgspeed", "poser"])
def bvh_clip(data_root, request):
    """A CMU clip's joints at 20 fps in either BVH layout (the 131 walk; the 10_01 kick)."""
    if request.param == "cgspeed":
        bvh = read_bvh(data_root / "cmu-mocap/cmu_131_02_start_walk_stop.bvh")
        j = bvh_joints(bvh, "cmu-cgspeed", 0.0254 / 0.45)
    else:
        bvh = read_bvh(data_root / "cmu-mocap/cmu_10_01_soccer_kick_poserskel.bvh")
        j = bvh_joints(bvh, "cmu-poser", 0.01)
    step = int(round(1.0 / (FPS * bvh.frame_time)))
    return torch.as_tensor(j[::step])


def _rest():
    """A T-pose along HumanML3D's unit rest offsets: bones of 0.15 m, hips 0.08 m from the pelvis
    (shoulders wider than hips, as in people: the published IK's across vector subtracts them)."""
    rest = torch.zeros(22, 3, dtype=torch.float64)
    for k, off in enumerate(SMPL22.raw_offsets):
        p = SMPL22.parents[k]
        if p >= 0:
            rest[k] = rest[p] + (0.08 if k in (1, 2) else 0.15) * torch.tensor(off, dtype=torch.float64)
    return rest


def _yaw_turn(v, a):
    c, s = math.cos(a), math.sin(a)
    return v @ v.new_tensor([[c, 0, -s], [0, 1, 0], [s, 0, c]])


@pytest.mark.parametrize("which", ["walk", "bvh"])
def test_round_trip_real_motion(which, walk_joints, bvh_clip):
    """joints -> features -> joints is the canonical motion (floor, origin, facing +Z), to 1e-5 m,
    also after turning the input about the vertical and shifting it (canonicalisation undoes both)."""
    j = walk_joints if which == "walk" else bvh_clip
    assert j.shape[-2:] == (22, 3) and j.shape[0] > 20
    back = features_to_joints(joints_to_features(j))
    ref = canonicalize(j)[:-1]
    assert (back - ref).abs().max() < 1e-5
    moved = _yaw_turn(j, 2.0) + j.new_tensor([3.0, 0.4, -1.0])
    assert (features_to_joints(joints_to_features(moved)) - ref).abs().max() < 1e-5
    # the canonical motion: lowest joint on the floor, root at x = z = 0 facing +Z in frame 0
    assert abs(ref[..., 1].min()) < 1e-12 and ref[0, 0, [0, 2]].abs().max() < 1e-12
    across = (ref[0, 2] - ref[0, 1]) + (ref[0, 17] - ref[0, 16])
    assert abs(across[2]) < 1e-9 and across[0] < 0          # right is -X when facing +Z


def test_float32_batched(walk_joints):
    j = torch.stack([walk_joints[:40], walk_joints[10:50]]).float()
    f = joints_to_features(j)
    assert f.shape == (2, 39, 263) and f.dtype == torch.float32
    single = joints_to_features(walk_joints[10:50].float())
    assert torch.allclose(f[1], single, atol=1e-5)
    assert (features_to_joints(f) - canonicalize(j)[:, :-1]).abs().max() < 2e-5


def test_closed_form_straight_walk():
    """A rigid body gliding at 1.2 m/s along a heading of 30° with the feet still in the first half:
    features by hand — yaw velocity 0, planar velocity (0, 1.2/20) in the heading frame, root
    height, contact labels from HumanML3D's 0.002 m² rule."""
    T = 30
    rest = _rest()
    rest[:, 1] += 0.9                                   # pelvis 0.9 m up; heading +Z
    t = torch.arange(T, dtype=torch.float64)
    speed = torch.where(t < 15, 0.0, 1.2).double() / FPS
    z = torch.cumsum(torch.cat([torch.zeros(1, dtype=torch.float64), speed[1:]]), 0)
    j = rest + torch.stack([torch.zeros(T, dtype=torch.float64), torch.zeros(T, dtype=torch.float64), z], -1)[:, None]
    j = _yaw_turn(j, math.radians(30)) + j.new_tensor([1.0, 0.0, 2.0])
    f = joints_to_features(j)
    floor = rest[:, 1].min()
    assert f[:, 0].abs().max() < 1e-12
    assert torch.allclose(f[:, 1], torch.zeros(T - 1, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(f[:, 2], speed[1:], atol=1e-12)
    assert torch.allclose(f[:, 3], torch.full((T - 1,), 0.9 - floor.item(), dtype=torch.float64))
    contact = f[:, 259:263]
    still = (speed[1:] ** 2 < 0.002)
    assert torch.equal(contact, still[:, None].expand(-1, 4).to(contact.dtype))
    # a 6D rotation of a bone at rest is the identity's first two columns (1,0,0, 0,1,0)
    eye6 = torch.tensor([1.0, 0, 0, 0, 1, 0], dtype=torch.float64)
    assert torch.allclose(f[:, 67:193].reshape(T - 1, 21, 6), eye6.expand(T - 1, 21, 6), atol=1e-12)


def test_closed_form_turn():
    """A body turning on the spot at 1 rad/s: away from the smoothing window's ends (σ = 20 frames,
    radius 80) the yaw-velocity feature is −½·(1/20) rad per frame; recovery turns it back."""
    T = 200
    rest = _rest()
    ang = torch.arange(T, dtype=torch.float64) / FPS
    c, s = torch.cos(ang), torch.sin(ang)
    R = torch.zeros(T, 3, 3, dtype=torch.float64)
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1, -s, c
    j = torch.einsum("tij,kj->tki", R, rest)
    f = joints_to_features(j)
    assert torch.allclose(f[85:115, 0], torch.full((30,), -0.5 / FPS, dtype=torch.float64), atol=1e-9)
    gap = heading(canonicalize(j))[85:115] - ang[85:115]              # equal modulo 2π
    assert (torch.remainder(gap + math.pi, 2 * math.pi) - math.pi).abs().max() < 1e-9
    assert (features_to_joints(f) - canonicalize(j)[:-1]).abs().max() < 1e-9


def test_published_humanml3d_sample(data_root):
    """HumanML3D's own reference pair (new_joints/012314.npy from new_joint_vecs/012314.npy, shipped
    in github.com/EricGuo5513/HumanML3D for checking reimplementations), when present beside the
    data: recovery matches to float32 round-off; extraction on the first 85 frames (before the
    IK's smoothing sees the clip's end, which the published run had one frame longer)."""
    root = data_root / "humanml3d"
    if not (root / "new_joints/012314.npy").exists():
        pytest.skip(f"{root}/new_joints/012314.npy (HumanML3D's sample) not present")
    J = torch.as_tensor(np.load(root / "new_joints/012314.npy")).double()
    X = torch.as_tensor(np.load(root / "new_joint_vecs/012314.npy")).double()
    assert (features_to_joints(X) - J).abs().max() < 1e-6
    assert (joints_to_features(J)[:85] - X[:85]).abs().max() < 2e-5


def test_gradcheck_features_to_joints():
    x = (0.1 * torch.randn(1, 4, 263, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
         ).requires_grad_()
    assert torch.autograd.gradcheck(features_to_joints, (x,))


def test_bad_input(walk_joints):
    with pytest.raises(MotionError, match="263"):
        features_to_joints(torch.zeros(5, 262))
    with pytest.raises(MotionError, match=r"\(\.\.\., T, 22, 3\)"):
        joints_to_features(torch.zeros(5, 24, 3))
    with pytest.raises(MotionError, match="at least 3"):
        joints_to_features(walk_joints[:2])
    with pytest.raises(MotionError, match="at least 3"):
        features_to_joints(torch.zeros(2, 263))
    bad = walk_joints[:10].clone()
    bad[4, 7, 1] = float("nan")
    with pytest.raises(MotionError, match="NaN.*joint 7 left_ankle"):
        joints_to_features(bad)
    x = torch.zeros(5, 263)
    x[2, 9] = float("inf")
    with pytest.raises(MotionError, match="NaN/inf"):
        features_to_joints(x)
