"""torchmsk: differentiable musculoskeletal motion conversion in PyTorch.

Implements Komura, Shinagawa & Ebisuzaki, "Motion Conversion based on the Musculoskeletal System"
(Graphics Interface 2001) on OpenSim models. The public surface is small; see the README.
"""
from __future__ import annotations

import importlib

from .data import resolve
from .errors import ConfigError, DataNotFoundError, ModelError, MotionError, TorchmskError
from .io import Motion, read_motion, windows, write_motion

# The numeric names load on first use (PEP 562), so that ``import torchmsk.io`` — file formats,
# no torch — works where torch is not installed (tests/test_layering.py checks it).
_LAZY = {"PhysiologicalLoss": ".loss", "Model": ".model", "load_model": ".model",
         "PolynomialPaths": ".model.polynomial_paths", "scale": ".optim.scale_tool",
         "motion_coordinates": ".model.coordinates", "resample_motion": ".dynamics.filtering",
         "lowpass_motion": ".dynamics.filtering"}
_SUBPACKAGES = {"model", "muscle", "dynamics", "optim", "loss", "effects", "compiling"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    if name in _SUBPACKAGES:
        return importlib.import_module("." + name, __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__version__ = "0.1.0"

__all__ = ["load_model", "Model", "scale", "read_motion", "write_motion", "Motion", "windows",
           "motion_coordinates", "resample_motion", "lowpass_motion",
           "PhysiologicalLoss", "PolynomialPaths", "resolve", "TorchmskError", "ModelError", "MotionError",
           "DataNotFoundError", "ConfigError", "__version__"]
