"""The three declared systems of issue 21 with ``[safety] controller = "auto"`` over
planner seeds: goal reached, steps, unsafe entries, containment violations, uncertified
fallback steps, planning median and p95.

    python benchmarks/bench_auto_systems.py                      # all three, seeds 0-4
    python benchmarks/bench_auto_systems.py --systems drag_di --seeds 0 1

The scenarios are ``tests/scenarios/auto/<system>.toml`` (their systems and truths in
``tests/scenarios/auto/systems.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

AUTO = Path(__file__).resolve().parent.parent / "tests" / "scenarios" / "auto"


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
        base = load_scenario(AUTO / f"{name}.toml")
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
