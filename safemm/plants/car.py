"""The MuJoCo car on an icy road (paper section V-A, time-rescaled units).

The controller's model is the kinematic bicycle (eqs. (13)-(15)): no lateral slip at either
axle, the reference point's velocity at the slip angle ``beta(delta)`` to the heading, and
``v' = (1 - g(X, Y)) a``. The bicycle turns its velocity the instant ``delta`` changes and
keeps its speed while doing so; a car with mass and finite tyre grip slides instead
(the tyres-and-servo car of the previous revision departed by up to 2.8 m per 0.5 s step,
:mod:`safemm.plants.mismatch`). This plant realises the bicycle physically:

1. the tyre forces in the road plane are stiff velocity servos at the four wheel hubs
   (``hub_x_*``, ``hub_y_*``: force ``kv (target - hub velocity)`` along the chassis axes,
   integrated implicitly by ``implicitfast``). Their targets are the hubs' velocities of the
   rigid no-slip motion of the commanded steering angle at the speed ``v_ref``: the lateral
   part is the no-slip constraint of both axles (infinite cornering stiffness, our
   modelling choice: the model assumes no lateral slip), the longitudinal part is the
   traction controller;
2. ``v_ref`` is the bicycle's speed, ``v_ref' = (1 - g) a`` with ``g = 1 - mu / mu_dry`` of the
   road patch under the reference point (eq. (15)): every physics step the plant reads the
   patch's friction from the model (``ice_grid`` locates it), so editing
   ``model.geom_friction`` changes the physics and the truth together, and the lost share
   depends on position only;
3. the front wheels are steered by deadbeat position servos (about one physics step); the
   four tyres roll on the road patches and carry the car's weight.

Nothing is placed: the state evolves by MuJoCo's integration of these forces, contacts and
joints. The remaining mismatch (first-order position integration, the servos' residual of
1.3 % per physics step) is measured by :mod:`safemm.plants.mismatch`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from safemm.plants.base import StepOutcome, check_input, check_state, steps_per_control
from safemm.plants.mjcommon import (
    MujocoPlant,
    _mujoco,
    actuator_id,
    body_id,
    joint_address,
)
from safemm.plants.truths import _as_points
from safemm.systems import KinematicBicycle, make_system

__all__ = ["CarPlant", "ackermann"]

WHEELS = ("fl", "fr", "rl", "rr")
"""Wheel suffixes: front left, front right, rear left, rear right."""

LOAD_SHARE = {"fl": 0.3, "fr": 0.3, "rl": 0.2, "rr": 0.2}
"""Static load share of each wheel, ``l_r / L`` front and ``l_f / L`` rear, halved (used by
:func:`safemm.plants.mismatch.footprint_mix_error`)."""

SETTLE_S = 0.3
"""Duration of the settling run that finds the resting heave at construction (s)."""


def ackermann(delta, wheel_y, wheelbase):
    """Steering angle of a front wheel at lateral offset ``wheel_y`` for bicycle angle
    ``delta``: both wheels then turn about the rear axle's instantaneous centre.

    ``tan(delta_i) = L tan(delta) / (L - y_i tan(delta))``.
    """
    t = np.tan(delta)
    return np.arctan2(wheelbase * t, wheelbase - wheel_y * t)


class CarPlant(MujocoPlant):
    """MuJoCo car (``models/scene_icy_road.xml``), state ``(X, Y, psi, v)``.

    ``X, Y`` is the position of the bicycle's reference point (``l_r`` ahead of the rear
    axle), ``psi`` the yaw, ``v`` the signed speed of the reference point (positive when
    it moves forward along the heading). The system is the kinematic bicycle with
    ``a_max = 6`` m/s^2 (time rescaled by ``k = 10``).

    The observation after a step is ``g = 1 - v' / a`` with ``v'`` the measured acceleration
    over the last ``obs_window`` seconds of the step, at ``z`` the mean of the reference
    point's positions ``(X, Y)`` at the starts of the window's physics steps (where the
    traction law read the patch; within ``|v| dt`` of the step end for the default window
    of one physics step). There is none when ``|a| < 1e-3 a_max``, when a tyre slides sideways faster than
    ``slip_tol`` or when the speed's tracking error changes the measured acceleration by
    more than ``track_tol |a|`` in the window.

    Parameters
    ----------
    h : float
        Control step (s); a whole number of physics steps.
    scene : str or Path
        MJCF scene (a name inside ``models/`` or a path).
    physics_dt : float, optional
        Physics time step (s); the scene's ``timestep`` (1 ms) when None. The steering
        servos' ``kp`` is set to ``kv / physics_dt`` (deadbeat at any step).
    render_size : tuple of int
        ``(width, height)`` of :meth:`render` frames.
    obs_window : float, optional
        Length of the window at the step end over which ``v'`` is measured (s); a whole
        number of physics steps, at most ``h``; one physics step when None. With the
        servos' residual of 0.16 % per physics step no averaging is needed, and a longer
        window mixes the patches the car crosses in it (up to 0.03 apart).
    slip_tol : float
        Largest lateral tyre slip speed (m/s) in the observation window for which the
        observation is kept; a sliding car's acceleration is not the lost share.
    track_tol : float
        Largest change of the speed's tracking error ``v - v_ref`` over the observation
        window, divided by the window and ``|a|`` (1), for which the observation is kept:
        it bounds the error it adds to the observed ``g``.
    """

    def __init__(
        self,
        h: float = 0.5,
        *,
        scene: str | Path = "scene_icy_road.xml",
        physics_dt: float | None = None,
        render_size: tuple[int, int] = (480, 360),
        obs_window: float | None = None,
        slip_tol: float = 0.02,
        track_tol: float = 0.005,
    ) -> None:
        self.system: KinematicBicycle = make_system("car", a_max=6.0)
        super().__init__(scene, h, physics_dt, render_size)
        if obs_window is None:
            obs_window = self.dt
        if not (0 < obs_window <= self.h):
            raise ValueError(f"obs_window must be in (0, h={self.h}], got {obs_window!r}")
        self.obs_steps = steps_per_control(obs_window, self.dt)
        for name, value in (("slip_tol", slip_tol), ("track_tol", track_tol)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        self.slip_tol, self.track_tol = float(slip_tol), float(track_tol)
        m = self.model
        self._q = {j: joint_address(m, j, scene) for j in ("X", "Y", "heave", "psi")}
        self._steer = {w: joint_address(m, f"steer_{w}", scene) for w in ("fl", "fr")}
        self._spin = {w: joint_address(m, f"spin_{w}", scene) for w in WHEELS}
        self._steer_act = {w: actuator_id(m, f"steer_{w}", scene) for w in ("fl", "fr")}
        # velocity servos whose targets scale with v_ref: hubs (x, y per wheel), then spins
        self._servo_act = np.array(
            [actuator_id(m, f"hub_{axis}_{w}", scene) for w in WHEELS for axis in "xy"]
            + [actuator_id(m, f"spin_{w}", scene) for w in WHEELS]
        )
        for i in self._steer_act.values():
            # deadbeat steering: kp = kv / dt (the kv part is implicit, eq. of the XML)
            kp = -m.actuator_biasprm[i, 2] / self.dt
            m.actuator_gainprm[i, 0], m.actuator_biasprm[i, 1] = kp, -kp
        # wheel geometry from the model (chassis frame)
        self._wheel_xy = {}
        for w in WHEELS:
            parent = f"steer_{w}" if w in ("fl", "fr") else f"wheel_{w}"
            self._wheel_xy[w] = np.array(m.body_pos[body_id(m, parent, scene)][:2], float)
        self._radius = float(m.geom_size[self._geom_id(f"tyre_{WHEELS[0]}")][0])
        p = self.system.params
        self.wheelbase = p.l_f + p.l_r
        self._read_grid()
        self._make_data()
        self._a = 0.0
        self._v_ref = 0.0
        self._unit_servo = np.zeros(len(self._servo_act))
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

    def _share_at(self, x: float, y: float) -> float:
        """``1 - g = mu / mu_dry`` of the patch under ``(x, y)``; scalar fast path of
        :meth:`truth` for the physics loop."""
        x0, y0, s, nx, ny = self.grid
        i, j = math.floor((x - x0) / s), math.floor((y - y0) / s)
        if 0 <= i < nx and 0 <= j < ny:
            return float(self.model.geom_friction[self._patch_ids[i, j], 0]) / self.mu_dry
        return 1.0

    def observe_at(self, z) -> np.ndarray:
        """What a measurement at ``z`` (2,) gives (1,): the patch's lost share."""
        return self.truth(np.asarray(z, float).reshape(2)).reshape(1)

    # -- kinematics ------------------------------------------------------------------------
    def _steering(self) -> dict[str, float]:
        """Each wheel's measured steering angle (rad)."""
        q = self.data.qpos
        angles = {w: float(q[self._steer[w][0]]) for w in ("fl", "fr")}
        angles.update(rl=0.0, rr=0.0)
        return angles

    def _read(self) -> np.ndarray:
        q, v = self.data.qpos, self.data.qvel
        (qx, dx), (qy, dy), (qp, _) = self._q["X"], self._q["Y"], self._q["psi"]
        psi = float(q[qp])
        vx, vy = v[dx], v[dy]
        speed = np.hypot(vx, vy)
        sign = 1.0 if vx * np.cos(psi) + vy * np.sin(psi) >= 0 else -1.0
        return np.array([q[qx], q[qy], psi, sign * speed])

    def _servo_targets(self, delta: float) -> np.ndarray:
        """Targets per unit speed of the velocity servos (``self._servo_act`` order) for the
        rigid no-slip motion of steering ``delta``: the reference point moves at ``beta``
        to the heading, the yaw rate is ``sin(beta) / l_r`` (eqs. (13)-(14)). First the
        chassis-frame hub velocities ``(x, y)`` per wheel, then the wheels' spin rates
        (their hub speed along the Ackermann heading over the radius) (12,)."""
        beta = float(self.system.slip(delta))
        r = np.sin(beta) / self.system.params.l_r
        hubs, spins = [], []
        for w in WHEELS:
            x, y = self._wheel_xy[w]
            vel = np.array([np.cos(beta) - r * y, np.sin(beta) + r * x])
            angle = ackermann(delta, y, self.wheelbase) if w in ("fl", "fr") else 0.0
            hubs += list(vel)
            spins.append(float(vel @ np.array([np.cos(angle), np.sin(angle)])) / self._radius)
        return np.array(hubs + spins)

    def _no_slip_qvel(self, psi: float, delta: float, v: float) -> np.ndarray:
        """Joint velocities of the rigid no-slip motion of steering ``delta`` at speed ``v``
        with the wheels rolling (eq. (13))."""
        beta = float(self.system.slip(delta))
        qd = np.zeros(self.model.nv)
        qd[self._q["X"][1]] = v * np.cos(psi + beta)
        qd[self._q["Y"][1]] = v * np.sin(psi + beta)
        qd[self._q["psi"][1]] = v * np.sin(beta) / self.system.params.l_r
        spins = self._servo_targets(delta)[2 * len(WHEELS) :]
        for k, w in enumerate(WHEELS):
            qd[self._spin[w][1]] = v * spins[k]
        return qd

    def _tyre_slip(self) -> float:
        """Largest lateral slip speed of a tyre, ``|v_i . n_i|`` with ``n_i`` normal to the
        wheel's measured heading in the road plane (m/s)."""
        v = self.data.qvel
        psi = float(self.data.qpos[self._q["psi"][0]])
        vx, vy, r = v[self._q["X"][1]], v[self._q["Y"][1]], v[self._q["psi"][1]]
        angles = self._steering()
        c, s = np.cos(psi), np.sin(psi)
        worst = 0.0
        for w in WHEELS:
            x, y = self._wheel_xy[w]
            px, py = c * x - s * y, s * x + c * y
            wx, wy = vx - r * py, vy + r * px
            heading = psi + angles[w]
            worst = max(worst, abs(-np.sin(heading) * wx + np.cos(heading) * wy))
        return worst

    def _set_tyres(self) -> None:
        """Hub velocity targets for the coming physics step: the no-slip motion at the
        bicycle's speed at the step's end, ``v_ref + (1 - g(X, Y)) a dt`` (eq. (15)), with
        ``g`` of the patch under the reference point now."""
        q = self.data.qpos
        share = self._share_at(float(q[self._q["X"][0]]), float(q[self._q["Y"][0]]))
        self._v_ref += self._a * share * self.dt
        self.data.ctrl[self._servo_act] = self._v_ref * self._unit_servo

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
        self.data.qvel[:] = self._no_slip_qvel(x0[2], 0.0, x0[3])
        self._a, self._v_ref = 0.0, float(x0[3])
        self._unit_servo = self._servo_targets(0.0)
        self.data.ctrl[self._servo_act] = self._v_ref * self._unit_servo
        mujoco.mj_forward(self.model, self.data)
        self.state = self._read()
        return self.state.copy()

    def step(self, u) -> StepOutcome:
        """Hold ``u = (a, delta)`` for ``h``; the path holds every physics step."""
        mujoco = _mujoco()
        u = check_input(self.system, u)
        self._a = float(u[0])
        self._v_ref = float(self._read()[3])
        self._unit_servo = self._servo_targets(float(u[1]))
        for w in ("fl", "fr"):
            self.data.ctrl[self._steer_act[w]] = ackermann(
                u[1], self._wheel_xy[w][1], self.wheelbase
            )
        path = np.empty((self.substeps + 1, self.system.n))
        path[0] = self._read()
        gripped = True
        track = np.empty(self.obs_steps + 1)
        window_start = self.substeps - self.obs_steps
        for k in range(self.substeps):
            self._set_tyres()
            mujoco.mj_step(self.model, self.data)
            path[k + 1] = self._read()
            if k + 1 >= window_start:
                # the observation window: tyres gripping and the speed tracked
                track[k + 1 - window_start] = path[k + 1, 3] - self._v_ref
                gripped = gripped and self._tyre_slip() <= self.slip_tol
        x = path[-1].copy()
        self.state = x
        t = self.dt * np.arange(self.substeps + 1)
        z_obs, w_obs = None, None
        drift = abs(track[-1] - track[0]) / (self.obs_steps * self.dt)
        tracked = drift <= self.track_tol * abs(self._a)
        if gripped and tracked and abs(self._a) >= 1e-3 * self.system.params.a_max:
            vdot = (path[-1, 3] - path[-1 - self.obs_steps, 3]) / (self.obs_steps * self.dt)
            z_obs = path[-1 - self.obs_steps : -1, :2].mean(axis=0)
            w_obs = np.array([1.0 - vdot / self._a])
        return StepOutcome(x=x.copy(), path=path, path_t=t, z_obs=z_obs, w_obs=w_obs)

