"""The two case-study systems, ``x' = f(x, u, w)`` with ``w = g(x)`` unknown (eq. (2)),
and their decomposition functions (section IV-A).

A system is a small object satisfying the :class:`System` protocol: dimensions, names and
units, the input box ``U``, which state components feed the unknown function (the GP's
inputs), the vector field ``f`` and a decomposition ``d`` with
``d(x, u, w, x, w) = f(x, u, w)`` that is non-decreasing in ``x_j`` (``j != i``) and ``w``
and non-increasing in ``x_hat`` and ``w_hat`` (conditions 1-4 of section IV-A).

Everything is vectorised: ``x`` has shape ``(..., n)``, ``u`` ``(..., m)``, ``w``
``(..., p)``, all broadcasting together.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from safemm.box import Box
from safemm.decomposition import d_cos, d_linear, d_mul, d_sin

__all__ = [
    "System",
    "CarParams",
    "QuadParams",
    "KinematicBicycle",
    "PlanarQuadrotor",
    "make_system",
    "SYSTEMS",
]


@runtime_checkable
class System(Protocol):
    """What the reachability, planning and logging code needs of a system.

    Attributes
    ----------
    name : str
        Short identifier (``"car"``, ``"quadrotor"``).
    state_names, state_units : tuple of str, length n
    input_names, input_units : tuple of str, length m
    disturbance_names : tuple of str, length p
        Names of the unknown function's outputs ``w = g(x)``.
    gp_inputs : tuple of int
        Indices of the state components that ``g`` depends on (the GP's inputs).
    input_box : Box
        The input constraint set ``U = [u_lo, u_hi]``.
    diagonal_free : bool
        True when the decomposition's corners bound ``f`` over the whole box:
        ``d(lo, u, w_lo, hi, w_hi) <= f(x, u, w) <= d(hi, u, w_hi, lo, w_lo)`` for every
        ``x`` in ``[lo, hi]`` and ``w`` in ``[w_lo, w_hi]``. It holds when no ``d_i``
        depends on ``x_i`` or ``x_hat_i``, directly or through ``w`` (the built-ins), and
        for the full-box inclusions of :mod:`safemm.declare` (whose ``f_i`` may depend on
        ``x_i``). The certified integrator of :mod:`safemm.reach` requires it.
    periodic : tuple of (int, float), optional
        ``(index, period)`` of the state components on which ``f`` is periodic (angles).
        The closed loop measures those components wrapped into ``[-period/2, period/2)``
        (:func:`safemm.loop.wrap_state`), so that a vehicle that turned over once more is
        where it was: inside the same safe and goal boxes. Boxes that constrain such a
        component (safe, goal, unsafe, terminal) are read in that chart (plus the few
        tenths a plan may move past its edge): an unsafe box on an angle must name its
        range there. A system without the attribute has none.
    """

    name: str
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    input_names: tuple[str, ...]
    input_units: tuple[str, ...]
    disturbance_names: tuple[str, ...]
    gp_inputs: tuple[int, ...]
    input_box: Box
    diagonal_free: bool

    @property
    def n(self) -> int: ...

    @property
    def m(self) -> int: ...

    @property
    def p(self) -> int: ...

    def f(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray: ...

    def d(
        self, x: np.ndarray, u: np.ndarray, w: np.ndarray, xh: np.ndarray, wh: np.ndarray
    ) -> np.ndarray: ...


class _Dims:
    """Dimension properties derived from the name tables."""

    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    disturbance_names: tuple[str, ...]

    @property
    def n(self) -> int:
        """State dimension."""
        return len(self.state_names)

    @property
    def m(self) -> int:
        """Input dimension."""
        return len(self.input_names)

    @property
    def p(self) -> int:
        """Dimension of the unknown function's output."""
        return len(self.disturbance_names)


# ---------------------------------------------------------------------------------------
# A. Kinematic bicycle on an icy road (eqs. (13)-(16))
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CarParams:
    """Parameters of the kinematic bicycle (paper section V-A)."""

    l_f: float = 2.2
    """Distance from the centre of mass to the front axle (m)."""
    l_r: float = 3.3
    """Distance from the centre of mass to the rear axle (m)."""
    a_max: float = 600.0
    """Bound on the commanded acceleration, ``|a| <= a_max`` (m/s^2)."""
    delta_max: float = np.pi / 3
    """Bound on the steering angle, ``|delta| <= delta_max`` (rad)."""

    def __post_init__(self) -> None:
        for name in ("l_f", "l_r", "a_max", "delta_max"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"CarParams.{name} must be positive and finite, got {value!r}")
        if self.delta_max >= np.pi / 2:
            raise ValueError(f"CarParams.delta_max must be below pi/2, got {self.delta_max!r}")


@dataclass(frozen=True)
class KinematicBicycle(_Dims):
    """Kinematic bicycle whose acceleration loses the share ``g(X, Y)`` on ice.

    ``X' = v cos(psi + beta)``, ``Y' = v sin(psi + beta)``, ``psi' = (v / l_r) sin(beta)``,
    ``v' = (1 - w) a`` with ``beta = atan(l_r / (l_f + l_r) tan(delta))`` (eqs. (13)-(15))
    and ``w = g(X, Y)``.

    ======  =====================================  ======
    name    meaning                                unit
    ======  =====================================  ======
    X       position along the road                m
    Y       lateral position                       m
    psi     heading                                rad
    v       speed of the centre of mass            m/s
    a       commanded acceleration (input)         m/s^2
    delta   front steering angle (input)           rad
    g       share of ``a`` lost on ice (unknown)   1
    ======  =====================================  ======
    """

    params: CarParams = field(default_factory=CarParams)
    name: str = "car"
    state_names: tuple[str, ...] = ("X", "Y", "psi", "v")
    state_units: tuple[str, ...] = ("m", "m", "rad", "m/s")
    input_names: tuple[str, ...] = ("a", "delta")
    input_units: tuple[str, ...] = ("m/s^2", "rad")
    disturbance_names: tuple[str, ...] = ("g",)
    gp_inputs: tuple[int, ...] = (0, 1)
    diagonal_free: bool = True
    periodic: tuple[tuple[int, float], ...] = ((2, 2 * np.pi),)
    """The heading ``psi`` (eq. (13) depends on it through ``cos`` and ``sin`` only)."""

    @property
    def input_box(self) -> Box:
        """``U = [(-a_max, -delta_max), (a_max, delta_max)]``."""
        p = self.params
        return Box([-p.a_max, -p.delta_max], [p.a_max, p.delta_max])

    def kernel(self) -> tuple[int, np.ndarray]:
        """Code and parameters of the compiled twin in :mod:`safemm._kernels`."""
        return 0, np.array([self.params.l_f, self.params.l_r])

    def slip(self, delta):
        """Slip angle ``beta(delta)`` of eq. (14) (rad)."""
        p = self.params
        return np.arctan(p.l_r / (p.l_f + p.l_r) * np.tan(delta))

    def f(self, x, u, w):
        """Vector field of eqs. (13)-(15); shapes ``(..., 4)``, ``(..., 2)``, ``(..., 1)``."""
        x, u, w = np.asarray(x, float), np.asarray(u, float), np.asarray(w, float)
        psi, v = x[..., 2], x[..., 3]
        a, beta = u[..., 0], self.slip(u[..., 1])
        out = [
            v * np.cos(psi + beta),
            v * np.sin(psi + beta),
            v / self.params.l_r * np.sin(beta),
            (1.0 - w[..., 0]) * a,
        ]
        return np.stack(np.broadcast_arrays(*out), axis=-1)

    def d(self, x, u, w, xh, wh):
        """Decomposition of eq. (16).

        ``d_X`` and ``d_Y`` are the product decomposition of ``v`` and the tight
        ``cos`` / ``sin`` decomposition of ``psi + beta``; ``d_psi`` is linear in ``v``
        with the known coefficient ``sin(beta) / l_r``; ``d_v`` is the product
        decomposition of ``(1 - w)`` and ``a``.
        """
        x, u, w = np.asarray(x, float), np.asarray(u, float), np.asarray(w, float)
        xh, wh = np.asarray(xh, float), np.asarray(wh, float)
        a, beta = u[..., 0], self.slip(u[..., 1])
        psi, v = x[..., 2] + beta, x[..., 3]
        psih, vh = xh[..., 2] + beta, xh[..., 3]
        d_x = d_mul((v, d_cos(psi, psih)), (vh, d_cos(psih, psi)))
        d_y = d_mul((v, d_sin(psi, psih)), (vh, d_sin(psih, psi)))
        d_psi = d_linear(np.sin(beta) / self.params.l_r, v, vh)
        d_v = d_mul((1.0 - wh[..., 0], a), (1.0 - w[..., 0], a))
        return np.stack(np.broadcast_arrays(d_x, d_y, d_psi, d_v), axis=-1)


# ---------------------------------------------------------------------------------------
# B. Planar quadrotor in wind (eqs. (23)-(24))
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class QuadParams:
    """Parameters of the planar quadrotor (paper section V-B); mass and roll inertia are
    normalised to 1."""

    a_g: float = 9.81
    """Gravitational acceleration (m/s^2)."""
    u1_max: float = 40.0
    """Bound on the mass-normalised thrust, ``|u1| <= u1_max`` (m/s^2)."""
    u2_max: float = 2.0 * np.pi
    """Bound on the roll angular acceleration, ``|u2| <= u2_max`` (rad/s^2)."""

    def __post_init__(self) -> None:
        for name in ("a_g", "u1_max", "u2_max"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"QuadParams.{name} must be positive and finite, got {value!r}")


@dataclass(frozen=True)
class PlanarQuadrotor(_Dims):
    """Planar quadrotor pushed by an altitude-dependent wind ``(g1(z), g2(z))``.

    ``vy' = -u1 sin(theta) + g1(z)``, ``vz' = u1 cos(theta) - a_g + g2(z)``,
    ``theta' = omega``, ``omega' = u2`` (eq. (23)).

    ======  ============================================  =======
    name    meaning                                       unit
    ======  ============================================  =======
    y       horizontal position                           m
    vy      horizontal speed                              m/s
    z       altitude                                      m
    vz      vertical speed                                m/s
    theta   roll angle                                    rad
    omega   roll rate                                     rad/s
    u1      thrust per unit mass along the body axis      m/s^2
    u2      roll angular acceleration                     rad/s^2
    g1      horizontal wind acceleration (unknown)        m/s^2
    g2      vertical wind acceleration (unknown)          m/s^2
    ======  ============================================  =======

    The thrust acts along the body axis ``(-sin theta, cos theta)``.
    """

    params: QuadParams = field(default_factory=QuadParams)
    name: str = "quadrotor"
    state_names: tuple[str, ...] = ("y", "vy", "z", "vz", "theta", "omega")
    state_units: tuple[str, ...] = ("m", "m/s", "m", "m/s", "rad", "rad/s")
    input_names: tuple[str, ...] = ("u1", "u2")
    input_units: tuple[str, ...] = ("m/s^2", "rad/s^2")
    disturbance_names: tuple[str, ...] = ("g1", "g2")
    gp_inputs: tuple[int, ...] = (2,)
    diagonal_free: bool = True
    periodic: tuple[tuple[int, float], ...] = ((4, 2 * np.pi),)
    """The roll ``theta`` (eq. (23) depends on it through ``cos`` and ``sin`` only)."""

    @property
    def input_box(self) -> Box:
        """``U = [(-u1_max, -u2_max), (u1_max, u2_max)]``."""
        p = self.params
        return Box([-p.u1_max, -p.u2_max], [p.u1_max, p.u2_max])

    def kernel(self) -> tuple[int, np.ndarray]:
        """Code and parameters of the compiled twin in :mod:`safemm._kernels`."""
        return 1, np.array([self.params.a_g])

    def f(self, x, u, w):
        """Vector field of eq. (23); shapes ``(..., 6)``, ``(..., 2)``, ``(..., 2)``."""
        x, u, w = np.asarray(x, float), np.asarray(u, float), np.asarray(w, float)
        vy, vz, th, om = x[..., 1], x[..., 3], x[..., 4], x[..., 5]
        u1, u2 = u[..., 0], u[..., 1]
        out = [
            vy,
            -u1 * np.sin(th) + w[..., 0],
            vz,
            u1 * np.cos(th) - self.params.a_g + w[..., 1],
            om,
            u2,
        ]
        return np.stack(np.broadcast_arrays(*out), axis=-1)

    def field(self, x, u, w, ops):
        """Eq. (23) on sequences of numbers, arrays or :class:`~safemm.interval.Dual`
        (``ops``: :data:`~safemm.interval.NUMPY_OPS` or :data:`~safemm.interval.DUAL_OPS`);
        the same formula as :meth:`f`, for inclusion functions."""
        _, vy, _, vz, th, om = x
        u1, u2 = u
        return [vy, -(u1 * ops.sin(th)) + w[0], vz, u1 * ops.cos(th) + (w[1] - self.params.a_g),
                om, u2]

    def d(self, x, u, w, xh, wh):
        """Decomposition of eq. (24)."""
        x, u, w = np.asarray(x, float), np.asarray(u, float), np.asarray(w, float)
        xh, wh = np.asarray(xh, float), np.asarray(wh, float)
        th, thh = x[..., 4], xh[..., 4]
        u1, u2 = u[..., 0], u[..., 1]
        d_vy = -d_mul((u1, d_sin(thh, th)), (u1, d_sin(th, thh))) + w[..., 0]
        d_vz = d_mul((u1, d_cos(th, thh)), (u1, d_cos(thh, th))) - self.params.a_g + w[..., 1]
        out = [x[..., 1], d_vy, x[..., 3], d_vz, x[..., 5], u2]
        return np.stack(np.broadcast_arrays(*out), axis=-1)


SYSTEMS = {"car": KinematicBicycle, "quadrotor": PlanarQuadrotor}


def make_system(name: str, **params) -> System:
    """Build a built-in system by name with optional parameter overrides.

    >>> make_system("car", a_max=6.0).input_box.hi[0]
    6.0
    """
    if name == "car":
        return KinematicBicycle(CarParams(**params))
    if name == "quadrotor":
        return PlanarQuadrotor(QuadParams(**params))
    raise ValueError(f"unknown system {name!r}; built-in systems: {sorted(SYSTEMS)}")
