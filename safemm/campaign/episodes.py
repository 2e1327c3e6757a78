"""One campaign episode: its random draws, its scenario and plant, and its result row.

Episode ``i`` of a campaign draws everything from ``SeedSequence([spec.seed, i])``, one
child stream per randomized quantity (planner seed, truth, start, obstacles, first
observations), so an episode is the same whichever worker runs it, whenever, and turning
one randomization on or off leaves the others' draws unchanged.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import time
import traceback
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np

from safemm.box import Box
from safemm.campaign.spec import CampaignSpec

__all__ = [
    "EpisodeParams",
    "draw_params",
    "episode_scenario",
    "episode_truth",
    "episode_plant",
    "run_episode",
    "summary_fields",
]

_STREAMS = ("planner", "truth", "start", "obstacles", "observations")

# MJCF marker geoms of the unsafe boxes (visual only) and the state -> world axes they use
_MARKERS = {
    "car": (lambda i: f"obstacle_{i}", {0: 0, 1: 1}),
    "quadrotor": (
        lambda i: ("pillar_left", "pillar_right", "pillar_middle")[i] if i < 3 else f"pillar_{i}",
        {0: 1, 2: 2},
    ),
}


@dataclass(frozen=True)
class EpisodeParams:
    """What one episode randomized (everything else is the base scenario)."""

    index: int
    """Episode number in the campaign (1)."""
    seed: int
    """Planner seed (1)."""
    x0: tuple[float, ...]
    """Start state, shape (n,) (state units)."""
    truth_kind: str
    """``"base"``, ``"gp_prior"`` or ``"random_wind"``."""
    truth_seed: int | None
    """Seed of the truth draw (1); None for ``"base"``."""
    unsafe_shift: tuple[tuple[float, ...], ...]
    """Shift of each unsafe box, shape (len(unsafe), n) (state units; 0 on free
    components and for unshifted boxes)."""
    observations: tuple[tuple[float, ...], ...] | None
    """First observations' GP inputs, shape (count, q) (m); None: the base ones."""


def _child_seeds(spec: CampaignSpec, index: int) -> dict[str, np.random.SeedSequence]:
    kids = np.random.SeedSequence([int(spec.seed), int(index)]).spawn(len(_STREAMS))
    return dict(zip(_STREAMS, kids))


def _seed_int(ss: np.random.SeedSequence) -> int:
    return int(ss.generate_state(1, dtype=np.uint32)[0] >> 1)


def _interiors_meet(a: Box, b: Box) -> bool:
    return bool(np.all(a.lo < b.hi) and np.all(b.lo < a.hi))


def _shifted_boxes(spec: CampaignSpec, rng: np.random.Generator) -> tuple[tuple[float, ...], ...]:
    base = spec.base
    n = len(base.x0)
    shift = np.asarray(spec.obstacles.shift, float)
    clear = [base.safe, base.goal]
    out = []
    for b in base.unsafe:
        free = np.isinf(b.lo) & np.isinf(b.hi)
        span = np.where(free, 0.0, shift)
        chosen = np.zeros(n)
        for _ in range(spec.obstacles.tries):
            d = rng.uniform(-span, span)
            moved = Box(b.lo + d, b.hi + d)
            if not any(_interiors_meet(moved, c) for c in clear):
                chosen = d
                break
        out.append(tuple(float(v) for v in chosen))
    return tuple(out)


def draw_params(spec: CampaignSpec, index: int) -> EpisodeParams:
    """The random draws of episode ``index`` (deterministic in ``spec.seed`` and ``index``)."""
    if int(index) < 0:
        raise ValueError(f"episode index must be >= 0, got {index!r}")
    seeds = _child_seeds(spec, index)
    base = spec.base
    seed = _seed_int(seeds["planner"]) if spec.vary_planner_seed else base.seed
    x0 = tuple(base.x0)
    if spec.start is not None:
        rng = np.random.default_rng(seeds["start"])
        x0 = tuple(float(v) for v in rng.uniform(spec.start.lo, spec.start.hi))
    kind = spec.truth.kind
    truth_seed = None if kind == "base" else _seed_int(seeds["truth"])
    shifts = tuple((0.0,) * len(base.x0) for _ in base.unsafe)
    if spec.obstacles is not None:
        shifts = _shifted_boxes(spec, np.random.default_rng(seeds["obstacles"]))
    obs = None
    if spec.observations is not None:
        o = spec.observations
        rng = np.random.default_rng(seeds["observations"])
        pts = rng.uniform(o.lo, o.hi, size=(o.count, len(o.lo)))
        obs = tuple(tuple(float(v) for v in z) for z in pts)
    return EpisodeParams(int(index), int(seed), x0, kind, truth_seed, shifts, obs)


def episode_scenario(spec: CampaignSpec, params: EpisodeParams):
    """The base scenario with the episode's draws applied (validated again)."""
    base = spec.base
    changes: dict = {"seed": params.seed, "x0": params.x0}
    if any(any(v != 0.0 for v in s) for s in params.unsafe_shift):
        changes["unsafe"] = tuple(
            Box(b.lo + np.asarray(s), b.hi + np.asarray(s))
            for b, s in zip(base.unsafe, params.unsafe_shift)
        )
    if params.observations is not None:
        changes["initial_observations"] = params.observations
    if params.truth_kind == "random_wind":
        changes.update(truth="random_wind", truth_seed=params.truth_seed)
    return dataclasses.replace(base, **changes)


def episode_truth(spec: CampaignSpec, params: EpisodeParams):
    """The episode's GP-prior truth (a :class:`~safemm.plants.truths.GridTruth`), or None
    when the truth is not a prior draw."""
    from safemm.plants.truths import gp_prior_truth

    if params.truth_kind != "gp_prior":
        return None
    t, g = spec.truth, spec.base.gp
    length = g.length_scale if t.length_scale is None else t.length_scale
    margin = 2.0 * length if t.margin is None else t.margin
    return gp_prior_truth(
        params.truth_seed,
        sigma_f=g.sigma_f if t.sigma_f is None else t.sigma_f,
        length_scale=length,
        lo=np.asarray(g.domain_lo) - margin,
        hi=np.asarray(g.domain_hi) + margin,
        outputs=spec.base.system_obj().p,
        mean=t.mean,
        step=t.step,
        clip=t.clip,
    )


def _move_markers(plant, scn, params: EpisodeParams) -> None:
    """Move the MJCF's (visual) unsafe-box markers with the shifted boxes."""
    import mujoco

    if scn.system not in _MARKERS or not hasattr(plant, "model"):
        return
    name_of, axes = _MARKERS[scn.system]
    m = plant.model
    for i, s in enumerate(params.unsafe_shift):
        gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name_of(i))
        if gid < 0:
            continue
        for state_i, world_i in axes.items():
            m.geom_pos[gid, world_i] += s[state_i]


def episode_plant(spec: CampaignSpec, params: EpisodeParams, scn):
    """The episode's plant: the scenario's kind with the episode's truth (a GP-prior draw
    on an ODE plant or as the quadrotor's wind, painted into the MuJoCo car's road) and,
    on MuJoCo, the unsafe-box markers moved with the shifted boxes."""
    from safemm.loop import make_scenario_plant
    from safemm.plants.truthdata import plant_with_truth

    system = scn.system_obj()
    truth = episode_truth(spec, params)
    plant = make_scenario_plant(scn, system) if truth is None else plant_with_truth(scn, system, truth)
    if scn.plant == "mujoco":
        _move_markers(plant, scn, params)
    return plant


def _truth_stats(plant, scn) -> tuple[float, float]:
    """Mean and largest ``|w|`` of the plant's truth over the GP domain (unit of ``w``)."""
    g = scn.gp
    axes = [np.linspace(a, b, 41 if len(g.domain_lo) == 2 else 401)
            for a, b in zip(g.domain_lo, g.domain_hi)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
    w = np.abs(np.asarray(plant.truth(pts), float))
    return float(w.mean()), float(w.max())


def _opt_int(value) -> int | None:
    if value is None:
        return None
    if isinstance(value, dict):
        value = value.get("violations", value.get("count"))
        if value is None:
            return None
    if isinstance(value, (list, tuple)):
        return len(value)
    return int(value)


def summary_fields(summary: dict, step_walls: list[float]) -> dict:
    """The result-row fields of a run's summary (:func:`safemm.loop.run_scenario`).

    ``safe`` is the loop's own ``safe`` when it reports one, else "no unsafe entry";
    ``band_violations`` and ``fallback_steps`` are the loop's when it reports them, else
    None (band) and the number of fallback-mode steps.
    """
    modes = summary.get("modes", {})
    solve = summary.get("solve_time_s", {})
    cont = summary.get("containment", {})
    unsafe = int(summary.get("unsafe_entries", 0))
    safe = summary.get("safe")
    fallback = summary.get("fallback_steps")
    return {
        "reached": bool(summary.get("reached_goal", False)),
        "safe": bool(unsafe == 0) if safe is None else bool(safe),
        "steps": int(summary.get("steps", 0)),
        "first_goal_step": summary.get("first_goal_step"),
        "mode_goal": int(modes.get("goal", 0)),
        "mode_explore": int(modes.get("explore", 0)),
        "mode_fallback": int(modes.get("fallback", 0)),
        "unsafe_entries": unsafe,
        "containment_checked": int(cont.get("checked", 0)),
        "containment_violations": int(cont.get("violations", 0)),
        "band_violations": _opt_int(summary.get("band_violations")),
        "fallback_steps": int(modes.get("fallback", 0)) if fallback is None else _opt_int(fallback),
        "plan_median_s": float(solve.get("median", float("nan"))),
        "plan_p95_s": float(solve.get("p95", float("nan"))),
        "plan_max_s": float(solve.get("max", float("nan"))),
        "step_wall_median_s": float(np.median(step_walls)) if step_walls else float("nan"),
        "step_wall_max_s": float(np.max(step_walls)) if step_walls else float("nan"),
    }


def params_fields(spec: CampaignSpec, params: EpisodeParams) -> dict:
    """The result-row fields that identify an episode and its draws."""
    base = spec.base
    return {
        "episode": params.index,
        "campaign": spec.name,
        "key": spec.key,
        "scenario": base.name,
        "plant": base.plant,
        "system": base.system,
        "h": float(base.h),
        "max_steps": int(base.max_steps),
        "seed": params.seed,
        "truth_kind": params.truth_kind,
        "truth_seed": params.truth_seed,
        "x0": [float(v) for v in params.x0],
        "unsafe_shift": [float(v) for s in params.unsafe_shift for v in s],
        "n_observations": len(params.observations if params.observations is not None
                              else base.initial_observations),
        "observations": [float(v) for z in (params.observations or ()) for v in z],
    }


def run_episode(spec: CampaignSpec, index: int, *, loggers=(), frames: bool = False) -> dict:
    """Run episode ``index`` and return its result row (see
    :data:`safemm.campaign.results.SCHEMA`).

    An exception inside the episode (a scenario the draws made invalid, a plant error)
    gives a row with ``status = "error"`` and the error text; only ``KeyboardInterrupt``
    and ``SystemExit`` propagate.
    """
    from threadpoolctl import threadpool_limits

    from safemm.loop import run_scenario

    t0 = time.perf_counter()
    params = draw_params(spec, index)
    row = params_fields(spec, params)
    row.update(status="ok", error=None, attempts=1, truth_abs_mean=None, truth_abs_max=None,
               worker=f"{socket.gethostname()}:{os.getpid()}")
    walls: list[float] = []
    try:
        scn = episode_scenario(spec, params)
        plant = episode_plant(spec, params, scn)
        row["truth_abs_mean"], row["truth_abs_max"] = _truth_stats(plant, scn)
        with threadpool_limits(1):
            summary = run_scenario(
                scn, plant=plant, loggers=loggers, progress=False, frames=frames,
                on_step=lambda r: walls.append(float(r.step_time_s)),
            )
        row.update(summary_fields(summary, walls))
    except Exception as exc:
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" (at {tb[-1].filename}:{tb[-1].lineno})" if tb else ""
        row.update(status="error", error=f"{type(exc).__name__}: {exc}{where}")
    row["episode_wall_s"] = time.perf_counter() - t0
    row["finished_at"] = datetime.now(UTC).isoformat(timespec="seconds")
    return row
