"""Three declared systems the project had never seen (issue 21), each run with
``[safety] controller = "auto"`` and no hand-written law: ``drag_di.toml``,
``rover.toml``, ``gantry.toml``."""

import numpy as np

from safemm.declare import declare

drag_di = declare(
    "drag_di", states={"p": "m", "v": "m/s"}, inputs={"a": "m/s^2"},
    unknowns={"F": ("m/s^2", ("p",))}, input_box=([-2.0], [2.0]),
    f=lambda x, u, w: [x[1], u[0] - 0.8 * x[1] + w[0]],
)
"""A drag-damped double integrator pushed by an unknown force field F(p)."""

rover = declare(
    "rover", states={"vx": "m/s", "vy": "m/s", "x": "m", "y": "m"},
    inputs={"ax": "m/s^2", "ay": "m/s^2"}, unknowns={"k": ("m/s^2", ("x",))},
    input_box=([-2.0, -2.0], [2.0, 2.0]),
    f=lambda x, u, w: [u[0] - 0.5 * x[0], u[1] - 0.5 * x[1] + w[0], x[0], x[1]],
    planes=(("x", "y"), ("vx", "vy")),
)
"""An omnidirectional rover laid out (vx, vy, x, y) whose wheels slip sideways on ground
of unknown traction: a lateral acceleration k(x) that depends on where it drives."""

gantry = declare(
    "gantry", states={"x": "m", "z": "m", "vz": "m/s"}, inputs={"ux": "m/s", "az": "m/s^2"},
    unknowns={"g": ("m/s^2", ("x",))}, input_box=([-1.0, -2.0], [1.0, 2.0]),
    f=lambda x, u, w: [u[0], x[2], u[1] - 0.6 * x[2] + w[0]],
    planes=(("x", "z"), ("z", "vz")),
)
"""A gantry crane: a trolley driven at commanded speed along its rail (x' = ux) and a
hoisted load (z, vz) with drag, pushed vertically by an unknown force g(x) that varies
along the rail (a draught): three states."""


def force(z):
    """drag_di's truth: F(p) (m/s^2)."""
    p = np.asarray(z, float)
    return 0.3 * np.sin(1.5 * p) + 0.1 * p


def slip(z):
    """rover's truth: k(x) (m/s^2), a stretch of loose ground around x = 1 m."""
    x = np.asarray(z, float)
    return 0.25 * np.exp(-((x - 1.0) ** 2) / 2.0) - 0.05


def draught(z):
    """gantry's truth: g(x) (m/s^2)."""
    x = np.asarray(z, float)
    return -0.3 * np.tanh(x - 0.5)
