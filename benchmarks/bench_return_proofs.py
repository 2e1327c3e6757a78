"""Return proofs compiled against numpy (``safemm._certify_kernel``): one face-slope check
of ``ReturnCertifier`` on 1 and 8 boxes, and whole runs of a scenario, each both ways in
one process.

    python benchmarks/bench_return_proofs.py                    # checks: 3 declared systems, boat
    python benchmarks/bench_return_proofs.py --runs boat_ode --seeds 0 1 2 3 4

The declared systems are ``tests/scenarios/auto/<name>.toml``; ``--runs`` takes a built-in
scenario name or a scenario file. Medians of 20 repeats (checks), the planning median and
p95 of each run.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

AUTO = Path(__file__).resolve().parent.parent / "tests" / "scenarios" / "auto"


def _checks(names) -> None:
    import numpy as np

    from safemm.loop import _bound_for, build_episode
    from safemm.scenario import load_scenario

    print("| scenario | boxes | compiled (ms) | numpy (ms) | ratio |")
    print("| --- | --- | --- | --- | --- |")
    for name in names:
        path = AUTO / f"{name}.toml"
        ep = build_episode(load_scenario(path if path.exists() else name))
        cert, bound = ep.certifier, _bound_for(ep)
        n = cert.system.n
        rng = np.random.default_rng(0)
        zc = rng.normal(size=(8, n)) * 1.5
        zr = np.abs(rng.normal(size=(8, n))) * 0.3
        a = rng.normal(size=(8, n))
        b = a + np.abs(rng.normal(size=(8, n)))
        tau = np.full((8, 1), 0.1)
        compiled = cert._compiled
        for k in (1, 8):
            times = []
            for c in (compiled, None):
                cert._compiled = c
                args = (bound, zc[:k] - zr[:k], zc[:k] + zr[:k], a[:k], b[:k], tau[:k])
                cert._slopes(*args)
                t = []
                for _ in range(20):
                    t0 = time.perf_counter()
                    cert._slopes(*args)
                    t.append(time.perf_counter() - t0)
                times.append(1e3 * float(np.median(t)))
            cert._compiled = compiled
            print(f"| {name} | {k} | {times[0]:.3f} | {times[1]:.3f} | "
                  f"{times[1] / times[0]:.1f} |", flush=True)


def _runs(name, seeds) -> None:
    from bench_auto_systems import row  # the same table row (this script's folder)

    from safemm import certify
    from safemm.loop import run_scenario
    from safemm.scenario import load_scenario

    base = load_scenario(name)
    print("| proofs | seed | reached | steps | goal / explore / fallback | unsafe | containment "
          "violations | uncertified fallback | planning median / p95 (ms) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    before = certify.ReturnCertifier.COMPILED
    try:
        for compiled in (True, False):
            certify.ReturnCertifier.COMPILED = compiled
            for seed in seeds:
                s = run_scenario(dataclasses.replace(base, seed=seed), progress=False)
                print(row("compiled" if compiled else "numpy", seed, s), flush=True)
    finally:
        certify.ReturnCertifier.COMPILED = before


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checks", nargs="+", default=["drag_di", "rover", "gantry", "boat_ode"],
                    help="declared systems (tests/scenarios/auto) or scenarios")
    ap.add_argument("--runs", help="a scenario to run both ways (skips the checks)")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    args = ap.parse_args()
    if args.runs:
        _runs(args.runs, args.seeds)
    else:
        _checks(args.checks)


if __name__ == "__main__":
    main()
