"""Exceptions raised by torchmsk.

Every error names what was wrong and where (file, element, key) and what to do. They all derive
from :class:`TorchmskError` so a caller can catch torchmsk's own failures in one place; each also
derives from the builtin a Python user would expect (``ValueError``, ``FileNotFoundError``).
"""
from __future__ import annotations


class TorchmskError(Exception):
    """Base class of torchmsk's errors."""


class ModelError(TorchmskError, ValueError):
    """An OpenSim model file that torchmsk cannot read faithfully (malformed, unknown element, ...)."""


class MotionError(TorchmskError, ValueError):
    """A motion / storage file, or a tensor of coordinates, that is malformed or does not fit the model."""


class DataNotFoundError(TorchmskError, FileNotFoundError):
    """A data file that none of the data-resolution mechanisms could provide."""


class ConfigError(TorchmskError, ValueError):
    """A configuration value (CLI option, Hydra config key, effect parameter) that is invalid."""
