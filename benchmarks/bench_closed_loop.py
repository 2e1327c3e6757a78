"""Per-step planning time of Algorithm 1 over full episodes of the four built-in
scenarios, and the same planner driven by the paper's (reference) GP bound.

    python benchmarks/bench_closed_loop.py [--scenarios car_paper quad_paper car quad]
                                           [--reference-steps 2] [--threads 2]
                                           [--v1 PATH]   # a checkout of version 1

With certification on (``[safety] certify = true``, the car scenarios) the explore
problem's terminal constraint is a certified return set; the ``no-cert`` columns run the
same scenario with it off (the paper's terminal box), and ``--v1`` runs version 1's code
(``git worktree add PATH 0dc0c22``) on the same scenario in a subprocess, in the same
benchmark run.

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
import os
import subprocess
import sys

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


V1_SCRIPT = """
import json, sys
sys.path.insert(0, sys.argv[1])
import numpy as np
from threadpoolctl import threadpool_limits
from safemm.loop import run_scenario
from safemm.scenario import load_scenario
recs = []
with threadpool_limits(1):
    s = run_scenario(load_scenario(sys.argv[2]), progress=False, on_step=recs.append)
solve = [r.solve_time_s for r in recs if r.solver_status != "committed"]
print(json.dumps({"steps": s["steps"], "median": float(np.median(solve)),
                  "p95": float(np.percentile(solve, 95))}))
"""


def _v1(path: str, name: str) -> dict:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    out = subprocess.run([sys.executable, "-c", V1_SCRIPT, path, name], capture_output=True,
                         text=True, env=env, cwd=path, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["car_paper", "quad_paper", "car", "quad"])
    ap.add_argument("--reference-steps", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="numba threads of the rollout")
    ap.add_argument("--json", help="write the table as JSON")
    ap.add_argument("--v1", metavar="PATH", help="a checkout of version 1 to run beside")
    args = ap.parse_args()
    rows = []
    hdr = (f"{'scenario':<11} {'h (ms)':>7} {'steps':>5} {'goal':>5} {'median':>8} {'p95':>8} "
           f"{'max':>8} {'<h/2':>5} {'<h':>4} {'ref/step':>9} {'ratio':>7} "
           f"{'certified':>9} {'no-cert med/p95':>16} {'v1 med/p95':>12}")
    print(hdr)
    for name in args.scenarios:
        scn = load_scenario(name)
        summary, recs, solve = _episode(scn, args.threads)
        ref = dataclasses.replace(scn, gp=dataclasses.replace(scn.gp, bound="reference"))
        _, rrecs, rsolve = _episode(ref, args.threads, steps=args.reference_steps)
        off = dataclasses.replace(scn, safety=dataclasses.replace(scn.safety, certify=False))
        off_summary, _, off_solve = _episode(off, args.threads)
        v1 = _v1(args.v1, name) if args.v1 else None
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
            "return_certified_steps": summary.get("return_certified_steps"),
            "fallback_steps": summary.get("fallback_steps"),
            "nocert_steps": off_summary["steps"],
            "nocert_median_ms": float(np.median(off_solve) * 1e3),
            "nocert_p95_ms": float(np.percentile(off_solve, 95) * 1e3),
            "v1_steps": None if v1 is None else v1["steps"],
            "v1_median_ms": None if v1 is None else v1["median"] * 1e3,
            "v1_p95_ms": None if v1 is None else v1["p95"] * 1e3,
        }
        rows.append(row)
        print(f"{name:<11} {h_ms:>7.0f} {row['steps']:>5} {str(row['reached_goal'])[0]:>5} "
              f"{row['median_ms']:>8.1f} {row['p95_ms']:>8.1f} {row['max_ms']:>8.1f} "
              f"{'yes' if row['median_ms'] < h_ms / 2 else 'no':>5} "
              f"{'yes' if row['p95_ms'] < h_ms else 'no':>4} "
              f"{row['reference_median_ms']:>9.0f} {ratio:>7.1f} "
              f"{row['return_certified_steps']:>9} "
              f"{row['nocert_median_ms']:>7.1f}/{row['nocert_p95_ms']:<8.1f} "
              + (f"{row['v1_median_ms']:>5.1f}/{row['v1_p95_ms']:<6.1f}" if v1 else "-"),
              flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    with threadpool_limits(1):
        main()
