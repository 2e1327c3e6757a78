"""The MuJoCo boat crossing a river: the MuJoCo plant of the worked user system
:mod:`safemm.examples.boat`.

The hull (``models/boat.xml``, in ``models/scene_river.xml``) is a 40 kg body on two
slides, ``x`` downstream and ``y`` across the river, pushed by two thrust motors (N). The
water is not in the XML: every physics step the plant writes the hydrodynamic drag on the
velocity relative to the water and, through it, the current ``c(y)`` of its ground truth
to ``data.xfrc_applied`` (world frame, at the centre of mass)::

    F = -b (v - (c(y), 0))          b = hull_drag (N s/m, the scene's custom numeric)

so MuJoCo integrates ``m v' = m u + F``, the declared model ``v' = u - d (v - (c, 0))``
with ``d = b / m``. MuJoCo holds ``xfrc_applied`` over a step, so the force is evaluated at
the step's predicted midpoint (state advanced by half a step with the force at its start):
the midpoint rule keeps the quadrature second order, and with MuJoCo's RK4 the plant
follows the ODE to about 1e-5 per 0.5 s step (:mod:`safemm.plants.boat_mismatch`).

The observation is the current recovered from the measured acceleration at the step end
(the ``accel`` sensor after a forward pass with the force at the final state), by the
declared system's least squares (:func:`safemm.plants.ode.measure_unknown`), as the
quadrotor recovers its wind.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from safemm.plants.base import StepOutcome, check_input, check_state
from safemm.plants.mjcommon import MujocoPlant, _mujoco, actuator_id, body_id, joint_address
from safemm.plants.ode import measure_unknown

__all__ = ["BoatPlant", "mujoco_plant"]

JOINTS = ("x", "y")
"""Slide joints of the hull (downstream, across the river)."""
ACTUATORS = ("thrust_x", "thrust_y")
"""Thrust motors along ``x`` and ``y`` (N)."""
SENSORS = ("pos_x", "pos_y", "vel_x", "vel_y", "accel")
"""Sensors the plant reads at the step end: the state and the acceleration."""
STATES = ("x", "y", "vx", "vy")
"""State names the plant needs of its system."""
INPUTS = ("ax", "ay")
"""Input names the plant needs of its system."""


def _boat_example():
    from safemm.examples import boat

    return boat


class BoatPlant(MujocoPlant):
    """MuJoCo boat (``models/scene_river.xml``) in a river current, state ``(x, y, vx,
    vy)`` (m, m, m/s, m/s), inputs the thrust accelerations ``(ax, ay)`` (m/s^2).

    Parameters
    ----------
    h : float
        Control step (s); a whole number of physics steps.
    system : DeclaredSystem, optional
        The declared boat (:data:`safemm.examples.boat.boat` when None): states
        ``(x, y, vx, vy)``, inputs ``(ax, ay)``, one unknown function of ``y``; its input box
        times the hull's mass must lie inside the motors' ``ctrlrange``.
    current : callable, optional
        Ground truth ``z (..., 1) -> c (..., 1)``: the current along ``x`` (m/s) at
        distance ``z`` from the south bank (m); :func:`safemm.examples.boat.river_current`
        when None.
    scene : str or Path
        MJCF scene (a name inside ``models/`` or a path); a missing file raises
        ``FileNotFoundError`` naming it.
    physics_dt : float, optional
        Physics step (s); the scene's ``timestep`` (:data:`safemm.examples.boat.PHYSICS_DT`,
        10 ms) when None. The safety law is sampled every physics step.
    render_size : tuple of int
        ``(width, height)`` of :meth:`render` frames.

    Raises
    ------
    ValueError
        A system with other states, inputs or unknowns, a scene without the named joints,
        motors, sensors, body or ``hull_drag``, or motors too weak for the input box.
    TypeError
        A ``current`` that is not callable.

    Warns
    -----
    UserWarning
        When the scene's ``hull_drag / mass`` differs from the declared system's
        ``params.drag``.
    """

    def __init__(
        self,
        h: float = 0.5,
        *,
        system=None,
        current: Callable[[np.ndarray], np.ndarray] | None = None,
        scene: str | Path = "scene_river.xml",
        physics_dt: float | None = None,
        render_size: tuple[int, int] = (480, 360),
    ) -> None:
        example = _boat_example()
        self.system = example.boat if system is None else system
        _check_system(self.system)
        self.current = example.river_current if current is None else current
        if not callable(self.current):
            raise TypeError(f"current must be callable z (..., 1) -> c (..., 1), got {self.current!r}")
        super().__init__(scene, h, physics_dt, render_size)
        m = self.model
        self._qadr = [joint_address(m, j, scene) for j in JOINTS]
        self._body = body_id(m, "boat", scene)
        self._act = [actuator_id(m, a, scene) for a in ACTUATORS]
        self._sensor = {s: _sensor_slice(m, s, scene) for s in SENSORS}
        self.mass = float(m.body_subtreemass[self._body])
        self.hull_drag = _numeric(m, "hull_drag", scene)
        self.drag = self.hull_drag / self.mass
        """Drag per unit mass ``d`` (1/s)."""
        self._check_motors()
        declared = getattr(getattr(self.system, "params", None), "drag", None)
        if declared is not None and abs(float(declared) - self.drag) > 1e-9 * max(1.0, self.drag):
            warnings.warn(
                f"scene {scene}: hull_drag / mass = {self.drag:g} 1/s differs from the declared "
                f"system's drag {float(declared):g} 1/s; the plant departs from the model by that "
                "much (measure it with python -m safemm.plants.boat_mismatch and set residual)",
                UserWarning, stacklevel=2,
            )
        self._make_data()
        self.state = np.zeros(self.system.n)
        self.reset(np.zeros(self.system.n))

    def _check_motors(self) -> None:
        need = self.mass * np.maximum(np.abs(self.system.input_box.lo), np.abs(self.system.input_box.hi))
        for i, a in enumerate(self._act):
            gear = float(self.model.actuator_gear[a, 0])
            lo, hi = (float(v) for v in self.model.actuator_ctrlrange[a])
            if gear != 1.0 or not self.model.actuator_ctrllimited[a] or min(-lo, hi) < need[i] - 1e-9:
                raise ValueError(
                    f"scene {self.scene}: motor {ACTUATORS[i]!r} (gear {gear:g}, ctrlrange "
                    f"[{lo:g}, {hi:g}] N) cannot deliver mass * |{INPUTS[i]}| = {need[i]:g} N of "
                    "the input box; it needs gear 1 and a ctrlrange at least that wide"
                )

    # -- ground truth ---------------------------------------------------------------------
    def truth(self, z) -> np.ndarray:
        """Current ``c`` (m/s) at distances ``z`` (..., 1) from the south bank (m)."""
        return np.asarray(self.current(z), dtype=float)

    def observe_at(self, z) -> np.ndarray:
        """The current a measurement at ``y = z`` (1,) gives (1,): the plant's current."""
        return self.truth(np.asarray(z, float).reshape(1, 1)).reshape(1)

    # -- state ----------------------------------------------------------------------------
    def _read(self) -> np.ndarray:
        (qx, dx), (qy, dy) = self._qadr
        q, v = self.data.qpos, self.data.qvel
        return np.array([q[qx], q[qy], v[dx], v[dy]])

    def _sensed(self, name: str) -> np.ndarray:
        return self.data.sensordata[self._sensor[name]].copy()

    def reset(self, x0) -> np.ndarray:
        """Place the boat at ``x0 = (x, y, vx, vy)``."""
        mujoco = _mujoco()
        x0 = check_state(self.system, x0)
        mujoco.mj_resetData(self.model, self.data)
        (qx, dx), (qy, dy) = self._qadr
        self.data.qpos[[qx, qy]] = x0[:2]
        self.data.qvel[[dx, dy]] = x0[2:]
        self._apply_water(x0, np.zeros(2), midpoint=False)
        mujoco.mj_forward(self.model, self.data)
        self.state = self._read()
        return self.state.copy()

    def _water_force(self, y: float, v: np.ndarray) -> np.ndarray:
        c = float(self.truth(np.array([[y]])).reshape(-1)[0])
        return -self.hull_drag * (v - np.array([c, 0.0]))

    def _apply_water(self, x: np.ndarray, u: np.ndarray, midpoint: bool = True) -> None:
        """Write the water's force on the hull to ``xfrc_applied``: at the state ``x``, or
        at the midpoint of the coming physics step under the thrust ``u`` (m/s^2)."""
        y, v = float(x[1]), np.asarray(x[2:], float)
        force = self._water_force(y, v)
        if midpoint:
            half = 0.5 * self.dt
            a0 = u + force / self.mass
            force = self._water_force(y + half * v[1] + 0.5 * half * half * a0[1], v + half * a0)
        self.data.xfrc_applied[self._body] = 0.0
        self.data.xfrc_applied[self._body, :2] = force

    def step(self, u) -> StepOutcome:
        """Hold ``u = (ax, ay)`` for ``h``, or apply a feedback law ``u(x)`` (a callable,
        the safety controller with ``hold = "continuous"``) sampled at every physics step;
        returns the path at every physics step."""
        mujoco = _mujoco()
        policy = u if callable(u) else None
        u = check_input(self.system, policy(self._read()) if policy else u)
        path = np.empty((self.substeps + 1, self.system.n))
        path[0] = self._read()
        for k in range(self.substeps):
            if policy is not None and k:
                u = check_input(self.system, policy(path[k]))
            self.data.ctrl[self._act] = self.mass * u
            self._apply_water(path[k], u)
            mujoco.mj_step(self.model, self.data)
            path[k + 1] = self._read()
        # the measurement at the step end: the sensors after a forward pass with the
        # water's force at the final state
        self._apply_water(path[-1], u, midpoint=False)
        mujoco.mj_forward(self.model, self.data)
        x = np.concatenate([self._sensed("pos_x"), self._sensed("pos_y"),
                            self._sensed("vel_x"), self._sensed("vel_y")])
        acc = self._sensed("accel")[:2]
        xdot = np.array([x[2], x[3], acc[0], acc[1]])
        z_obs, w_obs = measure_unknown(self.system, x, u, xdot)
        self.state = x
        t = self.dt * np.arange(self.substeps + 1)
        return StepOutcome(x=x.copy(), path=path, path_t=t, z_obs=z_obs, w_obs=w_obs)


def _check_system(system) -> None:
    """The plant drives a boat: states (x, y, vx, vy), inputs (ax, ay), one unknown of y."""
    states = tuple(getattr(system, "state_names", ()))
    inputs = tuple(getattr(system, "input_names", ()))
    gp = tuple(getattr(system, "gp_inputs", ()))
    if states != STATES or inputs != INPUTS or getattr(system, "p", None) != 1 or gp != (1,):
        raise ValueError(
            f"the MuJoCo boat drives a system with states {STATES}, inputs {INPUTS} and one "
            f"unknown function of y; {getattr(system, 'name', system)!r} has states {states}, "
            f"inputs {inputs}, {getattr(system, 'p', '?')} unknown(s) of states {gp}"
        )


def _sensor_slice(model, name: str, scene) -> slice:
    mujoco = _mujoco()
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
    if i < 0:
        raise ValueError(f"scene {scene} has no sensor named {name!r}")
    adr, dim = int(model.sensor_adr[i]), int(model.sensor_dim[i])
    return slice(adr, adr + dim)


def _numeric(model, name: str, scene) -> float:
    mujoco = _mujoco()
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if i < 0 or model.numeric_size[i] < 1:
        raise ValueError(f"scene {scene} has no custom numeric {name!r}")
    value = float(model.numeric_data[model.numeric_adr[i]])
    if not (np.isfinite(value) and value >= 0):
        raise ValueError(f"scene {scene}: custom numeric {name!r} must be >= 0, got {value!r}")
    return value


def mujoco_plant(system, *, h: float, truth=None, scene=None, physics_dt=None, **kw) -> BoatPlant:
    """The MuJoCo plant of the declared boat (the factory
    :func:`safemm.plants.make_plant` finds for a declared system named ``"boat"``).

    Parameters
    ----------
    system : DeclaredSystem
        The declared boat.
    h : float
        Control step (s).
    truth : callable, optional
        The current ``c(y)`` (:class:`BoatPlant`'s ``current``).
    scene : str or Path, optional
        MJCF scene; ``scene_river.xml`` when None.
    physics_dt : float, optional
        Physics step (s); the scene's when None.
    **kw
        Other :class:`BoatPlant` options (``render_size``).
    """
    extra = {} if scene is None else {"scene": scene}
    return BoatPlant(h, system=system, current=truth, physics_dt=physics_dt, **extra, **kw)
