"""What a closed-loop run reports, step by step: the vocabulary shared by the controller
(:mod:`safemm.loop`), the loggers (:mod:`safemm.logging`) and the replay.

All arrays are numpy float arrays in the system's coordinates and SI units (see the
system's ``state_names`` / ``state_units``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from safemm.box import Box

__all__ = ["MODES", "RunInfo", "GPSnapshot", "StepRecord", "RunLogger"]

MODES = ("goal", "explore", "fallback")
"""The three branches of Algorithm 1: a certified goal plan is executed (lines 3-6), an
explore plan is saved (lines 7-9), or the saved plan is shifted and the safety action
appended (line 11)."""


@dataclass(frozen=True)
class RunInfo:
    """Static description of a run, logged once at its start."""

    scenario: str
    """Scenario name."""
    plant: str
    """Plant kind, ``"mujoco"`` or ``"ode"``."""
    system: str
    """System name (``"car"``, ``"quadrotor"``)."""
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    input_names: tuple[str, ...]
    input_units: tuple[str, ...]
    disturbance_names: tuple[str, ...]
    gp_inputs: tuple[int, ...]
    """State indices that feed the unknown function."""
    h: float
    """Control step (s)."""
    horizon: int
    """Number of actions ``D`` in a plan."""
    substeps: int
    """Sub-intervals per control step."""
    safe: Box
    goal: Box
    unsafe: tuple[Box, ...]
    """Unsafe boxes in full state dimension (free components are infinite)."""
    input_box: Box
    x0: np.ndarray
    beta: float
    """Width of the GP band in posterior standard deviations."""
    plane: tuple[int, int]
    """State indices of the main 2-D scene view (car ``(X, Y)``, quadrotor ``(y, z)``)."""
    extra_planes: tuple[tuple[int, int], ...] = ()
    """Further state pairs worth plotting (car ``(psi, v)``; quad ``(vy, vz)``,
    ``(theta, omega)``)."""
    config: dict = field(default_factory=dict)
    """The scenario as plain data (for metadata)."""
    mjcf_path: str | None = None
    """Path of the MJCF scene for MuJoCo plants."""


@dataclass(frozen=True)
class GPSnapshot:
    """The learner's state after a step, on a grid of its inputs, for plotting.

    For a 1-D input, ``grid`` has shape ``(G, 1)``; for 2-D, ``(Gx * Gy, 2)`` with
    ``grid_shape = (Gx, Gy)`` (row-major, first input slowest).
    """

    grid: np.ndarray
    grid_shape: tuple[int, ...]
    mean: np.ndarray
    """Posterior mean on the grid, shape ``(G, p)``."""
    sd: np.ndarray
    """Posterior standard deviation on the grid, shape ``(G, p)``."""
    beta: float
    truth: np.ndarray | None
    """The true unknown function on the grid, shape ``(G, p)``, when known."""
    z_obs: np.ndarray
    """Observation inputs, shape ``(N, q)``."""
    w_obs: np.ndarray
    """Observed values, shape ``(N, p)``."""
    bound_boxes_lo: np.ndarray | None = None
    """GP-input boxes whose certified bounds the current plan used, shape ``(B, q)``."""
    bound_boxes_hi: np.ndarray | None = None
    bound_w_lo: np.ndarray | None = None
    """Certified lower bounds on those boxes, shape ``(B, p)``."""
    bound_w_hi: np.ndarray | None = None


@dataclass(frozen=True)
class StepRecord:
    """One step ``k`` of Algorithm 1 and what the plant did."""

    k: int
    """Step index."""
    t: float
    """Time at the step start (s)."""
    x: np.ndarray
    """Plant state at the step start, shape ``(n,)``."""
    u: np.ndarray
    """Input applied over ``[t, t + h)``, shape ``(m,)``."""
    mode: str
    """One of :data:`MODES`."""
    plan_inputs: np.ndarray
    """The plan ``Pi_k`` in force, shape ``(D, m)`` (safety actions as evaluated)."""
    tube_lo: np.ndarray | None
    """Lower corners of the plan's boxes at every sub-step end, shape ``(K + 1, n)``
    with ``K <= D*S`` (a shifted plan has fewer concrete actions; None when the plan in
    force holds only safety actions)."""
    tube_hi: np.ndarray | None
    enc_lo: np.ndarray | None
    """Lower corners of the certified enclosures of every sub-step, ``(D*S, n)``."""
    enc_hi: np.ndarray | None
    predicted_lo: np.ndarray
    """Box the sound rollout predicts for the state at ``t + h``, shape ``(n,)``."""
    predicted_hi: np.ndarray
    x_next: np.ndarray
    """Plant state at ``t + h``, shape ``(n,)``."""
    contained: bool
    """Whether ``x_next`` lies in ``[predicted_lo, predicted_hi]``."""
    plant_path: np.ndarray
    """Plant states on its own fine time grid over the step, shape ``(M, n)``."""
    unsafe_hit: bool
    """Whether any state of ``plant_path`` lies in an unsafe box."""
    gp_size: int
    """Number of observations in the learner after this step's update."""
    solve_time_s: float
    """Wall time spent planning this step (s)."""
    step_time_s: float
    """Wall time of the whole step including the plant and the GP update (s)."""
    solver_status: str
    cost: float
    feasible: bool
    """Whether the solved problem of this step's mode was certified feasible."""
    observation_z: np.ndarray
    """GP input of the observation added after the step, shape ``(q,)``."""
    observation_w: np.ndarray
    """Observed value of the unknown function, shape ``(p,)``."""
    events: tuple[str, ...] = ()
    """Human-readable events (mode changes, solver failures)."""
    frame: np.ndarray | None = None
    """Camera frame ``(H, W, 3)`` uint8 of the plant at ``t + h`` (MuJoCo plants)."""
    bound_time_s: float = 0.0
    """Wall time to rebuild the planner's disturbance bound after the GP update (s)."""
    containment_checked: bool = True
    """Whether a sound prediction existed to check ``contained`` against."""
    band_violation: bool = False
    """Whether this step's observation lay outside the band ``[w_lo, w_hi]`` that the
    planner used at its input (the assumption the guarantee rests on, checked before the
    GP update)."""
    band_excess: np.ndarray | None = None
    """How far the observation lay outside that band per component, shape ``(p,)``
    (0 inside; None when there was no observation)."""
    return_certified: bool | None = None
    """Whether the plan in force ends in a certified return set
    (:func:`safemm.certify.certify_return`); None when not checked."""


class RunLogger(Protocol):
    """A sink for a run: rerun, MCAP, or several at once."""

    def begin(self, info: RunInfo, gp: GPSnapshot | None) -> None: ...

    def log_step(self, record: StepRecord, gp: GPSnapshot | None) -> None: ...

    def end(self, summary: dict) -> None: ...
