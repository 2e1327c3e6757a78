"""The MuJoCo planar quadrotor in an altitude-dependent wind (paper section V-B)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from safemm.plants.base import StepOutcome, check_input, check_state
from safemm.plants.mjcommon import (
    MujocoPlant,
    _mujoco,
    actuator_id,
    body_id,
    joint_address,
)
from safemm.plants.ode import measure_unknown
from safemm.plants.truths import ReferenceWind
from safemm.systems import PlanarQuadrotor, make_system

__all__ = ["QuadrotorPlant"]

JOINTS = ("y", "z", "theta")
"""Joint names the plant reads (slide y, slide z, roll hinge)."""


class QuadrotorPlant(MujocoPlant):
    """MuJoCo planar quadrotor (``models/scene_wind.xml``) pushed by a known wind.

    Each physics step the wind force ``mass * (g1(z), g2(z))`` is written to
    ``data.xfrc_applied`` (world frame, at the centre of mass). The wind is sampled at the
    predicted mid-step altitude ``z + vz dt / 2`` (midpoint rule), which keeps the
    quadrature of the altitude-dependent force second order in ``dt`` like the rest of the
    RK4 step. The observation is the wind recovered from the accelerations at the step end
    (``data.qacc`` of a forward pass at the final state, with the wind at the final
    altitude), eq. (23).

    Parameters
    ----------
    h : float
        Control step (s); a whole number of physics steps.
    wind : callable
        Ground truth ``z (..., 1) -> (g1, g2) (..., 2)`` in m/s^2.
    scene : str or Path
        MJCF scene (a name inside ``models/`` or a path).
    physics_dt : float, optional
        Physics time step (s); the scene's ``timestep`` (1 ms) when None.
    render_size : tuple of int
        ``(width, height)`` of :meth:`render` frames.
    """

    def __init__(
        self,
        h: float = 0.2,
        *,
        wind: Callable[[np.ndarray], np.ndarray] | None = None,
        scene: str | Path = "scene_wind.xml",
        physics_dt: float | None = None,
        render_size: tuple[int, int] = (480, 360),
    ) -> None:
        self.system: PlanarQuadrotor = make_system("quadrotor")
        self.wind = ReferenceWind() if wind is None else wind
        if not callable(self.wind):
            raise TypeError(f"wind must be callable z -> (g1, g2), got {self.wind!r}")
        super().__init__(scene, h, physics_dt, render_size)
        self._qadr = [joint_address(self.model, j, scene) for j in JOINTS]
        self._body = body_id(self.model, "quadrotor", scene)
        self._act = [actuator_id(self.model, a, scene) for a in ("u1", "u2")]
        self.mass = float(self.model.body_subtreemass[self._body])
        self._make_data()
        self.state = np.zeros(self.system.n)
        self.reset(np.zeros(self.system.n))

    # -- ground truth ---------------------------------------------------------------------
    def truth(self, z) -> np.ndarray:
        """Wind ``(g1, g2)`` at altitudes ``z`` (..., 1) -> (..., 2)."""
        return np.asarray(self.wind(z), dtype=float)

    def observe_at(self, z) -> np.ndarray:
        """The wind a hover measurement at altitude ``z`` (1,) gives (2,): the plant's wind."""
        return self.truth(np.asarray(z, float).reshape(1)).reshape(2)

    # -- state ----------------------------------------------------------------------------
    def _read(self) -> np.ndarray:
        (qy, dy), (qz, dz), (qt, dt_) = self._qadr
        q, v = self.data.qpos, self.data.qvel
        return np.array([q[qy], v[dy], q[qz], v[dz], q[qt], v[dt_]])

    def reset(self, x0) -> np.ndarray:
        """Place the quadrotor at ``x0 = (y, vy, z, vz, theta, omega)``."""
        mujoco = _mujoco()
        x0 = check_state(self.system, x0)
        mujoco.mj_resetData(self.model, self.data)
        (qy, dy), (qz, dz), (qt, dt_) = self._qadr
        self.data.qpos[[qy, qz, qt]] = x0[[0, 2, 4]]
        self.data.qvel[[dy, dz, dt_]] = x0[[1, 3, 5]]
        mujoco.mj_forward(self.model, self.data)
        self.state = self._read()
        return self.state.copy()

    def _apply_wind(self, z: float) -> None:
        g = self.truth(np.array([z])).reshape(2)
        self.data.xfrc_applied[self._body] = 0.0
        self.data.xfrc_applied[self._body, 1:3] = self.mass * g

    def step(self, u) -> StepOutcome:
        """Hold ``u = (u1, u2)`` for ``h``, or apply a feedback law ``u(x)`` (a callable,
        e.g. the safety controller) at every physics step; returns the path at every
        physics step."""
        mujoco = _mujoco()
        policy = u if callable(u) else None
        u = check_input(self.system, policy(self._read()) if policy else u)
        self.data.ctrl[self._act] = u
        qz, dz = self._qadr[1]
        path = np.empty((self.substeps + 1, self.system.n))
        path[0] = self._read()
        for k in range(self.substeps):
            if policy is not None and k:
                u = check_input(self.system, policy(path[k]))
                self.data.ctrl[self._act] = u
            z_mid = self.data.qpos[qz] + 0.5 * self.dt * self.data.qvel[dz]
            self._apply_wind(z_mid)
            mujoco.mj_step(self.model, self.data)
            path[k + 1] = self._read()
        x = path[-1].copy()
        # measured accelerations at the step end, wind at the final altitude (eq. (23))
        self._apply_wind(x[2])
        mujoco.mj_forward(self.model, self.data)
        (_, dy), (_, dz), (_, dt_) = self._qadr
        acc = self.data.qacc
        xdot = np.array([x[1], acc[dy], x[3], acc[dz], x[5], acc[dt_]])
        z_obs, w_obs = measure_unknown(self.system, x, u, xdot)
        self.state = x
        t = self.dt * np.arange(self.substeps + 1)
        return StepOutcome(x=x.copy(), path=path, path_t=t, z_obs=z_obs, w_obs=w_obs)

