"""Per scenario and seed: reached, safe, steps, fallback steps, containment, band
violations, certified-return steps and planning times, as one table.

    python benchmarks/eval_scenarios.py                       # built-ins and tests/scenarios
    python benchmarks/eval_scenarios.py car_paper --seeds 0 1 2 3 4 --json out.json
    python benchmarks/eval_scenarios.py tests/scenarios/car_staggered.toml --x0 1=2.5 \
        --distance euclidean                                  # another start, the paper's cost

Each scenario ends with one line over its seeds: reached, steps to the goal (median over
the runs that reached it), fallback steps and unsafe entries in all, planning median.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]


def evaluate(name: str, seeds, x0=(), distance=None) -> list[dict]:
    import numpy as np

    from safemm.loop import run_scenario
    from safemm.scenario import load_scenario

    rows = []
    for seed in seeds:
        scn = dataclasses.replace(load_scenario(name), seed=seed)
        if x0:
            start = np.array(scn.x0, float)
            for i, v in x0:
                start[i] = v
            scn = dataclasses.replace(scn, x0=tuple(start))
        if distance is not None:
            scn = dataclasses.replace(scn, cost=dataclasses.replace(scn.cost, distance=distance))
        s = run_scenario(scn, progress=False)
        rows.append({
            "scenario": scn.name, "seed": seed, "reached": s["reached_goal"],
            "safe": s.get("safe", s["unsafe_entries"] == 0), "steps": s["steps"],
            "unsafe": s["unsafe_entries"], "fallback": s["modes"]["fallback"],
            "containment_checked": s["containment"]["checked"],
            "containment_violations": s["containment"]["violations"],
            "band_violations": s.get("band_violations"),
            "return_certified_steps": s.get("return_certified_steps"),
            "plan_median_ms": 1e3 * s["solve_time_s"]["median"],
            "plan_p95_ms": 1e3 * s["solve_time_s"]["p95"],
        })
        r = rows[-1]
        print(f"{r['scenario']:<14} seed {seed}  reached {r['reached']!s:<5} safe {r['safe']!s:<5} "
              f"steps {r['steps']:>3}  fallback {r['fallback']:>3}  unsafe {r['unsafe']}  "
              f"containment {r['containment_checked']}/{r['containment_violations']}  "
              f"band {r['band_violations']}  certified {r['return_certified_steps']}  "
              f"plan {r['plan_median_ms']:.0f}/{r['plan_p95_ms']:.0f} ms", flush=True)
    done = [r["steps"] for r in rows if r["reached"]]
    print(f"{rows[0]['scenario']:<14} seeds {len(rows)}: reached {len(done)}/{len(rows)}, "
          f"steps to goal median {np.median(done) if done else '-'}, fallback "
          f"{sum(r['fallback'] for r in rows)}, unsafe {sum(r['unsafe'] for r in rows)}, "
          f"planning median {np.median([r['plan_median_ms'] for r in rows]):.1f} ms",
          flush=True)
    return rows


def _assignment(text: str) -> tuple[int, float]:
    try:
        i, v = text.split("=")
        return int(i), float(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected INDEX=VALUE, got {text!r}") from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="scenario names or TOML files (default: all)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--json", metavar="PATH", help="write the rows as JSON")
    ap.add_argument("--x0", type=_assignment, action="append", default=[], metavar="I=V",
                    help="start with state component I at V (repeatable)")
    ap.add_argument("--distance", choices=["euclidean", "geodesic"],
                    help="override cost.distance (explore = 'info' scenarios)")
    args = ap.parse_args()
    names = args.names or (["car_paper", "quad_paper", "car", "quad"]
                           + sorted(glob.glob(str(ROOT / "tests" / "scenarios" / "*.toml"))))
    rows = [r for n in names for r in evaluate(n, args.seeds, args.x0, args.distance)]
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    bad = [r for r in rows if not r["safe"] or r["containment_violations"]]
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
