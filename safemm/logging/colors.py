"""One colour scheme for every view of a run: the rerun scene and plots, the 3-D MuJoCo
view, and Foxglove.

Every colour is an ``(r, g, b)`` tuple of ints in ``0..255``; :func:`rgba` and
:func:`rgba_float` add an alpha channel (Foxglove and MuJoCo take floats in ``[0, 1]``).

The set colours are those of the MuJoCo scenes' marker geoms (``models/scene_wind.xml``,
``safemm/plants/icy_road.py``: safe green, goal yellow, unsafe red), so that the camera
frames, the 3-D view and the 2-D plots agree. A colour has one meaning everywhere: blue
is always the explore plan, never a GP curve; orange is always the fallback.

:data:`PALETTE` keys
--------------------
``safe``
    The safe set ``X_safe`` (and the box the safety controller returns to).
``goal``
    The goal set ``X_goal``.
``unsafe``
    The unsafe boxes (obstacles, pillars).
``plan``
    The current plan's certified boxes when its mode has no colour of its own (the
    explore plan's colour, :data:`MODE_COLORS`).
``plan_goal``, ``plan_explore``, ``plan_fallback``
    The plan's boxes coloured by the mode of Algorithm 1 (:data:`MODE_COLORS`); the goal
    plan's is a darker shade of ``goal`` so that its outlines read on white.
``reached``
    The box the sound rollout predicts for the next state, which the plant must reach
    (containment).
``vehicle``
    The plant's current state (marker, heading arrow) and the flown path.
``gp_mean``, ``gp_band``
    The GP posterior mean and the band ``mean +- beta sd``.
``bound``
    The certified bounds of the unknown function on the boxes the plan used.
``truth``
    The true unknown function (known in simulation only).
``obs``
    The GP's observations.
``ref``, ``ref_strong``
    Reference lines in the time series (dark background): ``h / 2`` and ``h`` on the
    planning time.
``axis``, ``grid``
    Axes and ticks, and the light grid lines, drawn in the 2-D views (white background).
"""

from __future__ import annotations

__all__ = ["PALETTE", "MODE_COLORS", "SIGNAL_COLORS", "signal_color", "rgba", "rgba_float"]

RGB = tuple[int, int, int]

PALETTE: dict[str, RGB] = {
    "safe": (51, 175, 51),
    "goal": (230, 200, 25),
    "unsafe": (190, 45, 45),
    "plan": (31, 119, 180),
    "plan_goal": (185, 140, 0),
    "plan_explore": (31, 119, 180),
    "plan_fallback": (255, 127, 14),
    "reached": (20, 20, 20),
    "vehicle": (60, 60, 60),
    "gp_mean": (118, 60, 170),
    "gp_band": (190, 165, 220),
    "bound": (23, 160, 175),
    "truth": (220, 60, 150),
    "obs": (0, 0, 0),
    "ref": (150, 150, 150),
    "ref_strong": (235, 235, 235),
    "axis": (90, 90, 90),
    "grid": (225, 225, 225),
}
"""The scheme: one RGB per meaning (see the module docstring)."""

MODE_COLORS: dict[str, RGB] = {
    "goal": PALETTE["plan_goal"],
    "explore": PALETTE["plan_explore"],
    "fallback": PALETTE["plan_fallback"],
}
"""RGB of each mode's plan boxes (goal dark yellow, explore blue, fallback orange)."""

SIGNAL_COLORS: dict[str, RGB] = {
    # car: X, Y, psi, v; inputs a, delta
    "X": (31, 119, 180),
    "Y": (214, 39, 40),
    "psi": (44, 160, 44),
    "v": (148, 103, 189),
    "a": (255, 127, 14),
    "delta": (23, 190, 207),
    # quadrotor: y, vy, z, vz, theta, omega; inputs u1, u2
    "y": (31, 119, 180),
    "vy": (23, 190, 207),
    "z": (214, 39, 40),
    "vz": (227, 119, 194),
    "theta": (44, 160, 44),
    "omega": (188, 189, 34),
    "u1": (255, 127, 14),
    "u2": (140, 86, 75),
}
"""Colour of each state and input signal in the time series (distinct within a system;
a position and its velocity share a hue family)."""

_CYCLE: tuple[RGB, ...] = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40),
                           (148, 103, 189), (140, 86, 75), (227, 119, 194), (127, 127, 127),
                           (188, 189, 34), (23, 190, 207))


def signal_color(name: str, index: int = 0) -> RGB:
    """Colour of the signal ``name``: :data:`SIGNAL_COLORS` if it is there, else entry
    ``index`` of a ten-colour cycle (for signals of other systems)."""
    if not isinstance(name, str):
        raise TypeError(f"a signal name must be a string, got {type(name).__name__}: {name!r}")
    return SIGNAL_COLORS.get(name, _CYCLE[int(index) % len(_CYCLE)])


def rgba(rgb: RGB, alpha: int = 255) -> tuple[int, int, int, int]:
    """``rgb`` with ``alpha`` (``0..255``) appended."""
    if not 0 <= int(alpha) <= 255:
        raise ValueError(f"alpha must be in 0..255, got {alpha!r}")
    return (int(rgb[0]), int(rgb[1]), int(rgb[2]), int(alpha))


def rgba_float(rgb: RGB, alpha: float = 1.0) -> tuple[float, float, float, float]:
    """``rgb`` as floats in ``[0, 1]`` with ``alpha`` (``[0, 1]``) appended (Foxglove
    ``Color``, MuJoCo ``rgba``)."""
    if not 0.0 <= float(alpha) <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha!r}")
    return (rgb[0] / 255.0, rgb[1] / 255.0, rgb[2] / 255.0, float(alpha))
