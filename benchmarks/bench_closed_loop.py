"""Per-step planning time of Algorithm 1 over full episodes of the four built-in
scenarios, and the same planner driven by the paper's (reference) GP bound.

    python benchmarks/bench_closed_loop.py [--scenarios car_paper quad_paper car quad]
                                           [--reference-steps 2] [--threads 2]

Planning time is the controller's step (goal problem, then the explore problem when the
goal is infeasible), measured by ``StepRecord.solve_time_s``; steps that only execute a
committed goal plan are excluded. The reference-bound run uses the same planner with
``gp.bound = "reference"`` (the grid sampling of the paper, evaluated with the numpy
rollout because it is not a cell table) on the first ``--reference-steps`` steps of the
same episode, and the ratio compares them with the same steps of the certified run.
"""

import argparse
import dataclasses
import json

import numpy as np
from threadpoolctl import threadpool_limits

from safemm.loop import run_scenario
from safemm.scenario import load_scenario


def _episode(scn, threads, steps=None):
    recs = []
    summary = run_scenario(scn, steps=steps, progress=False, on_step=recs.append,
                           threads=threads)
    solve = [r.solve_time_s for r in recs if r.solver_status != "committed"]
    return summary, recs, np.array(solve)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["car_paper", "quad_paper", "car", "quad"])
    ap.add_argument("--reference-steps", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="numba threads of the rollout")
    ap.add_argument("--json", help="write the table as JSON")
    args = ap.parse_args()
    rows = []
    hdr = (f"{'scenario':<11} {'h (ms)':>7} {'steps':>5} {'goal':>5} {'median':>8} {'p95':>8} "
           f"{'max':>8} {'<h/2':>5} {'<h':>4} {'ref/step':>9} {'ratio':>7}")
    print(hdr)
    for name in args.scenarios:
        scn = load_scenario(name)
        summary, recs, solve = _episode(scn, args.threads)
        ref = dataclasses.replace(scn, gp=dataclasses.replace(scn.gp, bound="reference"))
        _, rrecs, rsolve = _episode(ref, args.threads, steps=args.reference_steps)
        k = min(len(rsolve), len(solve))
        ratio = float(np.median(rsolve[:k]) / np.median(solve[:k])) if k else float("nan")
        h_ms = scn.h * 1e3
        row = {
            "scenario": name, "h_ms": h_ms, "steps": summary["steps"],
            "reached_goal": summary["reached_goal"],
            "median_ms": float(np.median(solve) * 1e3), "p95_ms": float(np.percentile(solve, 95) * 1e3),
            "max_ms": float(solve.max() * 1e3),
            "reference_median_ms": float(np.median(rsolve) * 1e3), "reference_ratio": ratio,
            "unsafe_entries": summary["unsafe_entries"],
            "containment_violations": summary["containment"]["violations"],
        }
        rows.append(row)
        print(f"{name:<11} {h_ms:>7.0f} {row['steps']:>5} {str(row['reached_goal'])[0]:>5} "
              f"{row['median_ms']:>8.1f} {row['p95_ms']:>8.1f} {row['max_ms']:>8.1f} "
              f"{'yes' if row['median_ms'] < h_ms / 2 else 'no':>5} "
              f"{'yes' if row['p95_ms'] < h_ms else 'no':>4} "
              f"{row['reference_median_ms']:>9.0f} {ratio:>7.1f}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    with threadpool_limits(1):
        main()
