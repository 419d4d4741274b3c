"""HumanML3D's 263-d motion features ⇄ 22 SMPL-order joint positions (pure torch, batched).

HumanML3D (Guo et al., "Generating Diverse and Natural 3D Human Motions from Text", CVPR 2022;
github.com/EricGuo5513/HumanML3D, ``motion_representation.ipynb``, ``common/skeleton.py``) stores a
motion of T+1 frames of 22 joints (:data:`~torchmsk.adapters.skeletons.SMPL22`, metres, **Y up**,
**20 fps**) as T frames of 263 numbers:

======  ====  ==================================================================================
index   size  feature (frame t, of frames 0..T−1 of the canonical motion)
======  ====  ==================================================================================
0       1     root yaw velocity: −½ (θ_{t+1} − θ_t), θ the heading (radians; half the angle:
              the published value is ``arcsin`` of the y component of the rotation quaternion)
1:3     2     root planar velocity (x, z) in the heading frame of t+1: R_y(−θ_{t+1}) (p_{t+1} − p_t)
3       1     root height y_t
4:67    63    "RIC" positions of joints 1..21: R_y(−θ_t) (j_t − root_xz_t) (root height kept)
67:193  126   joints 1..21's local rotations as 6D (the first two columns of the rotation matrix,
              Zhou et al. 2019) from HumanML3D's inverse kinematics (:func:`local_rotations`)
193:259 66    velocities of all 22 joints in the heading frame of t: R_y(−θ_t) (j_{t+1} − j_t)
259:263 4     foot contacts of left ankle, left foot, right ankle, right foot (joints 7, 10, 8, 11):
              1 where the joint's squared displacement to the next frame is < 0.002 m²
              (0.045 m per frame, 0.89 m/s at 20 fps)
======  ====  ==================================================================================

Canonical motion (the extraction's first steps): lowest joint of the whole clip on the floor
(y = 0), root at x = z = 0 in frame 0, facing +Z in frame 0 — facing from
across = (r_hip − l_hip) + (r_shoulder − l_shoulder) (joints 2, 1, 17, 16), forward = Y × across.
The heading θ_t of the features is HumanML3D's root rotation: the same cross product on the IK's
across vector — which, as published, is (l_hip − r_hip) + (r_shoulder − l_shoulder) (its index
unpacking swaps the hips; kept, for the features to match theirs) — normalised, Gaussian-smoothed
over time (σ = 20 frames, ``scipy.ndimage.gaussian_filter1d`` with ``mode="nearest"``), with the
root rotation of frame 0 set to the identity (θ_0 = 0).

Not reproduced: HumanML3D first retargets every clip to one reference skeleton (its
``uniform_skeleton``, bone lengths of clip 000021); :func:`joints_to_features` keeps the given bone
lengths so that joints → features → joints is the identity. Where the heading turns by more than
π between frames the published ``arcsin`` takes the wrong branch; here the heading step is wrapped
to (−π, π] (identical otherwise). Models output *normalised* features: de-normalise first
(``x * std + mean`` with the dataset's ``Std.npy``/``Mean.npy``).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..errors import MotionError
from .skeletons import SMPL22

__all__ = ["N_FEATURES", "FPS", "FOOT_THRESHOLD", "features_to_joints", "joints_to_features",
           "canonicalize", "heading", "local_rotations", "check_joints"]

N_FEATURES = 263
FPS = 20.0
FOOT_THRESHOLD = 0.002          # m² per frame, HumanML3D's ``feet_thre``
SMOOTH_SIGMA = 20.0             # frames, the IK's ``gaussian_filter1d(forward, 20)``
_N = SMPL22.n_joints
_RIC = slice(4, 4 + 3 * (_N - 1))
_ROT = slice(_RIC.stop, _RIC.stop + 6 * (_N - 1))
_VEL = slice(_ROT.stop, _ROT.stop + 3 * _N)
_FEET = slice(_VEL.stop, _VEL.stop + 4)


def _yaw(v: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """R_y(θ) v for ``v (..., 3)``, ``theta (...)`` broadcast: the rotation about +Y by θ."""
    c, s = torch.cos(theta), torch.sin(theta)
    x, y, z = v.unbind(-1)
    return torch.stack(torch.broadcast_tensors(c * x + s * z, y, -s * x + c * z), -1)


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def check_joints(j: torch.Tensor, n_joints: int = _N, what: str = "joints") -> None:
    """Raise :class:`MotionError` unless ``j`` is ``(..., T, n_joints, 3)``, finite, T >= 3."""
    if not isinstance(j, torch.Tensor) or j.dim() < 3 or tuple(j.shape[-2:]) != (n_joints, 3):
        shape = tuple(j.shape) if isinstance(j, torch.Tensor) else type(j).__name__
        raise MotionError(f"{what} must be a (..., T, {n_joints}, 3) tensor of joint positions, got {shape}")
    if j.shape[-3] < 3:
        raise MotionError(f"{what} has {j.shape[-3]} frames; at least 3 are needed")
    bad = ~torch.isfinite(j)
    if bad.any():
        idx = bad.nonzero()[0].tolist()
        raise MotionError(f"{what} has NaN/inf values (first at index {tuple(idx[:-2])}, joint "
                          f"{idx[-2]} {SMPL22.names[idx[-2]] if n_joints == _N else ''})")


def features_to_joints(x: torch.Tensor) -> torch.Tensor:
    """Joint positions ``(..., T, 22, 3)`` from HumanML3D features ``(..., T, 263)`` (de-normalised):
    HumanML3D's ``recover_from_ric`` — integrate the root yaw velocity (θ_0 = 0) and the planar
    velocity (root at x = z = 0 in frame 0), take the root height, rotate the RIC positions back
    by the heading and add the root's x, z. Differentiable; the 6D rotations and joint velocities
    are not used (as in ``recover_from_ric``)."""
    if not isinstance(x, torch.Tensor) or x.dim() < 2 or x.shape[-1] != N_FEATURES:
        shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise MotionError(f"HumanML3D features must be a (..., T, {N_FEATURES}) tensor, got {shape} "
                          f"(joint positions (..., T, 22, 3) go to the joints path instead)")
    if x.shape[-2] < 3:
        raise MotionError(f"HumanML3D features have {x.shape[-2]} frames; at least 3 are needed")
    if not torch.isfinite(x).all():
        idx = (~torch.isfinite(x)).nonzero()[0].tolist()
        raise MotionError(f"HumanML3D features have NaN/inf values (first at index {tuple(idx)})")
    half = torch.cumsum(F.pad(x[..., :-1, 0], (1, 0)), -1)             # (..., T), ½ heading
    theta = -2.0 * half                                                 # heading θ_t
    step = F.pad(x[..., :-1, 1:3], (0, 0, 1, 0))                        # (..., T, 2)
    step = torch.stack([step[..., 0], torch.zeros_like(step[..., 0]), step[..., 1]], -1)
    root = torch.cumsum(_yaw(step, theta), -2)
    root = torch.stack([root[..., 0], x[..., 3], root[..., 2]], -1)     # (..., T, 3)
    ric = x[..., _RIC].unflatten(-1, (_N - 1, 3))
    rest = _yaw(ric, theta[..., None])
    rest = rest + torch.stack([root[..., 0], torch.zeros_like(root[..., 0]), root[..., 2]], -1)[..., None, :]
    return torch.cat([root[..., None, :], rest], -2)


def _forward(j: torch.Tensor, hips: tuple[int, int], shoulders: tuple[int, int]) -> torch.Tensor:
    """HumanML3D's forward direction Y × across/‖across‖ (not renormalised), ``(..., 3)``."""
    across = (j[..., hips[0], :] - j[..., hips[1], :]) + (j[..., shoulders[0], :] - j[..., shoulders[1], :])
    across = across / across.norm(dim=-1, keepdim=True)
    return torch.stack([across[..., 2], torch.zeros_like(across[..., 0]), -across[..., 0]], -1)


def _gaussian_smooth(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """``scipy.ndimage.gaussian_filter1d(x, sigma, axis=-2, mode="nearest")`` (truncate 4) of
    ``x (..., T, d)``."""
    radius = int(4.0 * sigma + 0.5)
    k = torch.arange(-radius, radius + 1, device=x.device, dtype=x.dtype)
    w = torch.exp(-0.5 * (k / sigma) ** 2)
    w = w / w.sum()
    T = x.shape[-2]
    idx = (torch.arange(T, device=x.device)[:, None] + torch.arange(-radius, radius + 1, device=x.device)
           ).clamp(0, T - 1)                                            # (T, 2r+1): edge repeated
    return torch.einsum("...tkd,k->...td", x[..., idx, :], w)


def heading(j: torch.Tensor) -> torch.Tensor:
    """HumanML3D's root heading θ ``(..., T)`` of canonical joints ``(..., T, 22, 3)``: the angle
    about +Y from +Z to the IK's smoothed forward direction, with θ_0 = 0 (see the module doc)."""
    r_hip, l_hip, r_sh, l_sh = SMPL22.face
    f = _forward(j, (l_hip, r_hip), (r_sh, l_sh))
    if not torch.isfinite(f).all():
        raise MotionError("HumanML3D's IK facing vector (l_hip − r_hip) + (r_shoulder − l_shoulder) is zero "
                          "(shoulders exactly as wide as the hips): its heading is undefined")
    f = _gaussian_smooth(f, SMOOTH_SIGMA)
    theta = torch.atan2(f[..., 0], f[..., 2])
    return torch.cat([torch.zeros_like(theta[..., :1]), theta[..., 1:]], -1)


def canonicalize(j: torch.Tensor) -> torch.Tensor:
    """The extraction's canonical motion ``(..., T, 22, 3)``: lowest joint of the clip at y = 0,
    root at x = z = 0 and facing +Z in frame 0 (unsmoothed facing, hips and shoulders)."""
    floor = j[..., 1].amin((-2, -1))[..., None, None]                    # (..., 1, 1)
    j = j - torch.stack([j[..., :1, :1, 0], floor, j[..., :1, :1, 2]], -1)
    r_hip, l_hip, r_sh, l_sh = SMPL22.face
    f0 = _forward(j[..., 0, :, :], (r_hip, l_hip), (r_sh, l_sh))
    theta0 = torch.atan2(f0[..., 0], f0[..., 2])
    return _yaw(j, -theta0[..., None, None])


def _between(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """The smallest rotation (matrix ``(..., 3, 3)``) taking direction u to direction v, HumanML3D's
    ``qbetween``: quaternion (‖u‖‖v‖ + u·v, u × v), normalised."""
    q = torch.cat([(u.norm(dim=-1) * v.norm(dim=-1) + (u * v).sum(-1))[..., None],
                   torch.linalg.cross(u, v)], -1)
    w, x, y, z = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
                       -1).unflatten(-1, (3, 3))


def local_rotations(j: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """HumanML3D's inverse kinematics (``Skeleton.inverse_kinematics_np``): local rotations
    ``(..., T, 22, 3, 3)`` of canonical joints ``(..., T, 22, 3)`` given the root heading
    ``theta (..., T)``. Each bone's global rotation is the smallest one taking its unit rest offset
    (``t2m_raw_offsets``) to its direction; its local rotation is that relative to the previous
    bone of its chain, or to the root rotation R_y(−θ) at a chain's first bone (also for the
    collars, whose chains start at spine3). Joint 0's entry is the root rotation."""
    root = _yaw(torch.eye(3, dtype=j.dtype, device=j.device), -theta[..., None]).transpose(-1, -2)
    out = [root]
    local = [None] * _N
    rest = j.new_tensor(SMPL22.raw_offsets)
    for chain in SMPL22.chains:
        parent = root
        for a, b in zip(chain[:-1], chain[1:]):
            G = _between(rest[b].expand_as(j[..., b, :]), j[..., b, :] - j[..., a, :])
            local[b] = parent.transpose(-1, -2) @ G
            parent = G
    return torch.stack(out + local[1:], -3)


def joints_to_features(j: torch.Tensor, foot_threshold: float = FOOT_THRESHOLD) -> torch.Tensor:
    """HumanML3D features ``(..., T−1, 263)`` of joint positions ``(..., T, 22, 3)`` (metres, Y up,
    SMPL order, 20 fps): the published extraction (module doc) on :func:`canonicalize`'d joints,
    without the retargeting to HumanML3D's reference skeleton. Differentiable except the foot
    contacts (labels)."""
    check_joints(j)
    bone = (j[..., 1:, :] - j[..., list(SMPL22.parents[1:]), :]).norm(dim=-1)      # (..., T, 21)
    if (bone < 1e-6).any():
        idx = (bone < 1e-6).nonzero()[0].tolist()
        k = idx[-1] + 1
        raise MotionError(f"joint {k} ({SMPL22.names[k]}) coincides with its parent "
                          f"{SMPL22.names[SMPL22.parents[k]]} (index {tuple(idx[:-1])}): a bone of zero "
                          f"length has no direction for HumanML3D's rotations")
    j = canonicalize(j)
    theta = heading(j)                                                   # (..., T)
    root = j[..., 0, :]
    d_root = root[..., 1:, :] - root[..., :-1, :]
    yaw_vel = -0.5 * _wrap(theta[..., 1:] - theta[..., :-1])
    lin_vel = _yaw(d_root, -theta[..., 1:])[..., [0, 2]]
    root_xz = torch.stack([root[..., 0], torch.zeros_like(root[..., 0]), root[..., 2]], -1)
    ric = _yaw(j[..., 1:, :] - root_xz[..., None, :], -theta[..., None])
    R = local_rotations(j, theta)[..., 1:, :, :]
    cont6d = torch.cat([R[..., :, 0], R[..., :, 1]], -1)                 # (..., T, 21, 6)
    dj = j[..., 1:, :, :] - j[..., :-1, :, :]
    vel = _yaw(dj, -theta[..., :-1, None])
    feet = list(SMPL22.feet_left) + list(SMPL22.feet_right)
    contact = ((dj[..., feet, :] ** 2).sum(-1) < foot_threshold).to(j.dtype)
    return torch.cat([yaw_vel[..., None], lin_vel, root[..., :-1, 1:2], ric[..., :-1, :, :].flatten(-2),
                      cont6d[..., :-1, :, :].flatten(-2), vel.flatten(-2), contact], -1)
