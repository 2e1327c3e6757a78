"""The step vocabulary shared by every plant: :class:`StepOutcome` and :class:`Plant`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from safemm.box import as_vector
from safemm.systems import System

__all__ = ["StepOutcome", "Plant", "check_input", "check_state", "steps_per_control"]


@dataclass(frozen=True)
class StepOutcome:
    """What one control step of a plant returns."""

    x: np.ndarray
    """State at ``t + h`` in the system's coordinates, shape (n,)."""
    path: np.ndarray
    """States on the plant's own fine time grid over ``[t, t + h]``, shape (M, n); the
    first row is the start state, the last row is ``x``."""
    path_t: np.ndarray
    """Times of the rows of ``path`` relative to the step start (s), shape (M,)."""
    z_obs: np.ndarray | None
    """GP input of the observation, shape (q,) (car ``(X, Y)``, quadrotor ``(z,)``); None
    when the unknown function could not be measured on this step."""
    w_obs: np.ndarray | None
    """Measured value of the unknown function at ``z_obs``, shape (p,); None with
    ``z_obs``."""


@runtime_checkable
class Plant(Protocol):
    """A simulated plant the closed loop drives one control step at a time."""

    system: System
    h: float
    state: np.ndarray

    def reset(self, x0) -> np.ndarray:
        """Put the plant in state ``x0`` (n,) and return the state."""
        ...

    def step(self, u) -> StepOutcome:
        """Hold ``u`` (m,) constant for ``h`` seconds."""
        ...

    def truth(self, z) -> np.ndarray:
        """Ground-truth unknown function at GP inputs ``z`` (..., q) -> (..., p)."""
        ...

    def observe_at(self, z) -> np.ndarray:
        """What a measurement of the unknown function at GP input ``z`` (q,) gives (p,)."""
        ...

    def render(self) -> np.ndarray | None:
        """RGB frame (H, W, 3) uint8 of a tracking camera, None when there is none."""
        ...

    def close(self) -> None:
        """Release resources (renderer, model)."""
        ...


def check_input(system: System, u) -> np.ndarray:
    """Validate a control ``u`` against ``system.input_box``.

    Raises
    ------
    ValueError
        If ``u`` has the wrong size, holds NaN or infinity, or leaves the input box; the
        message names the input components and values.
    """
    raw = np.array(u, dtype=float).reshape(-1) if np.ndim(u) <= 1 else None
    if raw is None or raw.shape[0] != system.m:
        raise ValueError(
            f"control u must be a vector of {system.m} components {system.input_names}, "
            f"got {u!r}"
        )
    nan = np.flatnonzero(np.isnan(raw))
    if nan.size:
        parts = ", ".join(f"{system.input_names[i]}=nan" for i in nan)
        raise ValueError(f"control of {system.name} has NaN: {parts}")
    u = as_vector(raw, "control u", system.m)
    box = system.input_box
    bad = np.flatnonzero(~np.isfinite(u) | (u < box.lo) | (u > box.hi))
    if bad.size:
        parts = ", ".join(
            f"{system.input_names[i]}={u[i]!r} not in [{box.lo[i]:g}, {box.hi[i]:g}]" for i in bad
        )
        raise ValueError(f"control outside the input box of {system.name}: {parts}")
    return u


def check_state(system: System, x) -> np.ndarray:
    """Validate a state ``x`` (n,): finite, right size; raises ValueError naming it."""
    x = as_vector(x, "state x0", system.n)
    bad = np.flatnonzero(~np.isfinite(x))
    if bad.size:
        parts = ", ".join(f"{system.state_names[i]}={x[i]!r}" for i in bad)
        raise ValueError(f"state of {system.name} must be finite: {parts}")
    return x


def steps_per_control(h: float, dt: float) -> int:
    """Number of physics steps of length ``dt`` in a control step ``h``.

    Raises
    ------
    ValueError
        If ``h`` or ``dt`` is not positive, or ``h`` is not a whole number of ``dt``.
    """
    if not (np.isfinite(h) and h > 0):
        raise ValueError(f"control step h must be positive and finite, got {h!r}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"physics step must be positive and finite, got {dt!r}")
    k = round(h / dt)
    if k < 1 or abs(k * dt - h) > 1e-9 * max(h, 1.0):
        raise ValueError(
            f"control step h={h!r} s is not a whole number of physics steps of {dt!r} s "
            f"(h / dt = {h / dt!r})"
        )
    return int(k)
