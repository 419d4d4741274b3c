"""Metrics of motions (joint positions or model motions), with their published definitions:
physical plausibility (:mod:`.plausibility`); ground reactions a floor can give (:mod:`.grf`)."""
from __future__ import annotations

from .grf import grf_realizability
from .plausibility import JOINT_METRICS, MODEL_METRICS, joint_metrics, model_metrics

__all__ = ["joint_metrics", "model_metrics", "JOINT_METRICS", "MODEL_METRICS", "grf_realizability"]
