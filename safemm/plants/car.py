"""The MuJoCo car on an icy road (paper section V-A, time-rescaled units).

The controller's model is the kinematic bicycle with ``v' = (1 - g(X, Y)) a`` (eq. (15)).
For the plant to honour that the lost share is a function of position only, the drive is
not a Coulomb-saturated wheel torque: it is a traction controller that, every physics step,

1. reads the friction ``mu`` of the road patch under the reference point (the patch geom
   found from the scene's ``ice_grid`` description, its friction read from the model, so
   editing ``model.geom_friction`` changes the physics and the truth together),
2. computes the car's effective mass ``M_eff = qdot' M qdot`` along the no-slip motion of
   the current steering angle (``qdot`` the joint velocities of unit speed ``v``: chassis
   translation along ``psi + beta``, yaw rate ``sin(beta) / l_r`` (eq. (13)), rolling wheels),
3. sets the force of each wheel's drive, along the wheel's heading, to
   ``F_i = s_i a (mu / mu_dry) M_eff / k_i`` with ``k_i`` the wheel's speed per unit ``v`` and
   ``s_i`` its static load share (0.3 per front wheel, 0.2 per rear wheel: ``l_r / L``
   and ``l_f / L`` split over two wheels).

The drive's power is then ``sum_i F_i k_i v = (1 - g) a M_eff v``, so on the no-slip motion
``v' = (1 - g) a`` exactly; tyre contacts (elliptic cones, patch friction) supply the
lateral grip, so the heading and lateral motion follow the bicycle only as well as the
tyres hold and the steering servos track. That mismatch is measured, not assumed
(:mod:`safemm.plants.mismatch`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from safemm.plants.base import StepOutcome, check_input, check_state, steps_per_control
from safemm.plants.mjcommon import (
    FrameRenderer,
    _mujoco,
    actuator_id,
    body_id,
    joint_address,
    load_model,
    warning_count,
)
from safemm.plants.truths import _as_points
from safemm.systems import KinematicBicycle, make_system

__all__ = ["CarPlant", "ackermann"]

WHEELS = ("fl", "fr", "rl", "rr")
"""Wheel suffixes: front left, front right, rear left, rear right."""

LOAD_SHARE = {"fl": 0.3, "fr": 0.3, "rl": 0.2, "rr": 0.2}
"""Static load share of each wheel, ``l_r / L`` front and ``l_f / L`` rear, halved."""

SETTLE_S = 0.3
"""Duration of the settling run that finds the resting heave at construction (s)."""


def ackermann(delta, wheel_y, wheelbase):
    """Steering angle of a front wheel at lateral offset ``wheel_y`` for bicycle angle
    ``delta``: both wheels then turn about the rear axle's instantaneous centre.

    ``tan(delta_i) = L tan(delta) / (L - y_i tan(delta))``.
    """
    t = np.tan(delta)
    return np.arctan2(wheelbase * t, wheelbase - wheel_y * t)


def _inverse_ackermann(delta_i, wheel_y, wheelbase):
    """Bicycle angle that yields wheel angle ``delta_i`` at offset ``wheel_y``."""
    t = np.tan(delta_i)
    return np.arctan2(wheelbase * t, wheelbase + wheel_y * t)


class CarPlant:
    """MuJoCo car (``models/scene_icy_road.xml``), state ``(X, Y, psi, v)``.

    ``X, Y`` is the position of the bicycle's reference point (``l_r`` ahead of the rear
    axle), ``psi`` the yaw, ``v`` the signed speed of the reference point (positive when
    it moves forward along the heading). The system is the kinematic bicycle with
    ``a_max = 6`` m/s^2 (time rescaled by ``k = 10``).

    The observation after a step is ``g = 1 - v' / a`` with ``v'`` the acceleration over
    the last ``obs_window`` seconds of the step (see :mod:`safemm.plants.mismatch` for the
    choice), at ``z = (X, Y)`` of the step end. There is none when ``|a| < 1e-3 a_max``,
    when a tyre slides sideways faster than ``slip_tol`` or when the drive is still
    recovering speed (correction above ``track_tol |a|``) in the window: a sliding car's
    acceleration is not the lost share.

    Parameters
    ----------
    h : float
        Control step (s); a whole number of physics steps.
    scene : str or Path
        MJCF scene (a name inside ``models/`` or a path).
    physics_dt : float, optional
        Physics time step (s); the scene's ``timestep`` (1 ms) when None.
    render_size : tuple of int
        ``(width, height)`` of :meth:`render` frames.
    obs_window : float
        Length of the window at the step end over which ``v'`` is measured (s); a whole
        number of physics steps, at most ``h``.
    speed_gain : float
        Gain of the drive's speed tracking (1/s): the drive adds
        ``speed_gain (v_ref - v)`` (saturated at ``a_max``) to the acceleration it delivers,
        ``v_ref`` the bicycle's speed ``v(t0) + int (1 - g) a`` of eq. (15) since the step
        start. It recovers the speed lost when a steering change redirects the chassis
        (the bicycle redirects its velocity instantly, a car with mass cannot).
    slip_tol : float
        Largest lateral tyre slip speed (m/s) in the observation window for which the
        observation is kept; a sliding car's acceleration is not the lost share.
    track_tol : float
        Largest speed-tracking correction, relative to ``|a|``, in the observation window
        for which the observation is kept.
    """

    def __init__(
        self,
        h: float = 0.5,
        *,
        scene: str | Path = "scene_icy_road.xml",
        physics_dt: float | None = None,
        render_size: tuple[int, int] = (480, 360),
        obs_window: float = 0.02,
        speed_gain: float = 20.0,
        slip_tol: float = 0.02,
        track_tol: float = 0.005,
    ) -> None:
        mujoco = _mujoco()
        self.system: KinematicBicycle = make_system("car", a_max=6.0)
        self.scene = scene
        self.model = load_model(scene)
        if physics_dt is not None:
            self.model.opt.timestep = float(physics_dt)
        self.dt = float(self.model.opt.timestep)
        self.h = float(h)
        self.substeps = steps_per_control(self.h, self.dt)
        if not (0 < obs_window <= self.h):
            raise ValueError(f"obs_window must be in (0, h={self.h}], got {obs_window!r}")
        self.obs_steps = steps_per_control(obs_window, self.dt)
        m = self.model
        self._q = {j: joint_address(m, j, scene) for j in ("X", "Y", "heave", "psi")}
        self._steer = {w: joint_address(m, f"steer_{w}", scene) for w in ("fl", "fr")}
        self._spin = {w: joint_address(m, f"spin_{w}", scene) for w in WHEELS}
        self._steer_act = {w: actuator_id(m, f"steer_{w}", scene) for w in ("fl", "fr")}
        self._drive_act = {w: actuator_id(m, f"drive_{w}", scene) for w in WHEELS}
        # wheel geometry from the model (chassis frame)
        self._wheel_xy = {}
        for w in WHEELS:
            parent = f"steer_{w}" if w in ("fl", "fr") else f"wheel_{w}"
            self._wheel_xy[w] = np.array(m.body_pos[body_id(m, parent, scene)][:2], float)
        self._radius = float(m.geom_size[self._geom_id(f"tyre_{WHEELS[0]}")][0])
        p = self.system.params
        self.wheelbase = p.l_f + p.l_r
        self._read_grid()
        self.data = mujoco.MjData(m)
        self._unit_qvel = np.zeros(m.nv)
        self._mq = np.zeros(m.nv)
        self._renderer = FrameRenderer(m, "track", render_size)
        self._a = 0.0
        self._v_ref = 0.0
        self.slip_tol, self.track_tol = float(slip_tol), float(track_tol)
        self._correction = 0.0
        self.speed_gain = float(speed_gain)
        if not (np.isfinite(self.speed_gain) and self.speed_gain >= 0):
            raise ValueError(f"speed_gain must be >= 0 (1/s), got {speed_gain!r}")
        self.rest_heave = self._settle()
        self.state = np.zeros(self.system.n)
        self.reset(np.zeros(self.system.n))

    # -- scene ------------------------------------------------------------------------------
    def _geom_id(self, name: str) -> int:
        mujoco = _mujoco()
        i = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if i < 0:
            raise ValueError(f"scene {self.scene} has no geom named {name!r}")
        return int(i)

    def _read_grid(self) -> None:
        mujoco = _mujoco()
        m = self.model
        k = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, "ice_grid")
        if k < 0:
            raise ValueError(f"scene {self.scene} has no custom numeric 'ice_grid'")
        adr, size = m.numeric_adr[k], m.numeric_size[k]
        if size != 6:
            raise ValueError(f"scene {self.scene}: 'ice_grid' must hold 6 numbers, has {size}")
        x0, y0, s, nx, ny, mu_dry = m.numeric_data[adr : adr + 6]
        self.grid = (float(x0), float(y0), float(s), int(nx), int(ny))
        self.mu_dry = float(mu_dry)
        ids = np.empty((int(nx), int(ny)), dtype=int)
        for i in range(int(nx)):
            for j in range(int(ny)):
                ids[i, j] = self._geom_id(f"ice_{i}_{j}")
        self._patch_ids = ids

    # -- ground truth -----------------------------------------------------------------------
    def patch_at(self, z) -> np.ndarray:
        """Geom ids of the road patches under ``z`` (..., 2); -1 on the dry shoulders."""
        z = _as_points(z, 2, "CarPlant.patch_at")
        x0, y0, s, nx, ny = self.grid
        i = np.floor((z[..., 0] - x0) / s).astype(int)
        j = np.floor((z[..., 1] - y0) / s).astype(int)
        inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        ids = self._patch_ids[np.clip(i, 0, nx - 1), np.clip(j, 0, ny - 1)]
        return np.where(inside, ids, -1)

    def truth(self, z) -> np.ndarray:
        """Share of acceleration lost at ``z`` (..., 2) -> (..., 1): ``1 - mu / mu_dry`` of
        the patch under ``z`` (0 on the dry shoulders)."""
        ids = self.patch_at(z)
        mu = np.where(ids >= 0, self.model.geom_friction[np.maximum(ids, 0), 0], self.mu_dry)
        return (1.0 - mu / self.mu_dry)[..., None]

    def observe_at(self, z) -> np.ndarray:
        """What a measurement at ``z`` (2,) gives (1,): the patch's lost share."""
        return self.truth(np.asarray(z, float).reshape(2)).reshape(1)

    # -- kinematics ------------------------------------------------------------------------
    def _steering(self) -> tuple[float, dict[str, float]]:
        """Bicycle angle implied by the two front wheels and each wheel's angle."""
        q = self.data.qpos
        angles = {w: float(q[self._steer[w][0]]) for w in ("fl", "fr")}
        est = [_inverse_ackermann(angles[w], self._wheel_xy[w][1], self.wheelbase) for w in angles]
        angles.update(rl=0.0, rr=0.0)
        return 0.5 * (est[0] + est[1]), angles

    def _read(self) -> np.ndarray:
        q, v = self.data.qpos, self.data.qvel
        (qx, dx), (qy, dy), (qp, _) = self._q["X"], self._q["Y"], self._q["psi"]
        psi = float(q[qp])
        vx, vy = v[dx], v[dy]
        speed = np.hypot(vx, vy)
        sign = 1.0 if vx * np.cos(psi) + vy * np.sin(psi) >= 0 else -1.0
        return np.array([q[qx], q[qy], psi, sign * speed])

    def _no_slip_qvel(self, psi: float, delta: float, angles: dict[str, float], v: float = 1.0):
        """Joint velocities of the rigid no-slip motion at speed ``v``, and each wheel's
        speed per unit ``v`` along its heading (eq. (13))."""
        beta = float(self.system.slip(delta))
        r = np.sin(beta) / self.system.params.l_r
        qd = self._unit_qvel
        qd[:] = 0.0
        qd[self._q["X"][1]] = np.cos(psi + beta)
        qd[self._q["Y"][1]] = np.sin(psi + beta)
        qd[self._q["psi"][1]] = r
        k = {}
        for w in WHEELS:
            x, y = self._wheel_xy[w]
            vel = np.array([np.cos(beta) - r * y, np.sin(beta) + r * x])
            k[w] = float(vel @ np.array([np.cos(angles[w]), np.sin(angles[w])]))
            qd[self._spin[w][1]] = k[w] / self._radius
        return qd * v, k

    def _tyre_slip(self) -> float:
        """Largest lateral slip speed of a tyre, ``|v_i . n_i|`` with ``n_i`` normal to the
        wheel's heading in the road plane (m/s)."""
        v = self.data.qvel
        psi = float(self.data.qpos[self._q["psi"][0]])
        vx, vy, r = v[self._q["X"][1]], v[self._q["Y"][1]], v[self._q["psi"][1]]
        _, angles = self._steering()
        c, s = np.cos(psi), np.sin(psi)
        worst = 0.0
        for w in WHEELS:
            x, y = self._wheel_xy[w]
            px, py = c * x - s * y, s * x + c * y
            wx, wy = vx - r * py, vy + r * px
            heading = psi + angles[w]
            worst = max(worst, abs(-np.sin(heading) * wx + np.cos(heading) * wy))
        return worst

    def _set_drive(self) -> None:
        """Drive forces of the traction controller for the current state (module doc)."""
        mujoco = _mujoco()
        x = self._read()
        delta, angles = self._steering()
        qd, k = self._no_slip_qvel(x[2], delta, angles)
        mujoco.mj_mulM(self.model, self.data, self._mq, qd)
        m_eff = float(qd @ self._mq)
        share = 1.0 - float(self.truth(x[:2])[0])
        a_max = self.system.params.a_max
        correction = np.clip(self.speed_gain * (self._v_ref - x[3]), -a_max, a_max)
        self._correction = float(correction)
        accel = self._a * share + correction
        for w in WHEELS:
            self.data.ctrl[self._drive_act[w]] = LOAD_SHARE[w] * accel * m_eff / k[w]
        # the speed the bicycle would reach, eq. (15), integrated with the physics step
        self._v_ref += self._a * share * self.dt

    # -- simulation ------------------------------------------------------------------------
    def _settle(self) -> float:
        """Resting heave of the car on the road, found by dropping it at rest."""
        mujoco = _mujoco()
        mujoco.mj_resetData(self.model, self.data)
        for _ in range(round(SETTLE_S / self.dt)):
            mujoco.mj_step(self.model, self.data)
        return float(self.data.qpos[self._q["heave"][0]])

    def reset(self, x0) -> np.ndarray:
        """Place the car at ``x0 = (X, Y, psi, v)`` with straight wheels rolling at ``v``."""
        mujoco = _mujoco()
        x0 = check_state(self.system, x0)
        mujoco.mj_resetData(self.model, self.data)
        q = self.data.qpos
        q[self._q["X"][0]], q[self._q["Y"][0]] = x0[0], x0[1]
        q[self._q["psi"][0]], q[self._q["heave"][0]] = x0[2], self.rest_heave
        angles = dict.fromkeys(WHEELS, 0.0)
        qd, _ = self._no_slip_qvel(x0[2], 0.0, angles, v=x0[3])
        self.data.qvel[:] = qd
        self._a = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.state = self._read()
        return self.state.copy()

    def step(self, u) -> StepOutcome:
        """Hold ``u = (a, delta)`` for ``h``; the path holds every physics step."""
        mujoco = _mujoco()
        u = check_input(self.system, u)
        self._a = float(u[0])
        self._v_ref = float(self._read()[3])
        for w in ("fl", "fr"):
            self.data.ctrl[self._steer_act[w]] = ackermann(
                u[1], self._wheel_xy[w][1], self.wheelbase
            )
        path = np.empty((self.substeps + 1, self.system.n))
        path[0] = self._read()
        gripped = True
        for k in range(self.substeps):
            self._set_drive()
            if k >= self.substeps - self.obs_steps:
                # the observation window: tyres gripping and the speed tracked
                tracked = abs(self._correction) <= self.track_tol * abs(self._a)
                gripped = gripped and tracked and self._tyre_slip() <= self.slip_tol
            mujoco.mj_step(self.model, self.data)
            path[k + 1] = self._read()
        x = path[-1].copy()
        self.state = x
        t = self.dt * np.arange(self.substeps + 1)
        z_obs, w_obs = None, None
        gripped = gripped and self._tyre_slip() <= self.slip_tol
        if gripped and abs(self._a) >= 1e-3 * self.system.params.a_max:
            vdot = (path[-1, 3] - path[-1 - self.obs_steps, 3]) / (self.obs_steps * self.dt)
            z_obs, w_obs = x[:2].copy(), np.array([1.0 - vdot / self._a])
        return StepOutcome(x=x.copy(), path=path, path_t=t, z_obs=z_obs, w_obs=w_obs)

    @property
    def warnings(self) -> int:
        """Total of MuJoCo's warning counters since the last reset."""
        return warning_count(self.data)

    def render(self) -> np.ndarray:
        """RGB frame (H, W, 3) uint8 of the tracking camera."""
        return self._renderer.render(self.data)

    def close(self) -> None:
        """Release the renderer."""
        self._renderer.close()
