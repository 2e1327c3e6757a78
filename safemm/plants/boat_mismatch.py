"""Measure how far the MuJoCo boat (:class:`~safemm.plants.boat.BoatPlant`) departs from
the declared ODE of :mod:`safemm.examples.boat`: what ``residual`` in
``safemm/scenarios/boat.toml`` is set from.

Command::

    python -m safemm.plants.boat_mismatch --steps 200 --seed 0

Each step starts the boat at a random state on the river and runs one control step, a
held input (a corner of the input box or a uniform point of it) or the station keeping
(sampled every physics step), on the plant and on the declared system's ODE (DOP853, the
same current) restarted at the same state; the worst per-state deviation over the step's
physics-step grid is reported, with the error of the plant's observation of the current.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from safemm.plants.boat import BoatPlant
from safemm.plants.ode import OdePlant

__all__ = ["StepMismatch", "step_mismatch", "measure", "main"]


@dataclass(frozen=True)
class StepMismatch:
    """One control step of the MuJoCo boat against the declared ODE restarted at its start."""

    dev: np.ndarray
    """Worst ``|MuJoCo - ODE|`` over the step's physics-step grid per state ``(x, y, vx,
    vy)`` (m, m, m/s, m/s), shape (4,)."""
    obs_err: float
    """``|c_obs - c(z_obs)|`` of the plant's observation (m/s)."""
    law: bool
    """Whether the step applied a feedback law (sampled every physics step) instead of a
    held input."""
    warnings: int
    """MuJoCo's warning counters after the step (0 expected)."""


def step_mismatch(plant: BoatPlant, x0, action) -> StepMismatch:
    """Run one control step from ``x0`` on the plant and on the declared system's ODE
    (:class:`~safemm.plants.ode.OdePlant`, DOP853, the plant's current; a feedback law
    sampled on the same physics-step grid) and compare them.

    Parameters
    ----------
    plant : BoatPlant
    x0 : array_like, shape (4,)
        Start state.
    action : array_like, shape (2,), or callable
        Held thrust (m/s^2) or a feedback law ``x -> u``.
    """
    ode = OdePlant(plant.system, plant.truth, plant.h, path_points=plant.substeps + 1,
                   policy_dt=plant.dt)
    plant.reset(x0)
    ode.reset(x0)
    out = plant.step(action)
    ref = ode.step(action)
    grid = np.linspace(0.0, plant.h, plant.substeps + 1)
    ref_path = np.stack([np.interp(grid, ref.path_t, ref.path[:, i])
                         for i in range(plant.system.n)], axis=1)
    dev = np.max(np.abs(out.path - ref_path), axis=0)
    dev = np.maximum(dev, np.abs(out.x - ref.x))
    obs = np.nan
    if out.w_obs is not None:
        obs = float(abs(out.w_obs[0] - plant.truth(out.z_obs.reshape(1, 1)).reshape(-1)[0]))
    return StepMismatch(dev=dev, obs_err=obs, law=callable(action), warnings=plant.warnings)


def _random_start(rng: np.random.Generator, plant: BoatPlant) -> np.ndarray:
    """A state on the river: ``x`` in [-3, 10] m, ``y`` in [0.5, 9.5] m, speeds within
    3 m/s (the scenario's velocity box)."""
    return np.array([rng.uniform(-3.0, 10.0), rng.uniform(0.5, 9.5),
                     rng.uniform(-3.0, 3.0), rng.uniform(-3.0, 3.0)])


def _random_input(rng: np.random.Generator, box) -> np.ndarray:
    """A corner of the input box, or a uniform point of it (half the draws each)."""
    if rng.random() < 0.5:
        return np.where(rng.random(box.lo.shape) < 0.5, box.lo, box.hi)
    return rng.uniform(box.lo, box.hi)


def measure(steps: int, seed: int, h: float = 0.5, law_share: float = 0.25) -> list[StepMismatch]:
    """``steps`` random control steps (random starts and inputs; a share ``law_share`` of
    them under the station-keeping law of :mod:`safemm.examples.boat`, fed forward with
    the true current at the pier) of :class:`BoatPlant` against the ODE."""
    from safemm.examples import boat as example

    rng = np.random.default_rng(seed)
    plant = BoatPlant(h)
    try:
        box = plant.system.input_box
        c_pier = float(plant.truth(np.array([[1.5]])).reshape(-1)[0])
        law = example.StationKeeping((0.0, 1.5), box, plant.drag, c_pier, sample_dt=plant.dt)
        out = []
        for _ in range(steps):
            x0 = _random_start(rng, plant)
            action = law if rng.random() < law_share else _random_input(rng, box)
            out.append(step_mismatch(plant, x0, action))
        return out
    finally:
        plant.close()


def main(argv: list[str] | None = None) -> None:
    """Print the worst per-state deviation of the MuJoCo boat from the declared ODE."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--steps", type=int, default=200, help="random control steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--h", type=float, default=0.5, help="control step (s)")
    args = ap.parse_args(argv)
    if args.steps < 1:
        raise SystemExit(f"--steps must be >= 1, got {args.steps}")
    records = measure(args.steps, args.seed, args.h)
    dev = np.max([r.dev for r in records], axis=0)
    held = [r.dev for r in records if not r.law]
    law = [r.dev for r in records if r.law]
    obs = np.nanmax([r.obs_err for r in records])
    warned = sum(r.warnings for r in records)
    print(f"{len(records)} steps of h = {args.h:g} s ({len(law)} under the law), seed {args.seed}, "
          f"{warned} MuJoCo warnings")
    print("worst |MuJoCo - ODE| per step (x m, y m, vx m/s, vy m/s):", np.array2string(dev, precision=3))
    if held:
        print("  held inputs:", np.array2string(np.max(held, axis=0), precision=3))
    if law:
        print("  station keeping:", np.array2string(np.max(law, axis=0), precision=3))
    print(f"worst observation error |c_obs - c(y)|: {obs:.3g} m/s")
    print("as a derivative bound (worst deviation / h):", np.array2string(dev / args.h, precision=3))


if __name__ == "__main__":
    main()
