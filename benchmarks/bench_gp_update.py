"""Cost of a GP update and of the certified-bound rebuild, incremental vs version 1's refit.

Run::

    python benchmarks/bench_gp_update.py            # full tables
    python benchmarks/bench_gp_update.py --quick    # fewer repeats, a shorter stream

Version 1 (``GPLearner`` at commit ``c26a692``, loaded from git into this process) refits
scikit-learn from scratch at every update and rebuilds its envelope on a fine grid; the
current learner borders its Cholesky factor and updates the posterior on its envelope
nodes (``O(N^2 + N G)``), and at its ``max_obs`` cap also drops the most redundant
observation. Both are measured in the same run, on the quadrotor (1-D input ``z``, two
outputs) and the car (2-D input ``(X, Y)``, one output), with the case studies'
hyper-parameters, at N = 100, 500 (the default cap), 1,000 and 2,000 observations:

* ``update``: median time of ``update`` with one new observation at N (every one kept:
  ``novelty=None``, ``max_obs=None``);
* ``at cap``: the same with ``max_obs=N``, so each update also drops one observation;
* ``rebuild``: median time of ``TabulatedBound.from_bound(gp, domain, cells)``, what the
  loop rebuilds after each update (cells as the loop's defaults: 2000 and 120 x 120);
* the ratio of version 1's update + rebuild to the current one's.

Then a long stream (10,000 observations, a reflected random walk over the domain, like a
run that explores forever) with the default data rule, printing the kept size and the
per-step cost of update + rebuild (median, p99, max) per block of steps.

BLAS runs single-threaded (``--threads`` to change), as in the loop on the shared
two-core machine; the compiled kernels are single-threaded.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from safemm.box import Box
from safemm.gp import GPLearner
from safemm.tables import TabulatedBound

V1_COMMIT = "c26a692"
"""The last commit whose ``GPLearner`` refits scikit-learn at every update."""

QUAD = dict(sigma_f=5.0, length_scale=2.0, sigma_n=0.1, domain_lo=-3.0, domain_hi=13.0)
CAR = dict(sigma_f=0.01, length_scale=1.5, sigma_n=0.001, domain_lo=[-3.0, -7.0],
           domain_hi=[8.0, 7.0])
TABLE_CELLS = {"quad": (2000,), "car": (120, 120)}
QUAD_G1 = np.array([(-3, 3), (0, 1), (2, 4), (5, 4), (8, 5), (10, 3)], dtype=float)
QUAD_G2 = np.array([(10, 3), (5, 1), (2, 4), (0, 5), (-2, 5), (-7, 1), (-10, 6)], dtype=float)
CAR_ICE = np.array([(-2, 0, -0.01), (0, 0, -0.01), (1, 0, 0.1), (2, 1, 0.2), (5, 0, 0),
                    (5, 5, 0.2), (5, -5, -0.01), (7, 0, 0.1)], dtype=float)


def load_v1() -> type | None:
    """Version 1's ``GPLearner`` from git, or None when the history is not at hand."""
    root = Path(__file__).resolve().parents[1]
    try:
        src = subprocess.run(
            ["git", "show", f"{V1_COMMIT}:safemm/gp.py"], cwd=root, check=True,
            capture_output=True, text=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"version 1 not available ({exc}); its columns are left out", file=sys.stderr)
        return None
    mod = types.ModuleType("safemm_gp_v1")
    mod.__file__ = f"{V1_COMMIT}:safemm/gp.py"
    sys.modules[mod.__name__] = mod
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)  # the project's own history
    return mod.GPLearner


def truths():
    """The case studies' ground truths (GP means through anchor points)."""
    g1 = GPLearner(**QUAD, novelty=None).fit(QUAD_G1[:, :1], QUAD_G1[:, 1])
    g2 = GPLearner(**QUAD, novelty=None).fit(QUAD_G2[:, :1], QUAD_G2[:, 1])
    ice = GPLearner(**CAR, novelty=None).fit(CAR_ICE[:, :2], CAR_ICE[:, 2])
    return {
        "quad": lambda z: np.concatenate([g1.predict(z)[0], g2.predict(z)[0]], axis=-1),
        "car": lambda z: np.clip(ice.predict(z)[0], 0.0, 0.8),
    }


def data(system, n, rng, truth):
    params = QUAD if system == "quad" else CAR
    lo = np.atleast_1d(params["domain_lo"])
    hi = np.atleast_1d(params["domain_hi"])
    z = rng.uniform(lo, hi, (n, lo.size))
    w = truth(z) + params["sigma_n"] * rng.standard_normal(truth(z).shape)
    return params, Box(lo, hi), z, w


def timed_updates(gp, z, w, domain, cells):
    """Per update: (update s, rebuild s), one new observation each."""
    out = []
    for zi, wi in zip(z, w):
        t0 = time.perf_counter()
        gp.update(zi, wi)
        t1 = time.perf_counter()
        TabulatedBound.from_bound(gp, domain, cells)
        out.append((t1 - t0, time.perf_counter() - t1))
    return np.array(out)


def update_table(repeats, rng, truth, v1):
    print("\n## Update and rebuild at N observations (median ms), version 1 vs now, same run")
    print("| system | q | N | v1 update | v1 rebuild | update | at cap (+ drop) | rebuild "
          "| v1 / now (update + rebuild) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for system in ("quad", "car"):
        for n in (100, 500, 1000, 2000):
            k = repeats if n < 2000 else max(3, repeats // 2)
            params, dom, z, w = data(system, n + 3 * k + 1, rng, truth[system])
            cells = TABLE_CELLS[system]
            gp = GPLearner(**params, novelty=None, max_obs=None).fit(z[:n], w[:n])
            new = timed_updates(gp, z[n : n + 2 * k], w[n : n + 2 * k], dom, cells)[k:]
            cap = GPLearner(**params, novelty=None, max_obs=n).fit(z[:n], w[:n])
            at_cap = timed_updates(cap, z[n : n + 2 * k], w[n : n + 2 * k], dom, cells)[k:]
            if cap.n_dropped_ == 0:
                raise RuntimeError("the capped learner dropped nothing: not at its cap")
            nu, nr = np.median(new, axis=0) * 1e3
            cu = np.median(at_cap[:, 0]) * 1e3
            if v1 is None:
                old = "| - | - "
                ratio = "-"
            else:
                g1 = v1(**params).fit(z[:n], w[:n])
                reps = max(2, k // 3) if n >= 1000 else k
                ou, orb = np.median(
                    timed_updates(g1, z[n + 2 * k : n + 2 * k + reps],
                                  w[n + 2 * k : n + 2 * k + reps], dom, cells), axis=0) * 1e3
                old = f"| {ou:.1f} | {orb:.2f} "
                ratio = f"{(ou + orb) / (nu + nr):.0f}"
            print(f"| {system} | {dom.dim} | {n} {old}| {nu:.2f} | {cu:.2f} | {nr:.2f} | "
                  f"{ratio} |")


def stream_table(steps, rng, truth):
    print(f"\n## A stream of {steps} observations with the default data rule "
          "(update + rebuild per step, ms)")
    print("| system | steps | kept N | skipped | dropped | median | p99 | max |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    block = steps // 5
    for system in ("quad", "car"):
        params = QUAD if system == "quad" else CAR
        lo = np.atleast_1d(params["domain_lo"])
        hi = np.atleast_1d(params["domain_hi"])
        span = hi - lo
        walk = lo + 0.5 * span + np.cumsum(rng.normal(0.0, 0.02 * span, (steps, lo.size)), 0)
        z = lo + span - np.abs(np.mod(walk - lo, 2 * span) - span)  # reflected into the box
        w = truth[system](z) + params["sigma_n"] * rng.standard_normal(truth[system](z).shape)
        dom = Box(lo, hi)
        gp = GPLearner(**params).fit(z[:3], w[:3])
        for start in range(3, steps, block):
            t = timed_updates(gp, z[start : start + block], w[start : start + block], dom,
                              TABLE_CELLS[system]).sum(axis=1) * 1e3
            print(f"| {system} | {start + len(t)} | {gp.n_obs_} | {gp.n_skipped_} | "
                  f"{gp.n_dropped_} | {np.median(t):.2f} | {np.percentile(t, 99):.2f} | "
                  f"{t.max():.2f} |")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, shorter stream")
    ap.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-v1", action="store_true", help="skip version 1 (slow at N=2000)")
    args = ap.parse_args(argv)
    repeats = 6 if args.quick else 20
    rng = np.random.default_rng(args.seed)
    with threadpool_limits(args.threads):
        v1 = None if args.no_v1 else load_v1()
        truth = truths()
        warm = GPLearner(**QUAD, max_obs=5, novelty=None).fit(QUAD_G1[:5, :1], QUAD_G1[:5, 1])
        warm.update([1.0], [2.0])  # compiles (or loads) the kernels outside the timings
        print(f"BLAS threads: {args.threads}; repeats: {repeats}; version 1: "
              f"{'commit ' + V1_COMMIT if v1 is not None else 'not loaded'}")
        update_table(repeats, rng, truth, v1)
        stream_table(2000 if args.quick else 10000, rng, truth)


if __name__ == "__main__":
    main()
