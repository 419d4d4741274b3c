"""SMPL-22 joints on a Delp-family OpenSim model: where each joint sits on the model's bodies
(:func:`joint_map`, :data:`TORSO_POINTS`), the forward map coordinates → joints
(:func:`model_joints`), joints from a BVH (:func:`bvh_joints`) and the up-axis handling
(:func:`to_y_up`, :func:`check_up`). The inverse map is :class:`torchmsk.adapters.joints.JointsToModel`.
"""
from __future__ import annotations

import numpy as np
import torch

from ..errors import ConfigError, ModelError, MotionError
from .skeletons import BVH_LAYOUTS, Skeleton, get_skeleton

__all__ = ["JointMap", "joint_map", "model_joints", "bvh_joints", "to_y_up", "check_up",
           "TORSO_POINTS", "PELVIS_ABOVE_HIPS"]

# SMPL joints on gait2392's torso (m, torso frame; its origin is the lumbar joint): heights from
# SMPL's mean template (spine1 0.11 m above the pelvis joint, spine2 +0.13, spine3 +0.05, neck
# +0.21, head +0.09, shoulders 0.17 m to each side), placed from gait2392's lumbar joint.
TORSO_POINTS = {
    "spine1": (-0.01, 0.05, 0.0), "spine2": (-0.01, 0.18, 0.0), "spine3": (-0.01, 0.235, 0.0),
    "neck": (-0.01, 0.445, 0.0), "head": (0.0, 0.535, 0.0),
    "left_collar": (-0.01, 0.345, -0.075), "right_collar": (-0.01, 0.345, 0.075),
    "left_shoulder": (-0.01, 0.375, -0.17), "right_shoulder": (-0.01, 0.375, 0.17),
    # arms hanging, for models without arm bodies (synthesised: no IK weight)
    "left_elbow": (-0.01, 0.095, -0.19), "right_elbow": (-0.01, 0.095, 0.19),
    "left_wrist": (-0.01, -0.155, -0.20), "right_wrist": (-0.01, -0.155, 0.20),
}
PELVIS_ABOVE_HIPS = 0.09        # m: SMPL's pelvis joint above the midpoint of its hip joints
_ORIGINS = {"hip": "femur", "knee": "tibia", "ankle": "talus", "foot": "toes",
            "shoulder": "humerus", "elbow": "ulna", "wrist": "hand"}
_WEIGHTS = {"hip": 10.0, "knee": 10.0, "ankle": 10.0, "foot": 5.0, "pelvis": 1.0}


class JointMap:
    """Where each skeleton joint sits on the model: ``body (J,)`` indices, ``local (J, 3)``
    body-frame points, IK ``weight (J,)`` (0 for synthesised joints), as tensors of the model's
    dtype and device."""

    def __init__(self, body: torch.Tensor, local: torch.Tensor, weight: torch.Tensor):
        self.body, self.local, self.weight = body, local, weight


def _origin_in(model, q0: torch.Tensor, body: str, frame: str) -> torch.Tensor:
    R, p = model.body_poses(q0)
    b, f = model.body_names.index(body), model.body_names.index(frame)
    return R[f].T @ (p[b] - p[f])


def joint_map(model, skeleton: Skeleton | str = "smpl22") -> JointMap:
    """The virtual markers of ``skeleton``'s joints on ``model`` (module doc)."""
    skeleton = get_skeleton(skeleton) if isinstance(skeleton, str) else skeleton
    names = model.body_names
    need = {"pelvis", "torso"} | {f"{b}_{s}" for b in ("femur", "tibia", "talus", "toes") for s in "rl"}
    missing = sorted(need - set(names))
    if missing:
        raise ModelError(f"model {model.spec.name!r} lacks the bodies {missing} that the {skeleton.name} "
                         f"joints map to (a Delp-family leg and torso: gait2392, Rajagopal2016)")
    q0 = model.default_pose()
    body, local, weight = [], [], []
    for joint in skeleton.names:
        side, _, part = joint.partition("_") if joint.startswith(("left_", "right_")) else ("", "", joint)
        origin = f"{_ORIGINS[part]}_{side[0]}" if part in _ORIGINS else None
        if origin in names:
            b, x, w = origin, torch.zeros(3, dtype=model.dtype, device=model.device), _WEIGHTS.get(part, 1.0)
        elif joint == "pelvis":
            x = 0.5 * (_origin_in(model, q0, "femur_r", "pelvis") + _origin_in(model, q0, "femur_l", "pelvis"))
            b, w = "pelvis", _WEIGHTS["pelvis"]
            x = x + x.new_tensor([0.0, PELVIS_ABOVE_HIPS, 0.0])
        else:
            b, x = "torso", torch.tensor(TORSO_POINTS[joint], dtype=model.dtype, device=model.device)
            w = 0.0 if part in ("elbow", "wrist") else 1.0
        body.append(names.index(b))
        local.append(x)
        weight.append(w)
    return JointMap(torch.tensor(body, device=model.device), torch.stack(local),
                    torch.tensor(weight, dtype=model.dtype, device=model.device))


def model_joints(model, q: torch.Tensor, skeleton: Skeleton | str = "smpl22",
                 jmap: JointMap | None = None) -> torch.Tensor:
    """Joint positions ``(..., J, 3)`` (model ground frame, Y up) of coordinates ``q (..., n_q)``."""
    jmap = jmap or joint_map(model, skeleton)
    R, p = model.body_poses(q)
    return model.points_in_ground(R, p, jmap.body, jmap.local)


def bvh_joints(bvh, layout: str, units: float) -> np.ndarray:
    """SMPL-22 joint positions ``(T, 22, 3)`` (metres, the BVH's axes) of a BVH motion in a known
    ``layout`` (``cmu-cgspeed``, ``cmu-poser``; see :data:`~torchmsk.adapters.skeletons.BVH_LAYOUTS`),
    ``units`` metres per BVH unit (:func:`torchmsk.io.bvh.bvh_unit_scale`)."""
    from ..io.bvh import bvh_points
    if layout not in BVH_LAYOUTS:
        raise ConfigError(f"unknown BVH layout {layout!r}; known: {sorted(BVH_LAYOUTS)}")
    names = get_skeleton("smpl22").names
    specs = [BVH_LAYOUTS[layout][n] for n in names]
    return bvh_points(bvh, [s if isinstance(s, tuple) else (s, None) for s in specs]) * units


def to_y_up(j: torch.Tensor, up: str) -> torch.Tensor:
    """Joints ``(..., 3)`` with ``up`` (``"y"`` or ``"z"``, right-handed) as the up axis → Y up
    (Z-up (x, y, z) becomes (x, z, −y))."""
    if up == "y":
        return j
    if up == "z":
        return torch.stack([j[..., 0], j[..., 2], -j[..., 1]], -1)
    raise ConfigError(f"up must be 'y' or 'z', got {up!r}")


def check_up(j: torch.Tensor, skeleton: Skeleton, up: str = "y") -> None:
    """Raise :class:`MotionError` unless +Y (after :func:`to_y_up`) is the body's up axis: the
    mean head-above-ankles vector of each motion ``(..., T, J, 3)`` must lie within 60° of +Y
    (a standing, walking, running body; the error names the axis the data look like)."""
    ankles = 0.5 * (j[..., skeleton.feet_left[0], :] + j[..., skeleton.feet_right[0], :])
    axis = (j[..., skeleton.head, :] - ankles).mean(-2).reshape(-1, 3)     # (motions, 3)
    cos = axis[:, 1] / axis.norm(dim=-1).clamp_min(1e-9)
    bad = (cos < 0.5).nonzero()
    if len(bad):
        k = int(bad[0])
        guess = "xyz"[int(axis[k].abs().argmax())]
        sign = "+" if axis[k, "xyz".index(guess)] > 0 else "-"
        raise MotionError(f"joints declared up={up!r}, but in motion {k} the head lies above the ankles "
                          f"along {sign}{guess.upper()} (in the Y-up frame), not +Y: the data look "
                          f"{'Z' if guess != 'y' else 'upside-down Y'}-up; pass the right up= (HumanML3D is Y-up, "
                          f"AMASS/SMPL-X raw data Z-up)")
