"""OpenSim models in torch: the .osim reader, forward kinematics, muscle paths."""
from .model import Kinematics, Model, load_model
from .osim import read_osim
from .spec import ModelSpec

__all__ = ["Model", "Kinematics", "load_model", "read_osim", "ModelSpec"]
