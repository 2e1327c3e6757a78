"""The declared systems of issue 21 with a generated safety controller over planner
seeds: goal reached, steps, unsafe entries, containment violations, uncertified fallback
steps, planning median and p95.

    python benchmarks/bench_auto_systems.py                      # the three "auto" ones
    python benchmarks/bench_auto_systems.py --systems drag_di --seeds 0 1
    python benchmarks/bench_auto_systems.py --systems skid puck  # the "auto-brake" ones

The scenarios are ``tests/scenarios/auto/<system>.toml`` (``controller = "auto"``) and
``tests/scenarios/brake/<system>.toml`` (``controller = "auto-brake"``), their systems and
truths in the ``systems.py`` beside them.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

SCENARIOS = Path(__file__).resolve().parent.parent / "tests" / "scenarios"
FOLDERS = (SCENARIOS / "auto", SCENARIOS / "brake")


def scenario_file(name: str) -> Path:
    """``<folder>/<name>.toml`` of the first of :data:`FOLDERS` that has it."""
    for folder in FOLDERS:
        if (folder / f"{name}.toml").is_file():
            return folder / f"{name}.toml"
    raise SystemExit(f"no scenario {name!r} in {[str(f) for f in FOLDERS]}")


def main() -> None:
    from safemm.loop import run_scenario
    from safemm.scenario import load_scenario

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--systems", nargs="+", default=["drag_di", "rover", "gantry"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    args = ap.parse_args()
    print("| system | seed | reached | steps | goal / explore / fallback | unsafe | containment "
          "violations | uncertified fallback | planning median / p95 (ms) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in args.systems:
        base = load_scenario(scenario_file(name))
        for seed in args.seeds:
            s = run_scenario(dataclasses.replace(base, seed=seed), progress=False)
            print(row(name, seed, s), flush=True)


def row(label: str, seed: int, s: dict) -> str:
    """One table row of a run's summary ``s``."""
    m, t = s["modes"], s["solve_time_s"]
    return (f"| {label} | {seed} | {'yes' if s['reached_goal'] else 'no'} | {s['steps']} | "
            f"{m['goal']} / {m['explore']} / {m['fallback']} | {s['unsafe_entries']} | "
            f"{s['containment']['violations']} of {s['containment']['checked']} | "
            f"{s['uncertified_fallback_steps']} | {1e3 * t['median']:.0f} / "
            f"{1e3 * t['p95']:.0f} |")


if __name__ == "__main__":
    main()
