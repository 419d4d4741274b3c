"""Joint-position skeletons that motion models output, and how they meet OpenSim models and BVH files.

``smpl22``: the first 22 joints of SMPL (Loper et al. 2015) in SMPL's order, as HumanML3D
(Guo et al., CVPR 2022) and the models trained on it (MDM, T2M-GPT, MotionGPT, ...) use them;
kinematic chain, unit rest offsets and the face/foot joint indices as in HumanML3D's
``paramUtil.py`` (``t2m_kinematic_chain``, ``t2m_raw_offsets``) and ``motion_representation.ipynb``.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import ConfigError

__all__ = ["Skeleton", "SKELETONS", "get_skeleton", "SMPL22"]


@dataclass(frozen=True)
class Skeleton:
    """A joint-position skeleton: ``names`` in the data's order, ``chains`` (kinematic chains, each
    starting at a joint already placed), ``raw_offsets`` (unit rest direction of each joint from its
    chain parent, Y-up, facing +Z), and the joints that define facing and feet."""
    name: str
    names: tuple[str, ...]
    chains: tuple[tuple[int, ...], ...]
    raw_offsets: tuple[tuple[float, float, float], ...]
    face: tuple[int, int, int, int]      # right hip, left hip, right shoulder, left shoulder
    feet_left: tuple[int, int]           # ankle, foot (toe) of the left leg
    feet_right: tuple[int, int]
    head: int

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def parents(self) -> tuple[int, ...]:
        p = [-1] * self.n_joints
        for chain in self.chains:
            for a, b in zip(chain[:-1], chain[1:]):
                p[b] = a
        return tuple(p)

    def index(self, name: str) -> int:
        return self.names.index(name)


SMPL22 = Skeleton(
    name="smpl22",
    names=("pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
           "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
           "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
           "left_wrist", "right_wrist"),
    chains=((0, 2, 5, 8, 11), (0, 1, 4, 7, 10), (0, 3, 6, 9, 12, 15), (9, 14, 17, 19, 21),
            (9, 13, 16, 18, 20)),
    raw_offsets=((0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, -1, 0), (0, 1, 0),
                 (0, -1, 0), (0, -1, 0), (0, 1, 0), (0, 0, 1), (0, 0, 1), (0, 1, 0), (1, 0, 0),
                 (-1, 0, 0), (0, 0, 1), (0, -1, 0), (0, -1, 0), (0, -1, 0), (0, -1, 0), (0, -1, 0),
                 (0, -1, 0)),
    face=(2, 1, 17, 16), feet_left=(7, 10), feet_right=(8, 11), head=15)

SKELETONS = {"smpl22": SMPL22}

# SMPL-22 joint -> BVH joint (or (joint, offset in its frame, BVH units)), per CMU layout (the shared
# cmu-mocap files: cgspeed's `Hips` root and the Poser `hip` root). cgspeed's lowerback, lowerneck
# and collars sit at zero offsets from their parents: SMPL's spine1/spine3/collars are placed part
# way along the next bone instead; Poser has one chest joint for SMPL's spine2 and spine3: spine3
# is placed a fifth of the way up to the neck.
BVH_LAYOUTS = {
    "cmu-cgspeed": {
        "pelvis": "Hips", "left_hip": "LeftHip", "right_hip": "RightHip", "spine1": ("lowerback", (0, 1.0, 0)),
        "left_knee": "LeftKnee", "right_knee": "RightKnee", "spine2": "Chest", "left_ankle": "LeftAnkle",
        "right_ankle": "RightAnkle", "spine3": ("Chest2", (0, 0.6, 0)), "left_foot": "LeftToe", "right_foot": "RightToe",
        "neck": "Neck", "left_collar": ("LeftCollar", (1.5, 1.2, 0)),
        "right_collar": ("RightCollar", (-1.4, 1.1, 0)), "head": "Head",
        "left_shoulder": "LeftShoulder", "right_shoulder": "RightShoulder", "left_elbow": "LeftElbow",
        "right_elbow": "RightElbow", "left_wrist": "LeftWrist", "right_wrist": "RightWrist"},
    "cmu-poser": {
        "pelvis": "hip", "left_hip": "lThigh", "right_hip": "rThigh", "spine1": "abdomen",
        "left_knee": "lShin", "right_knee": "rShin", "spine2": "chest", "left_ankle": "lFoot",
        "right_ankle": "rFoot", "spine3": ("chest", (0, 5.0, 0)), "left_foot": "lFoot/End", "right_foot": "rFoot/End",
        "neck": "neck", "left_collar": "lCollar", "right_collar": "rCollar", "head": "head",
        "left_shoulder": "lShldr", "right_shoulder": "rShldr", "left_elbow": "lForeArm",
        "right_elbow": "rForeArm", "left_wrist": "lHand", "right_wrist": "rHand"},
}


def get_skeleton(name: str) -> Skeleton:
    """The skeleton called ``name`` (``"smpl22"``)."""
    if name not in SKELETONS:
        raise ConfigError(f"unknown skeleton {name!r}; known skeletons: {sorted(SKELETONS)}")
    return SKELETONS[name]
