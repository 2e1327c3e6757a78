"""Safety controllers ``pi_safe`` of Assumption 1.

A safety controller is a callable ``policy(x) -> u`` with ``u`` in ``U``. Its attribute
``hold`` says how the plant applies it:

- ``"step"``: evaluated once at the step start and held for ``h`` (the car's brake, as in
  the reference);
- ``"continuous"``: a feedback law evaluated by the plant at its own rate over the step
  (the quadrotor's return-to-safety controller).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from safemm.box import Box
from safemm.systems import System

__all__ = ["Brake", "QuadReturn", "make_safety"]


@dataclass(frozen=True)
class Brake:
    """The car's safety action: ``a = -v / h`` saturated to ``U``, ``delta = 0``."""

    h: float
    """Control step (s)."""
    input_box: Box
    """``U``."""
    hold: str = "step"

    def __call__(self, x) -> np.ndarray:
        a = np.clip(-x[3] / self.h, self.input_box.lo[0], self.input_box.hi[0])
        return np.array([a, 0.0])


@dataclass(frozen=True)
class QuadReturn:
    """Brings the planar quadrotor back to a hover point inside the safe box and keeps it
    there: a cascaded PD law with the learned wind as feed-forward.

    Outer loop: desired accelerations ``a_y = -k_p (y - y_ref) - k_d v_y``,
    ``a_z = -k_pz (z - z_ref) - k_dz v_z``; the thrust vector that produces them against
    gravity and the wind estimate ``(w1, w2)`` (eq. (23)) is
    ``F = (a_y - w1, a_z + a_g - w2)``, giving the roll target
    ``theta_ref = atan2(-F_y, F_z)`` (bounded by ``max_tilt``) and the thrust
    ``u1 = F_z / cos(theta) * max(cos(theta - theta_ref), 0)`` (vertical priority, faded
    out when the vehicle is far from its roll target, saturated). Inner loop:
    ``u2 = -k_theta (theta - theta_ref) - k_omega omega`` saturated to ``U``.
    Evaluated continuously by the plant (``hold = "continuous"``).
    """

    target: np.ndarray
    """Hover point ``(y_ref, z_ref)`` (m)."""
    input_box: Box
    """``U``."""
    a_g: float = 9.81
    """Gravity (m/s^2)."""
    wind: Callable[[np.ndarray], np.ndarray] | None = None
    """Wind estimate ``z (..., 1) -> (..., 2)`` (the GP mean), None for none."""
    k_p: float = 1.0
    """Horizontal position gain (1/s^2)."""
    k_d: float = 2.0
    """Horizontal velocity gain (1/s)."""
    k_pz: float = 4.0
    """Altitude gain (1/s^2)."""
    k_dz: float = 4.0
    """Vertical velocity gain (1/s)."""
    k_theta: float = 25.0
    """Roll gain (1/s^2)."""
    k_omega: float = 8.0
    """Roll-rate gain (1/s)."""
    max_tilt: float = 0.8
    """Bound on the roll target (rad)."""
    hold: str = "continuous"

    def __call__(self, x) -> np.ndarray:
        y, vy, z, vz, th, om = x
        w1, w2 = (0.0, 0.0) if self.wind is None else np.asarray(self.wind(np.array([[z]])))[0]
        ay = -self.k_p * (y - self.target[0]) - self.k_d * vy
        az = -self.k_pz * (z - self.target[1]) - self.k_dz * vz
        fy, fz = ay - w1, az + self.a_g - w2
        fz = max(fz, 0.5)
        th_ref = float(np.clip(np.arctan2(-fy, fz), -self.max_tilt, self.max_tilt))
        # vertical priority: the thrust that gives fz at the current tilt, faded out when
        # the vehicle is far from its roll target
        u1 = fz / max(np.cos(th), 0.3) * max(np.cos(th - th_ref), 0.0)
        u2 = -self.k_theta * (th - th_ref) - self.k_omega * om
        lo, hi = self.input_box.lo, self.input_box.hi
        return np.array([np.clip(u1, lo[0], hi[0]), np.clip(u2, lo[1], hi[1])])


def make_safety(system: System, h: float, input_box: Box, safe: Box, wind=None):
    """The built-in safety controller of ``system``."""
    if system.name == "car":
        return Brake(h, input_box)
    if system.name == "quadrotor":
        c = safe.center
        return QuadReturn(np.array([c[0], c[2]]), input_box, system.params.a_g, wind)
    raise ValueError(f"no built-in safety controller for system {system.name!r}")
