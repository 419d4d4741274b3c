"""Adapters from what motion models output to torchmsk's model coordinates: HumanML3D's 263-d
features ⇄ SMPL-22 joints (:mod:`.humanml3d`), joint positions ⇄ OpenSim coordinates
(:mod:`.joints`), skeleton definitions (:mod:`.skeletons`)."""
from __future__ import annotations

from .humanml3d import features_to_joints, joints_to_features
from .joints import JointsToModel, model_joints
from .skeletons import SKELETONS, get_skeleton

__all__ = ["features_to_joints", "joints_to_features", "JointsToModel", "model_joints", "SKELETONS",
           "get_skeleton"]
