"""File formats: OpenSim storage (.mot/.sto), motions."""
from .motion import Motion, read_motion, windows, write_motion
from .storage import Storage, read_storage, write_storage

__all__ = ["Motion", "read_motion", "write_motion", "windows", "Storage", "read_storage", "write_storage"]
