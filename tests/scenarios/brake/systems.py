"""Declared systems that can stop, run with ``[safety] controller = "auto-brake"``
(issue 21): the brake and its stopping certificate generated from ``f``
(:mod:`safemm.autobrake`, :mod:`safemm.settle`), on state layouts that are not the car's."""

import casadi as ca
import numpy as np

from safemm.declare import declare

skid = declare(
    "skid", states={"v": "m/s", "psi": "rad", "x": "m", "y": "m"},
    inputs={"a": "m/s^2", "kappa": "1/m"}, unknowns={"g": ("1", ("x",))},
    input_box=([-3.0, -0.5], [3.0, 0.5]),
    f=lambda x, u, w: [(1 - w[0]) * u[0] - 0.3 * x[0], x[0] * u[1],
                       x[0] * ca.cos(x[1]), x[0] * ca.sin(x[1])],
    planes=(("x", "y"), ("x", "v")),
)
"""A skid-steered cart laid out (v, psi, x, y): speed first, then heading and position.
Its drive loses a share g(x) of its push on slippery ground (the unknown), and its turn
rate is the speed times the commanded curvature, so at rest nothing moves whatever g."""

puck = declare(
    "puck", states={"x": "m", "y": "m", "vx": "m/s", "vy": "m/s"},
    inputs={"ax": "m/s^2", "ay": "m/s^2"}, unknowns={"g": ("1", ("x",))},
    input_box=([-2.0, -2.0], [2.0, 2.0]),
    f=lambda x, u, w: [x[2], x[3], (1 - w[0]) * u[0] - 0.2 * x[2] + 0.3 * x[3],
                       (1 - w[0]) * u[1] - 0.2 * x[3] - 0.3 * x[2]],
    planes=(("x", "y"), ("vx", "vy")),
)
"""A puck on a rotating table, laid out (x, y, vx, vy): drag and a Coriolis-like
coupling between the velocities, thrusters losing a share g(x) of their push."""


def ice(z):
    """The share of push lost (1): an icy patch around x = 2 m."""
    x = np.asarray(z, float)
    return 0.3 * np.exp(-((x - 2.0) ** 2) / 0.5)

sled = declare(
    "sled", states={"x": "m", "v": "m/s"}, inputs={"a": "m/s^2"},
    unknowns={"g": ("1", ("x",))}, input_box=([-3.0], [3.0]),
    f=lambda x, u, w: [x[1], ca.fmin(ca.fmax(u[0], -ca.fmax(2.0 * (1 - w[0]), 0.3)),
                                     ca.fmax(2.0 * (1 - w[0]), 0.3)) - 0.1 * x[1]],
)
"""A sled whose push is friction-limited: the drive saturates at a_max = max(2 (1 - g),
0.3) m/s^2, g(x) the grip lost on ice. At rest the saturation of 0 is 0, which casadi
does not simplify: the certificate proves it over each stopping region."""
