"""Plants the closed loop drives: the paper's exact equations (:class:`OdePlant`) and the
MuJoCo models of ``models/`` (:class:`CarPlant`, :class:`QuadrotorPlant`, :class:`BoatPlant`),
with the case studies' ground truths of the unknown function."""

from safemm.plants.base import Plant, StepOutcome
from safemm.plants.boat import BoatPlant
from safemm.plants.car import CarPlant
from safemm.plants.factory import make_plant
from safemm.plants.mjcommon import MujocoPlant
from safemm.plants.ode import OdePlant
from safemm.plants.paths import models_dir
from safemm.plants.quadrotor import QuadrotorPlant
from safemm.plants.truths import RandomWind, ReferenceWind, reference_ice

__all__ = [
    "StepOutcome",
    "Plant",
    "OdePlant",
    "CarPlant",
    "QuadrotorPlant",
    "BoatPlant",
    "MujocoPlant",
    "reference_ice",
    "ReferenceWind",
    "RandomWind",
    "make_plant",
    "models_dir",
]
