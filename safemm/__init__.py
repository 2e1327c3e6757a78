"""safemm: safe learning-based predictive control from efficient (mixed-monotone)
reachability (Cao & Coogan, ACC 2023), with MuJoCo plants."""

from safemm.box import Box
from safemm.systems import KinematicBicycle, PlanarQuadrotor, System, make_system

__all__ = ["Box", "System", "KinematicBicycle", "PlanarQuadrotor", "make_system"]
__version__ = "0.1.0"
