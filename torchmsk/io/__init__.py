"""File formats: OpenSim storage (.mot/.sto), motions, markers, BVH, ExternalLoads, setups, meshes.

Every reader and writer here works on plain numpy / dataclass records and imports no torch
(tests/test_layering.py runs them with torch blocked); tensors are made in ``model/`` and
``dynamics/``.
"""
from .motion import Motion, read_motion, windows, write_motion
from .storage import Storage, read_storage, write_storage

__all__ = ["Motion", "read_motion", "write_motion", "windows", "Storage", "read_storage", "write_storage"]
