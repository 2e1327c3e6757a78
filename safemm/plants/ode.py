"""A plant that integrates the paper's exact equations (eqs. (13)-(15), (23))."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.integrate import solve_ivp

from safemm.plants.base import StepOutcome, check_input, check_state
from safemm.systems import System

__all__ = ["OdePlant", "measure_unknown", "ODE_POLICY_DT"]

ODE_POLICY_DT = 0.001
"""Period (s) at which the ODE quadrotor plant samples the safety feedback law (the
MuJoCo plants sample it every physics step); its certificate accounts for it."""


def measure_unknown(system: System, x, u, xdot, a_min: float = 1e-3):
    """Recover ``w = g(z)`` from a measured state derivative, as the learner sees it.

    Car: ``g = 1 - v' / a`` (eq. (15)); None when ``|a| < a_min * a_max``.
    Quadrotor: ``g1 = vy' + u1 sin(theta)``, ``g2 = vz' - u1 cos(theta) + a_g`` (eq. (23)).
    A declared system (:mod:`safemm.declare`, ``f`` affine in ``w``): the least-squares
    ``w`` of ``f0(x, u) + G(x, u) w = x'``; None where ``G`` is nearly singular.

    Parameters
    ----------
    system : System
        A built-in system (``"car"`` or ``"quadrotor"``) or a declared one.
    x : ndarray, shape (n,)
        State where the derivative was measured.
    u : ndarray, shape (m,)
        Applied control.
    xdot : ndarray, shape (n,)
        Measured state derivative (only the acceleration components are read).
    a_min : float
        Relative threshold on ``|a|`` below which the car's ``g`` is not measurable.

    Returns
    -------
    (z, w) : tuple of ndarray or (None, None)
        GP input (q,) and measured unknown (p,).
    """
    z = np.asarray(x, float)[list(system.gp_inputs)]
    if hasattr(system, "unknown_from_derivative"):
        # a declared system (safemm.declare): least squares on f = f0 + G w
        w = system.unknown_from_derivative(x, u, xdot)
        return (None, None) if w is None else (z, w)
    if system.name == "car":
        a = float(u[0])
        if abs(a) < a_min * system.params.a_max:
            return None, None
        return z, np.array([1.0 - xdot[3] / a])
    if system.name == "quadrotor":
        th, u1 = x[4], u[0]
        g1 = xdot[1] + u1 * np.sin(th)
        g2 = xdot[3] - u1 * np.cos(th) + system.params.a_g
        return z, np.array([g1, g2])
    raise ValueError(f"no observation model for system {system.name!r}")


class OdePlant:
    """The system's exact vector field with a known ground truth, integrated by
    ``scipy.integrate.solve_ivp`` (DOP853, ``rtol = 1e-10``, ``atol = 1e-12``).

    The observation after each step is the unknown function recovered from the exact state
    derivative at the step end (:func:`measure_unknown`), plus Gaussian noise of standard
    deviation ``obs_noise``.

    Parameters
    ----------
    system : System
        The model (``"car"``, ``"quadrotor"`` or a declared system).
    truth : callable
        Ground truth ``z (..., q) -> (..., p)`` of the unknown function.
    h : float
        Control step (s).
    path_points : int
        Number of rows of :attr:`StepOutcome.path` (>= 2).
    obs_noise : float
        Standard deviation of the observation noise (units of ``w``).
    seed : int or numpy.random.Generator, optional
        Seed of the observation noise.
    policy_dt : float
        Sample-and-hold period of a feedback law passed to :meth:`step` (s).
    """

    def __init__(
        self,
        system: System,
        truth: Callable[[np.ndarray], np.ndarray],
        h: float,
        *,
        path_points: int = 21,
        obs_noise: float = 0.0,
        seed=None,
        policy_dt: float = 0.01,
    ) -> None:
        if not callable(truth):
            raise TypeError(f"truth must be callable z (..., q) -> (..., p), got {truth!r}")
        if not (np.isfinite(h) and h > 0):
            raise ValueError(f"control step h must be positive and finite, got {h!r}")
        if int(path_points) < 2:
            raise ValueError(f"path_points must be >= 2, got {path_points!r}")
        if not (np.isfinite(obs_noise) and obs_noise >= 0):
            raise ValueError(f"obs_noise must be >= 0, got {obs_noise!r}")
        self.system, self.h = system, float(h)
        self._truth = truth
        self.path_points, self.obs_noise = int(path_points), float(obs_noise)
        if not (np.isfinite(policy_dt) and policy_dt > 0):
            raise ValueError(f"policy_dt must be positive, got {policy_dt!r}")
        self.policy_dt = float(policy_dt)
        self._rng = np.random.default_rng(seed)
        self._gp = list(system.gp_inputs)
        self.state = np.zeros(system.n)

    def truth(self, z) -> np.ndarray:
        """Ground truth at GP inputs ``z`` (..., q) -> (..., p)."""
        return np.asarray(self._truth(z), dtype=float)

    def observe_at(self, z) -> np.ndarray:
        """Truth at ``z`` (q,) plus the observation noise; shape (p,)."""
        w = self.truth(np.asarray(z, float)).reshape(self.system.p)
        return w + self.obs_noise * self._rng.standard_normal(self.system.p)

    def reset(self, x0) -> np.ndarray:
        """Set the state to ``x0`` (n,)."""
        self.state = check_state(self.system, x0).copy()
        return self.state.copy()

    def _rhs(self, u: np.ndarray):
        def rhs(_t, x):
            return self.system.f(x, u, self.truth(x[self._gp]))

        return rhs

    def step(self, u) -> StepOutcome:
        """Integrate ``x' = f(x, u, g(x))`` over one control step with ``u`` held, or with
        a feedback law ``u(x)`` (a callable) sampled and held every ``policy_dt``."""
        if callable(u):
            return self._step_policy(u)
        u = check_input(self.system, u)
        t = np.linspace(0.0, self.h, self.path_points)
        rhs = self._rhs(u)
        sol = solve_ivp(
            rhs, (0.0, self.h), self.state, method="DOP853", t_eval=t, rtol=1e-10, atol=1e-12
        )
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed on {self.system.name}: {sol.message}")
        path = sol.y.T.copy()
        self.state = path[-1].copy()
        z, w = measure_unknown(self.system, self.state, u, rhs(self.h, self.state))
        if w is not None and self.obs_noise > 0:
            w = w + self.obs_noise * self._rng.standard_normal(w.shape)
        return StepOutcome(x=self.state.copy(), path=path, path_t=t, z_obs=z, w_obs=w)

    def _step_policy(self, policy) -> StepOutcome:
        n_hold = max(1, int(round(self.h / self.policy_dt)))
        dt = self.h / n_hold
        per = max(2, -(-self.path_points // n_hold))
        ts, path = [0.0], [self.state.copy()]
        u = None
        for k in range(n_hold):
            u = check_input(self.system, policy(self.state))
            grid = np.linspace(0.0, dt, per)
            sol = solve_ivp(self._rhs(u), (0.0, dt), self.state, method="DOP853",
                            t_eval=grid, rtol=1e-10, atol=1e-12)
            if not sol.success:
                raise RuntimeError(f"solve_ivp failed on {self.system.name}: {sol.message}")
            ts.extend(k * dt + grid[1:])
            path.extend(sol.y.T[1:])
            self.state = sol.y[:, -1].copy()
        rhs = self._rhs(u)
        z, w = measure_unknown(self.system, self.state, u, rhs(self.h, self.state))
        if w is not None and self.obs_noise > 0:
            w = w + self.obs_noise * self._rng.standard_normal(w.shape)
        return StepOutcome(x=self.state.copy(), path=np.array(path), path_t=np.array(ts),
                           z_obs=z, w_obs=w)

    def render(self) -> None:
        """ODE plants have no camera."""
        return None

    def close(self) -> None:
        """Nothing to release."""
