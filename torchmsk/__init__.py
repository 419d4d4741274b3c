"""torchmsk: differentiable musculoskeletal motion conversion in PyTorch.

Implements Komura, Shinagawa & Ebisuzaki, "Motion Conversion based on the Musculoskeletal System"
(Graphics Interface 2001) on OpenSim models. The public surface is small; see the README.
"""
from __future__ import annotations

from .data import resolve
from .errors import ConfigError, DataNotFoundError, ModelError, MotionError, TorchmskError
from .io import Motion, read_motion, windows, write_motion
from .loss import PhysiologicalLoss
from .model import Model, load_model
from .model.polynomial_paths import PolynomialPaths

__version__ = "0.1.0"

__all__ = ["load_model", "Model", "read_motion", "write_motion", "Motion", "windows",
           "PhysiologicalLoss", "PolynomialPaths", "resolve", "TorchmskError", "ModelError", "MotionError",
           "DataNotFoundError", "ConfigError", "__version__"]
