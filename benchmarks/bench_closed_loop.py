"""Per-step planning time of Algorithm 1 over full episodes of the four built-in
scenarios, and the same planner driven by the paper's (reference) GP bound.

    python benchmarks/bench_closed_loop.py [--scenarios car_paper quad_paper car quad]
                                           [--reference-steps 2] [--threads 2]
                                           [--seeds 0 1 2 3 4]
                                           [--v1 PATH]   # a checkout of version 1

With certification on (``[safety] certify = true``, the car scenarios) the explore
problem's terminal constraint is a certified return set; the ``no-cert`` columns run the
same scenario with it off (the paper's terminal box), and ``--v1`` runs version 1's code
(``git worktree add PATH 0dc0c22``) on the same scenario in a subprocess, in the same
benchmark run.

Planning time is the controller's step (goal problem, then the explore problem when the
goal is infeasible), measured by ``StepRecord.solve_time_s``; steps that only execute a
committed goal plan are excluded. With several ``--seeds`` (planner seeds) the steps of
all their episodes are pooled before the median and p95 (a 6-step car episode alone has
no meaningful p95), for every column; ``steps`` is then the median episode length. The reference-bound run uses the same planner with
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


def _pooled(scn, seeds, threads):
    """Episodes of ``scn`` for each planner seed: their summaries and their planning
    times (one array per episode)."""
    summaries, solve = [], []
    for seed in seeds:
        summary, _, times = _episode(dataclasses.replace(scn, seed=seed), threads)
        summaries.append(summary)
        solve.append(times)
    return summaries, solve


V1_SCRIPT = """
import json, sys
sys.path.insert(0, sys.argv[1])
import numpy as np
from threadpoolctl import threadpool_limits
from safemm.loop import run_scenario
from safemm.scenario import load_scenario
import dataclasses
solve, steps = [], []
for seed in json.loads(sys.argv[3]):
    recs = []
    scn = dataclasses.replace(load_scenario(sys.argv[2]), seed=seed)
    with threadpool_limits(1):
        s = run_scenario(scn, progress=False, on_step=recs.append)
    solve += [r.solve_time_s for r in recs if r.solver_status != "committed"]
    steps.append(s["steps"])
print(json.dumps({"steps": float(np.median(steps)), "median": float(np.median(solve)),
                  "p95": float(np.percentile(solve, 95))}))
"""


def _v1(path: str, name: str, seeds) -> dict:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    out = subprocess.run([sys.executable, "-c", V1_SCRIPT, path, name, json.dumps(list(seeds))],
                         capture_output=True, text=True, env=env, cwd=path, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["car_paper", "quad_paper", "car", "quad"])
    ap.add_argument("--reference-steps", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="numba threads of the rollout")
    ap.add_argument("--json", help="write the table as JSON")
    ap.add_argument("--v1", metavar="PATH", help="a checkout of version 1 to run beside")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0],
                    help="planner seeds; their episodes' planning times are pooled")
    args = ap.parse_args()
    rows = []
    hdr = (f"{'scenario':<11} {'h (ms)':>7} {'steps':>5} {'goal':>5} {'median':>8} {'p95':>8} "
           f"{'max':>8} {'<h/2':>5} {'<h':>4} {'ref/step':>9} {'ratio':>7} "
           f"{'certified':>9} {'no-cert med/p95':>16} {'v1 med/p95':>12}")
    print(hdr)
    for name in args.scenarios:
        scn = load_scenario(name)
        runs, per_run = _pooled(scn, args.seeds, args.threads)
        solve = np.concatenate(per_run)
        ref = dataclasses.replace(scn, gp=dataclasses.replace(scn.gp, bound="reference"),
                                  seed=args.seeds[0])
        _, rrecs, rsolve = _episode(ref, args.threads, steps=args.reference_steps)
        off = dataclasses.replace(scn, safety=dataclasses.replace(scn.safety, certify=False))
        off_runs, off_per_run = _pooled(off, args.seeds, args.threads)
        off_solve = np.concatenate(off_per_run)
        v1 = _v1(args.v1, name, args.seeds) if args.v1 else None
        first = per_run[0]  # the reference bound ran on the first seed's first steps
        k = min(len(rsolve), len(first))
        ratio = float(np.median(rsolve[:k]) / np.median(first[:k])) if k else float("nan")
        h_ms = scn.h * 1e3
        row = {
            "scenario": name, "h_ms": h_ms, "seeds": list(args.seeds),
            "steps": float(np.median([r["steps"] for r in runs])),
            "reached_goal": all(r["reached_goal"] for r in runs),
            "median_ms": float(np.median(solve) * 1e3), "p95_ms": float(np.percentile(solve, 95) * 1e3),
            "max_ms": float(solve.max() * 1e3),
            "reference_median_ms": float(np.median(rsolve) * 1e3), "reference_ratio": ratio,
            "unsafe_entries": sum(r["unsafe_entries"] for r in runs),
            "containment_violations": sum(r["containment"]["violations"] for r in runs),
            "return_certified_steps": sum(r.get("return_certified_steps") or 0 for r in runs),
            "fallback_steps": sum(r.get("fallback_steps") or 0 for r in runs),
            "nocert_steps": float(np.median([r["steps"] for r in off_runs])),
            "nocert_median_ms": float(np.median(off_solve) * 1e3),
            "nocert_p95_ms": float(np.percentile(off_solve, 95) * 1e3),
            "v1_steps": None if v1 is None else v1["steps"],
            "v1_median_ms": None if v1 is None else v1["median"] * 1e3,
            "v1_p95_ms": None if v1 is None else v1["p95"] * 1e3,
        }
        rows.append(row)
        print(f"{name:<11} {h_ms:>7.0f} {row['steps']:>5g} {str(row['reached_goal'])[0]:>5} "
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
