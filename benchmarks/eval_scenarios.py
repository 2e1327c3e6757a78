"""Per scenario and seed: reached, safe, steps, fallback steps, containment, band
violations, certified-return steps and planning times, as one table.

    python benchmarks/eval_scenarios.py                       # built-ins and tests/scenarios
    python benchmarks/eval_scenarios.py car_paper --seeds 0 1 2 3 4 --json out.json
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


def evaluate(name: str, seeds) -> list[dict]:
    from safemm.loop import run_scenario
    from safemm.scenario import load_scenario

    rows = []
    for seed in seeds:
        scn = dataclasses.replace(load_scenario(name), seed=seed)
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
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="scenario names or TOML files (default: all)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--json", metavar="PATH", help="write the rows as JSON")
    args = ap.parse_args()
    names = args.names or (["car_paper", "quad_paper", "car", "quad"]
                           + sorted(glob.glob(str(ROOT / "tests" / "scenarios" / "*.toml"))))
    rows = [r for n in names for r in evaluate(n, args.seeds)]
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    bad = [r for r in rows if not r["safe"] or r["containment_violations"]]
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
