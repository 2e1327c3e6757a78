"""Measure how far the MuJoCo car departs from the kinematic bicycle (eqs. (13)-(15)).

Command::

    python -m safemm.plants.mismatch --manoeuvres 60 --seed 0 [--physics-dt 0.002]

Each manoeuvre starts the car at a random state (speed within +-5 m/s) and applies four
random controls from the input box (2 s), with the acceleration chosen so the bicycle's
speed stays within +-5 m/s. For every 0.5 s step the bicycle ODE (the same ground truth,
:meth:`CarPlant.truth`) is restarted from the car's state at the step start and the
per-state deviation, the maximum over the step's physics-step grid, is recorded. The
report groups the worst deviation by the largest speed during the step and gives the
error of the plant's observation of ``g`` and of candidate windows against the truth.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from safemm.plants.car import CarPlant
from safemm.plants.ode import OdePlant

__all__ = [
    "StepDeviation",
    "random_manoeuvre",
    "step_deviations",
    "footprint_mix_error",
    "patch_error",
    "main",
]

SPEED_CLASSES = (1.0, 2.0, 3.0, 5.0)
"""Upper edges of the speed classes of the report (m/s)."""

JUMP_CLASSES = (0.1, 0.3, 0.6, 1.2, 2.1)
"""Upper edges of the steering-jump classes of the report (rad)."""


@dataclass(frozen=True)
class StepDeviation:
    """One control step of the car against the bicycle restarted at the step start."""

    dev: np.ndarray
    """Worst ``|car - bicycle|`` over the step per state ``(X, Y, psi, v)``, shape (4,)."""
    speed: float
    """Largest ``|v|`` of the car during the step (m/s)."""
    u: np.ndarray
    """The step's control ``(a, delta)``, shape (2,)."""
    delta_jump: float
    """``|delta - delta_previous|`` at the step start (rad)."""
    obs_err: dict
    """Error of observations of ``g`` against the truth: ``"plant"`` the plant's own
    ``w_obs - truth(z_obs)``; the candidates ``"last_step"`` (1 physics step), ``"20ms"``
    (20 ms) and ``"whole_step"`` (average over the step), each against the truth at the
    mean of the positions where the plant read the patch in its window (the starts of
    its physics steps); ``"step_end"`` the last-step candidate against the truth at the
    step end. NaN when the plant gave no observation (``|a|`` too small, a tyre sliding or
    the speed not tracked)."""


def random_manoeuvre(rng: np.random.Generator, plant: CarPlant, steps: int = 4):
    """A random start state and ``steps`` controls spanning the input box with the
    bicycle's dry-road speed kept within +-5 m/s."""
    box = plant.system.input_box
    x0 = np.array(
        [rng.uniform(-2.0, 5.0), rng.uniform(-3.0, 3.0), rng.uniform(-np.pi, np.pi),
         rng.uniform(-5.0, 5.0)]
    )
    v, us = x0[3], []
    for _ in range(steps):
        lo = max(box.lo[0], (-5.0 - v) / plant.h)
        hi = min(box.hi[0], (5.0 - v) / plant.h)
        a = rng.choice([lo, hi, rng.uniform(lo, hi)])
        delta = rng.choice([box.lo[1], box.hi[1], rng.uniform(box.lo[1], box.hi[1])])
        us.append(np.array([a, delta]))
        v += a * plant.h
    return x0, us


def step_deviations(plant: CarPlant, x0, controls) -> list[StepDeviation]:
    """Run ``controls`` on ``plant`` from ``x0`` and compare each step to the bicycle."""
    bicycle = OdePlant(plant.system, plant.truth, plant.h, path_points=plant.substeps + 1)
    plant.reset(x0)
    out, previous = [], 0.0
    for u in controls:
        u = np.asarray(u, float)
        res = plant.step(u)
        bicycle.reset(res.path[0])
        ref = bicycle.step(u)
        dev = np.abs(res.path - ref.path).max(axis=0)
        a, x = u[0], res.x
        errs = {}
        dt = plant.dt
        k20 = min(plant.substeps, max(1, round(0.02 / dt)))
        candidates = (("last_step", 1), ("20ms", k20), ("whole_step", plant.substeps))
        if res.w_obs is None:
            errs = dict.fromkeys(["plant", "step_end"] + [c for c, _ in candidates], np.nan)
        else:
            errs["plant"] = float(res.w_obs[0] - plant.truth(res.z_obs)[0])
            for name, k in candidates:
                vdot = (res.path[-1, 3] - res.path[-1 - k, 3]) / (k * dt)
                z = res.path[-1 - k : -1, :2].mean(axis=0)
                errs[name] = 1.0 - vdot / a - float(plant.truth(z)[0])
            vdot = (res.path[-1, 3] - res.path[-2, 3]) / dt
            errs["step_end"] = 1.0 - vdot / a - float(plant.truth(x[:2])[0])
        out.append(
            StepDeviation(dev, float(np.abs(res.path[:, 3]).max()), u, abs(u[1] - previous), errs)
        )
        previous = u[1]
    return out


def summarise(records: list[StepDeviation]) -> str:
    """Text table of the worst per-state deviation by speed class and observation errors."""
    lines = [
        "worst per-step deviation |car - bicycle| (max over the 0.5 s step), by the largest",
        "speed in the step and the steering jump |delta - delta_prev| at its start",
        f"{'speed <=':>9} {'|jump| <=':>9} {'steps':>6} {'X (m)':>9} {'Y (m)':>9} "
        f"{'psi (rad)':>10} {'v (m/s)':>9}",
    ]
    for hi in SPEED_CLASSES:
        for jump in JUMP_CLASSES:
            sel = [r.dev for r in records if r.speed <= hi and r.delta_jump <= jump]
            if sel:
                w = np.max(sel, axis=0)
                lines.append(
                    f"{hi:>9.1f} {jump:>9.2f} {len(sel):>6d} {w[0]:>9.4f} {w[1]:>9.4f} "
                    f"{w[2]:>10.4f} {w[3]:>9.4f}"
                )
    n_obs = sum(np.isfinite(r.obs_err["plant"]) for r in records)
    lines.append(f"observations kept: {n_obs} of {len(records)} steps")
    lines.append("observation error g_obs - g_truth(z): name, median |err|, 95 %, max")
    for name in ("plant", "last_step", "20ms", "whole_step", "step_end"):
        e = np.abs([r.obs_err[name] for r in records])
        e = e[np.isfinite(e)]
        if e.size == 0:
            continue
        lines.append(f"  {name:<11} {np.median(e):.4f} {np.quantile(e, 0.95):.4f} {e.max():.4f}")
    return "\n".join(lines)


def footprint_mix_error(plant: CarPlant, headings: int = 8) -> float:
    """Largest ``|sum_i s_i g(wheel_i) - g(X, Y)|`` over the road and ``headings`` yaw
    angles, ``s_i`` the static load shares: how far a drive scaled by each wheel's own
    patch would put the lost share from ``g`` at the reference point (continuous map)."""
    from safemm.plants.car import LOAD_SHARE, WHEELS
    from safemm.plants.truths import reference_ice

    g_map = reference_ice()
    xs, ys = np.meshgrid(np.linspace(-2, 7, 91), np.linspace(-5, 5, 101), indexing="ij")
    ref = g_map(np.stack([xs, ys], -1))[..., 0]
    worst = 0.0
    for psi in np.linspace(0, np.pi, headings, endpoint=False):
        c, s = np.cos(psi), np.sin(psi)
        mix = np.zeros_like(ref)
        for w in WHEELS:
            dx, dy = plant._wheel_xy[w]
            pts = np.stack([xs + c * dx - s * dy, ys + s * dx + c * dy], -1)
            mix += LOAD_SHARE[w] * g_map(pts)[..., 0]
        worst = max(worst, float(np.abs(mix - ref).max()))
    return worst


def patch_error(plant: CarPlant) -> tuple[float, float]:
    """RMS and max of ``plant.truth - reference_ice`` on a fine grid of the road (X in
    [-2, 7], Y in [-5, 5]): the quantisation the patches add to the continuous map."""
    from safemm.plants.truths import reference_ice

    xs, ys = np.meshgrid(np.linspace(-2, 7, 361), np.linspace(-5, 5, 401), indexing="ij")
    z = np.stack([xs, ys], -1)
    d = plant.truth(z)[..., 0] - reference_ice()(z)[..., 0]
    return float(np.sqrt(np.mean(d**2))), float(np.abs(d).max())


def main(argv: list[str] | None = None) -> None:
    """Command line; prints the report."""
    parser = argparse.ArgumentParser(description="MuJoCo car vs kinematic bicycle mismatch")
    parser.add_argument("--manoeuvres", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--physics-dt", type=float, default=None, help="s; scene default 1 ms")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    plant = CarPlant(physics_dt=args.physics_dt)
    records = []
    for _ in range(args.manoeuvres):
        x0, us = random_manoeuvre(rng, plant)
        records += step_deviations(plant, x0, us)
    print(summarise(records))
    rms, worst = patch_error(plant)
    print(f"patch truth - continuous ice map: rms {rms:.4f}, max {worst:.4f}")
    print(f"per-wheel friction drive, lost share vs g(X, Y): max {footprint_mix_error(plant):.4f}")
    print(f"MuJoCo warnings: {plant.warnings}")
    plant.close()


if __name__ == "__main__":
    main()
