"""A boat crossing a river: the worked example of a user system (``docs/user_systems.md``,
"The worked example: a boat with a hand-written law").

The river flows along ``x`` (downstream, m); ``y`` (m) is the distance from the south
bank, which the boat leaves from a pier to reach a dock near the north bank at
``y = width``. The current ``c(y)`` (m/s, along ``x``) is unknown: slow at the banks,
fastest mid-river. The boat is fully actuated (azimuth thrusters: the inputs are the
thrust accelerations along ``x`` and ``y``) and the water drags it linearly on its
velocity *relative to the water*::

    x'  = vx                     y'  = vy
    vx' = ax - d (vx - c(y))     vy' = ay - d vy

so the current reaches the boat only through the drag, ``d c(y)`` (m/s^2). The scenario
learns ``c`` with the GP as a function of ``y`` alone (``unknowns={"c": ("m/s",
("y",))}``), the ODE plant recovers it from the measured acceleration (``f`` is affine in
``c``), and the MuJoCo plant (:mod:`safemm.plants.boat`) applies the same drag and
current as a force on the hull through ``xfrc_applied``.

Everything a scenario names lives here:

``boat``
    The system, declared with casadi (:func:`declare_boat`): names, units, the input box,
    the state that feeds the unknown function, the planes plots draw.
``river_current``
    The ground truth ``z (k, 1) -> c (k, 1)`` of the ODE and MuJoCo plants.
``station_keeping``
    The safety controller's factory ``f(system, scenario, gp)``: a :class:`StationKeeping`
    law at the pier, fed forward with the GP's mean current there, certified by
    :mod:`safemm.certify` through the law protocol of :mod:`safemm.safety`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from safemm.box import Box
from safemm.declare import DeclaredSystem, declare
from safemm.interval import NUMPY_OPS

__all__ = [
    "BoatParams",
    "StationKeeping",
    "boat",
    "declare_boat",
    "river_current",
    "station_keeping",
    "PARAMS",
    "PHYSICS_DT",
    "ODE_SAMPLE_DT",
]

PHYSICS_DT = 0.01
"""Physics step of the MuJoCo boat (s); its plant samples the safety law every step."""
ODE_SAMPLE_DT = 0.01
"""Period at which the ODE plant samples and holds the safety law (s)."""


@dataclass(frozen=True)
class BoatParams:
    """The boat and its river (``models/README.md`` says where the numbers come from)."""

    drag: float = 0.5
    """Linear drag per unit mass ``d`` on the velocity relative to the water (1/s): a
    40 kg hull with 20 N s/m of drag."""
    a_max: float = 1.5
    """Largest thrust acceleration along each axis (m/s^2): 60 N per axis on 40 kg."""
    mass: float = 40.0
    """Mass of the boat (kg); the MuJoCo plant's hull (the ODE plant works per unit mass)."""
    width: float = 10.0
    """Width of the river, bank to bank (m)."""
    c_max: float = 1.0
    """Current mid-river (m/s), the ground truth's peak."""


PARAMS = BoatParams()
"""The parameters of the shipped boat."""


def declare_boat(params: BoatParams = PARAMS) -> DeclaredSystem:
    """The boat of the module docstring, declared with casadi."""
    d = params.drag

    def f(x, u, w):
        # x = (x, y, vx, vy), u = (ax, ay), w = (c,)
        return [x[2], x[3], u[0] - d * (x[2] - w[0]), u[1] - d * x[3]]

    return declare(
        "boat",
        states={"x": "m", "y": "m", "vx": "m/s", "vy": "m/s"},
        inputs={"ax": "m/s^2", "ay": "m/s^2"},
        unknowns={"c": ("m/s", ("y",))},  # the current, a function of the distance to the bank
        input_box=([-params.a_max, -params.a_max], [params.a_max, params.a_max]),
        f=f,
        params=params,
        planes=(("x", "y"), ("vx", "vy")),
    )


boat = declare_boat()
"""The shipped boat (``system = "safemm.examples.boat:boat"``)."""


def river_current(z, params: BoatParams = PARAMS) -> np.ndarray:
    """The ground truth: ``c(y) = c_max 4 s (1 - s)``, ``s = y / width`` clipped to
    ``[0, 1]`` (a parabolic profile, still water at the banks), plus a slow swirl
    ``0.15 c_max sin(3 pi s)``.

    Parameters
    ----------
    z : array_like, shape (..., 1)
        Distance from the south bank ``y`` (m).

    Returns
    -------
    ndarray, shape (..., 1)
        Current along ``x`` (m/s).
    """
    y = np.asarray(z, float)
    s = np.clip(y / params.width, 0.0, 1.0)
    return params.c_max * (4.0 * s * (1.0 - s) + 0.15 * np.sin(3.0 * np.pi * s))


@dataclass(frozen=True)
class StationKeeping:
    """Station keeping at ``target``, built to be certified (law protocol of
    :mod:`safemm.safety`).

    In the error coordinates ``e1 = x - x_r``, ``e2 = vx + p1 e1``, ``e3 = y - y_r``,
    ``e4 = vy + p3 e3`` the law

        ax = -d c_ff + (d - p1 - p2) vx - p1 p2 e1
        ay = (d - p3 - p4) vy - p3 p4 e3

    makes the closed loop ``e1' = -p1 e1 + e2``, ``e2' = -p2 e2 + d (c - c_ff)``,
    ``e3' = -p3 e3 + e4``, ``e4' = -p4 e4``: upper bidiagonal with positive couplings,
    so its box embedding contracts (Metzler and Hurwitz) for any band of the current
    ``c`` around the feed-forward ``c_ff``. Far from the target the position errors
    saturate (``span tanh(e / span)``) and each input saturates smoothly inside ``U``
    (``soft_clip`` to ``share`` of ``a_max``), so the law never leaves ``U``.

    The first pole of each axis is at most the drag, ``p1, p3 <= d``, so that the return
    from far away certifies too. Where the position term saturates (``tanh`` slope ``s``)
    the error dynamics become ``e1' = -p1 e1 + e2``,
    ``e2' = p1 p2 (1 - s) e1 - p2 e2``: still Metzler, neutral at worst
    (``det = p1 p2 s >= 0``). Where the input saturates (``soft_clip`` slope ``k -> 0``)
    only the drag is left, ``vx' = const - d vx + d c``, and in the same coordinates
    ``e2' = (d - p1) p1 e1 + (p1 - d) e2``: the diagonal ``p1 - d`` makes the box
    embedding expand unless ``p1 <= d``. With the earlier ``p1 = 0.8`` (``> d = 0.5``)
    every return from 3 m downstream of the pier was lost that way (its tube's width in
    ``vx`` grew without bound once the input saturated); with ``p1 = 0.4`` it certifies.
    """

    target: tuple[float, float]
    """Station point ``(x_r, y_r)`` (m)."""
    input_box: Box
    """``U`` (m/s^2)."""
    drag: float
    """``d`` of the boat (1/s)."""
    c_ff: float = 0.0
    """Current feed-forward (m/s): the GP mean at ``y_r`` when the run starts."""
    poles: tuple[float, float, float, float] = (0.4, 1.0, 0.4, 1.0)
    """``p1, p2`` of the ``x`` and ``p3, p4`` of the ``y`` error dynamics (1/s); ``p1`` and
    ``p3`` at most the drag (class docstring)."""
    span: float = 2.0
    """Position error beyond which the position terms saturate (m)."""
    share: float = 0.98
    """Share of ``a_max`` the law may use; exact up to 80 % of it (``soft_clip``)."""
    sample_dt: float = ODE_SAMPLE_DT
    """Period at which the plant samples and holds the law (s); the certificate
    accounts for it."""
    hold: str = "continuous"
    """A feedback law the plant samples every ``sample_dt``."""
    state_scale: tuple[float, ...] = field(default=(1.0, 1.0, 1.0, 1.0))
    """Typical size of each state (m, m, m/s, m/s): shapes the certified invariant box."""

    def __post_init__(self) -> None:
        if len(self.poles) != 4 or not all(np.isfinite(p) and p > 0 for p in self.poles):
            raise ValueError(f"StationKeeping.poles must be four positive numbers, got {self.poles!r}")
        for name in ("drag", "span", "share", "sample_dt"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"StationKeeping.{name} must be positive and finite, got {v!r}")
        if self.share > 1:
            raise ValueError(f"StationKeeping.share must lie in (0, 1], got {self.share!r}")
        need = self.drag * abs(self.c_ff)
        if need >= 0.8 * self._limits()[0]:
            raise ValueError(
                f"the feed-forward d c_ff = {need:g} m/s^2 leaves the law no authority: "
                f"it must stay below 80 % of {self._limits()[0]:g}"
            )

    def _limits(self) -> tuple[float, float]:
        lo, hi = self.input_box.lo, self.input_box.hi
        return (self.share * float(min(-lo[0], hi[0])), self.share * float(min(-lo[1], hi[1])))

    @property
    def equilibrium(self) -> np.ndarray:
        """The state the law holds under the feed-forward current: at rest at the target."""
        return np.array([self.target[0], self.target[1], 0.0, 0.0])

    @property
    def w_nominal(self) -> np.ndarray:
        """The current the law is designed around, ``(c_ff,)`` (m/s)."""
        return np.array([self.c_ff])

    def coordinates(self) -> np.ndarray:
        """``T`` of the error coordinates ``e = T (x - x_e)`` (``(4, 4)``)."""
        p1, _, p3, _ = self.poles
        return np.array([[1.0, 0.0, 0.0, 0.0], [p1, 0.0, 1.0, 0.0],
                         [0.0, 1.0, 0.0, 0.0], [0.0, p3, 0.0, 1.0]])

    def law(self, x, ops):
        """The inputs ``(ax, ay)`` on ``x = (x, y, vx, vy)`` (numbers, arrays or
        :class:`~safemm.interval.Dual`, evaluated with ``ops``)."""
        px, py, vx, vy = x
        p1, p2, p3, p4 = self.poles
        d, s = self.drag, self.span
        ex = ops.tanh((px - self.target[0]) * (1.0 / s)) * s
        ey = ops.tanh((py - self.target[1]) * (1.0 / s)) * s
        ax = vx * (d - p1 - p2) + ex * (-p1 * p2) - d * self.c_ff
        ay = vy * (d - p3 - p4) + ey * (-p3 * p4)
        lx, ly = self._limits()
        return ops.soft_clip(ax, lx, 0.8 * lx), ops.soft_clip(ay, ly, 0.8 * ly)

    def closed_loop(self, x, w, ops):
        """``x' = f(x, pi(x), w)`` of :func:`declare_boat` under this law."""
        _, _, vx, vy = x
        ax, ay = self.law(x, ops)
        d = self.drag
        return [vx, vy, ax + vx * (-d) + w[0] * d, ay + vy * (-d)]

    def __call__(self, x) -> np.ndarray:
        ax, ay = self.law(list(np.asarray(x, float)), NUMPY_OPS)
        return np.array([float(ax), float(ay)])


def station_keeping(system, scenario, gp) -> StationKeeping:
    """The safety controller's factory (``[safety] controller =
    "safemm.examples.boat:station_keeping"``).

    Holds station at ``scenario.safety.target`` (``(x, y)``, m; default the start's
    position), fed forward with the GP's mean current there when the run starts (the law
    certified is the law applied, for the whole run). It samples the law every physics
    step on the MuJoCo plant (``scenario.physics_dt``, default :data:`PHYSICS_DT`),
    every :data:`ODE_SAMPLE_DT` on the ODE plant.
    """
    target = scenario.safety.target or tuple(scenario.x0[:2])
    c_ff = float(gp.predict(np.array([[target[1]]]))[0][0, 0])
    dt = (scenario.physics_dt or PHYSICS_DT) if scenario.plant == "mujoco" else ODE_SAMPLE_DT
    return StationKeeping((float(target[0]), float(target[1])), scenario.input_box,
                          system.params.drag, c_ff, sample_dt=dt)
