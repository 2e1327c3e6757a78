"""Cost of GP box bounds: certified tables against the reference's grid sampling.

Run::

    /work/venv/bin/python benchmarks/bench_gp_bounds.py            # full table
    /work/venv/bin/python benchmarks/bench_gp_bounds.py --quick    # fewer repeats

Prints, for the quadrotor (1-D input ``z``, two outputs) and the car (2-D input ``(X, Y)``,
one output) with the case studies' hyper-parameters and 20/50/100/200 observations:

* the median time per box of ``box_bounds`` in ``"certified"`` and ``"reference"`` mode,
  measured in the same run, and their ratio;
* the median time of ``update`` with one new observation (incremental: bordered factor,
  node posterior, tables) and of a full ``fit``;
* a sweep over the envelope's grid size: certified margin, tightness against the sampled
  band extreme, and update time (how the default ``cells`` was chosen; the per-update
  cost at larger N is in ``benchmarks/bench_gp_update.py``).

BLAS runs single-threaded (``--threads`` to change): the planner's calls are small and a
two-thread BLAS on a shared two-core machine mostly spins.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

from safemm.gp import GPLearner

QUAD = dict(sigma_f=5.0, length_scale=2.0, sigma_n=0.1, domain_lo=-3.0, domain_hi=13.0)
CAR = dict(sigma_f=0.01, length_scale=1.5, sigma_n=0.001, domain_lo=[-3.0, -7.0],
           domain_hi=[8.0, 7.0])
QUAD_G1 = np.array([(-3, 3), (0, 1), (2, 4), (5, 4), (8, 5), (10, 3)], dtype=float)
QUAD_G2 = np.array([(10, 3), (5, 1), (2, 4), (0, 5), (-2, 5), (-7, 1), (-10, 6)], dtype=float)
CAR_ICE = np.array([(-2, 0, -0.01), (0, 0, -0.01), (1, 0, 0.1), (2, 1, 0.2), (5, 0, 0),
                    (5, 5, 0.2), (5, -5, -0.01), (7, 0, 0.1)], dtype=float)


def truths():
    """The case studies' ground truths (GP means through anchor points)."""
    g1 = GPLearner(**QUAD).fit(QUAD_G1[:, :1], QUAD_G1[:, 1])
    g2 = GPLearner(**QUAD).fit(QUAD_G2[:, :1], QUAD_G2[:, 1])
    ice = GPLearner(**CAR).fit(CAR_ICE[:, :2], CAR_ICE[:, 2])

    def quad(z):
        return np.concatenate([g1.predict(z)[0], g2.predict(z)[0]], axis=-1)

    def car(z):
        return np.clip(ice.predict(z)[0], 0.0, 0.8)

    return quad, car


def data(system, n, rng, truth):
    params = QUAD if system == "quad" else CAR
    lo = np.atleast_1d(params["domain_lo"])
    hi = np.atleast_1d(params["domain_hi"])
    z = rng.uniform(lo, hi, (n, lo.size))
    w = truth(z) + params["sigma_n"] * rng.standard_normal((n, 1))
    return params, z, w


def boxes(rng, b, params, max_width):
    lo = np.atleast_1d(params["domain_lo"])
    hi = np.atleast_1d(params["domain_hi"])
    c = rng.uniform(lo, hi, (b, lo.size))
    half = 0.5 * rng.uniform(0.0, max_width, (b, lo.size))
    return np.clip(c - half, lo, hi), np.clip(c + half, lo, hi)


def median_time(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def query_table(repeats, rng, quad_truth, car_truth):
    print("\n## Per-box query time (median), certified vs reference, same run")
    print("| system | q | N | certified us/box (1024 boxes) | reference us/box | ratio |")
    print("| --- | --- | --- | --- | --- | --- |")
    for system, truth, max_w in (("quad", quad_truth, 1.0), ("car", car_truth, 0.5)):
        for n in (20, 50, 100, 200):
            params, z, w = data(system, n, rng, truth)
            gp = GPLearner(**params).fit(z, w)
            lo, hi = boxes(rng, 1024, params, max_w)
            nref = 256 if system == "quad" else 64
            t_c = median_time(lambda: gp.box_bounds(lo, hi), 5 * repeats) / 1024
            t_r = median_time(
                lambda: gp.box_bounds(lo[:nref], hi[:nref], mode="reference"), repeats
            ) / nref
            q = gp.Z_.shape[1]
            print(f"| {system} | {q} | {n} | {t_c * 1e6:.3f} | {t_r * 1e6:.1f} | "
                  f"{t_r / t_c:.0f} |")


def rebuild_table(repeats, rng, quad_truth, car_truth):
    print("\n## Update time (median): update() with one observation vs a full fit()")
    print("| system | N | update ms | fit ms | ratio |")
    print("| --- | --- | --- | --- | --- |")
    for system, truth in (("quad", quad_truth), ("car", car_truth)):
        for n in (20, 50, 100, 200):
            params, z, w = data(system, n + 1, rng, truth)
            t_u = []
            for _ in range(repeats):
                gp = GPLearner(**params, novelty=None).fit(z[:n], w[:n])  # keep it
                t = time.perf_counter()
                gp.update(z[n], w[n])
                t_u.append(time.perf_counter() - t)
            t_f = median_time(lambda: GPLearner(**params).fit(z, w), repeats)
            tu = float(np.median(t_u))
            print(f"| {system} | {n} | {tu * 1e3:.1f} | {t_f * 1e3:.1f} | {t_f / tu:.1f} |")


def cells_table(repeats, rng, quad_truth, car_truth):
    print("\n## Envelope grid sweep at N = 100 and 200: margin, tightness, update time")
    print("| system | cells/axis | N | margin | gap median | gap max | update ms |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    sweeps = (("quad", quad_truth, (100, 200, 400, 1000, 2000)),
              ("car", car_truth, (20, 30, 40, 60, 120)))
    for system, truth, cells_list in sweeps:
        for n in (100, 200):
            params, z, w = data(system, n + 1, rng, truth)
            lo, hi = boxes(rng, 300, params, 1.0)
            q = lo.shape[1]
            per = 200 if q == 1 else 30
            s = np.linspace(0.0, 1.0, per)
            idx = np.stack(np.meshgrid(*([np.arange(per)] * q), indexing="ij"), -1)
            pts = lo[:, None, :] + (hi - lo)[:, None, :] * s[idx.reshape(-1, q)][None]
            ref = GPLearner(**params).fit(z, w)
            mean, sd = ref._factor.posterior(pts.reshape(-1, q))
            band_min = (mean - 3.0 * sd).reshape(len(lo), -1, mean.shape[1]).min(1)
            for cells in cells_list:
                gp = GPLearner(**params, cells=cells).fit(z[:n], w[:n])
                t_u = []
                for _ in range(repeats):
                    g = GPLearner(**params, cells=cells, novelty=None).fit(z[:n], w[:n])
                    t = time.perf_counter()
                    g.update(z[n], w[n])
                    t_u.append(time.perf_counter() - t)
                wl, _ = g.box_bounds(lo, hi)
                gap = band_min - wl
                if np.any(gap < 0):
                    raise RuntimeError(f"certified bound violated by {-gap.min():g}")
                print(f"| {system} | {cells} | {n} | {np.round(g.margin_, 4).tolist()} | "
                      f"{np.median(gap):.4f} | {gap.max():.4f} | "
                      f"{np.median(t_u) * 1e3:.1f} |")
                del gp


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    ap.add_argument("--threads", type=int, default=1, help="BLAS threads (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    repeats = 3 if args.quick else 9
    rng = np.random.default_rng(args.seed)
    with threadpool_limits(args.threads):
        quad_truth, car_truth = truths()
        print(f"BLAS threads: {args.threads}; repeats: {repeats}")
        query_table(repeats, rng, quad_truth, car_truth)
        rebuild_table(repeats, rng, quad_truth, car_truth)
        cells_table(max(3, repeats // 3), rng, quad_truth, car_truth)


if __name__ == "__main__":
    main()
