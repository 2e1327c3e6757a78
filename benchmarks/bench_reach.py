"""Reachable-tube rollouts: time per candidate input sequence.

    python benchmarks/bench_reach.py [--repeats 7]

The quadrotor's tube over its horizon (5 steps x 8 sub-steps) and the car's (4 x 7), one
sequence and 1024 at once, certified integrator on the certified GP bound (cell tables),
numpy implementation vs the compiled (numba) twin with 1 and 2 threads in both layouts
(``aos``: one sequence at a time, version 1's kernel; ``soa``: blocks of
``_kernels.BLOCK`` sequences, the loop over sequences innermost), the ``scored`` kernel
the planner runs (``soa`` fused with the scoring against the goal and the unsafe boxes:
no tube written, ``_kernels.run_scored``; its ``x aos`` column compares it with the
per-sequence rollout followed by the scoring pass), and the paper's RK4 (numpy) for
reference. Prints medians and the ratios to the numpy certified baseline and
to the per-sequence (``aos``) kernel, all measured in the same run; the two layouts are
timed alternately, repeat by repeat, so that load from other processes hits both alike
(the medians are still only as good as the machine is quiet: run with more repeats on a
loaded machine). Then the tightness: median final-box width of the certified tube with 0,
1 and 3 enclosure contractions, relative to the (unsound) RK4 tube.
"""

import argparse
import time

import numba
import numpy as np
from threadpoolctl import threadpool_limits

import safemm.reach as reach
from safemm import Box, _kernels
from safemm.gp import GPLearner
from safemm.loop import build_episode
from safemm.plants import ReferenceWind, reference_ice
from safemm.reach import reach_tube, rollout_scores
from safemm.scenario import load_scenario
from safemm.tables import TabulatedBound


def _setup(name):
    scn = load_scenario(name)
    system = scn.system_obj()
    g = scn.gp
    gp = GPLearner(sigma_f=g.sigma_f, length_scale=g.length_scale, sigma_n=g.sigma_n,
                   beta=g.beta, domain_lo=g.domain_lo, domain_hi=g.domain_hi)
    rng = np.random.default_rng(0)
    q = len(system.gp_inputs)
    z = rng.uniform(g.domain_lo, g.domain_hi, size=(60, q))
    truth = ReferenceWind() if system.name == "quadrotor" else reference_ice()
    gp.fit(z, truth(z))
    cells = (2000,) if q == 1 else (120, 120)
    table = TabulatedBound.from_bound(gp, Box(g.domain_lo, g.domain_hi), cells)
    U = rng.uniform(scn.input_box.lo, scn.input_box.hi, size=(1024, scn.horizon, system.m))
    if system.name == "quadrotor":
        U = 0.5 * U + np.array([10.0, 0.0])
        U = np.clip(U, scn.input_box.lo, scn.input_box.hi)
    return scn, system, table, U


def _time(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.min(ts))


def _time_layouts(fns, repeats):
    """Median and best time of each of ``fns`` (name -> (layout, callable)) under its
    kernel layout, alternating repeat by repeat. Each keeps its last result alive while
    it runs again, as the planner keeps its best candidate's tube: a kernel that writes
    its tubes then writes to memory that is not in the cache."""
    ts = {name: [] for name in fns}
    keep = {}
    default = _kernels.LAYOUT
    try:
        for name, (layout, fn) in fns.items():
            _kernels.LAYOUT = layout
            keep[name] = fn()
        for _ in range(repeats):
            for name, (layout, fn) in fns.items():
                _kernels.LAYOUT = layout
                t0 = time.perf_counter()
                keep[name] = fn()
                ts[name].append(time.perf_counter() - t0)
    finally:
        _kernels.LAYOUT = default
    return {name: (float(np.median(t)), float(np.min(t))) for name, t in ts.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    print(f"median of {args.repeats} repeats (compiled) and {max(2, args.repeats // 2)} (numpy); "
          f"SoA block of {_kernels.BLOCK} sequences, default layout {_kernels.LAYOUT!r}")
    print("us/sequence: median (best) over the repeats; ratios of the medians")
    print(f"{'system':<10} {'N':>5} {'variant':<28} {'us/sequence':>18} {'x numpy':>8} {'x aos':>6}")
    for name in ("quad_paper", "car_paper"):
        scn, system, table, U = _setup(name)
        x0 = Box.point(scn.x0)
        spec = build_episode(scn).planner._spec("goal")
        for n in (1, 1024):
            u = U[:n]

            def run(backend, method="certified"):
                return lambda: reach_tube(system, table, x0, u, scn.h, scn.substeps, method,
                                          backend=backend)

            def run_scored():
                return rollout_scores(system, table, x0, u, scn.h, scn.substeps, spec)

            base = _time(run("numpy"), max(2, args.repeats // 2))
            rows = [("numpy certified", base, None)]
            base = base[0]
            for threads in (1, 2):
                numba.set_num_threads(threads)
                ts = _time_layouts({"aos": ("aos", run("compiled")),
                                    "soa": ("soa", run("compiled")),
                                    "scored": ("soa", run_scored)}, args.repeats)
                for layout, t in ts.items():
                    rows.append((f"compiled {layout}, {threads} thread(s)", t, ts["aos"]))
            rows.append(("numpy rk4 (paper)", _time(run("numpy", "rk4"), max(2, args.repeats // 2)),
                         None))
            for label, t, aos in rows:
                (t, best) = t
                vs = f"{aos[0] / t:>6.2f}" if aos is not None else f"{'':>6}"
                us = f"{t / n * 1e6:.1f} ({best / n * 1e6:.1f})"
                print(f"{system.name:<10} {n:>5} {label:<28} {us:>18} {base / t:>8.1f} {vs}")
    print(f"\n{'system':<10} {'contractions':>12} {'width / rk4 width (median over states)':>40}")
    for name in ("quad_paper", "car_paper"):
        scn, system, table, U = _setup(name)
        u = U[:256]
        x0 = Box.point(scn.x0)
        rk4 = reach_tube(system, table, x0, u, scn.h, scn.substeps, "rk4")
        w_rk4 = rk4.hi[:, -1] - rk4.lo[:, -1]
        default = reach.CONTRACTIONS
        for c in (0, 1, 3):
            reach.CONTRACTIONS = c
            t = reach_tube(system, table, x0, u, scn.h, scn.substeps, backend="compiled")
            w = t.hi[:, -1] - t.lo[:, -1]
            rel = np.where(w_rk4 > 1e-9, w / np.where(w_rk4 > 1e-9, w_rk4, 1.0), np.nan)
            ratio = np.nanmedian(rel[t.certified], axis=0)
            print(f"{system.name:<10} {c:>12} {np.array2string(ratio, precision=2):>40}")
        reach.CONTRACTIONS = default


if __name__ == "__main__":
    with threadpool_limits(1):
        main()
