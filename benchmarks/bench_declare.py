"""Declared systems (safemm.declare) against the hand-derived built-ins.

    python benchmarks/bench_declare.py [--repeats 5]

1. Inclusion width of the declared car and quadrotor relative to the hand-derived
   decompositions of eqs. (16) and (24) on random boxes (natural and centred forms).
2. Time of one embedding evaluation (both corners) for 1,024 boxes.
3. Reachable tubes of the paper scenarios (1 and 1,024 sequences, certified GP bound on
   cell tables): declared (numpy tape) vs hand-derived numpy vs the compiled twin, and
   the final-box widths of declared over hand-derived.
4. Generated vs hand-written compiled kernels (safemm.codegen vs safemm._kernels, SoA
   layout, 1 thread): us per sequence at 1 and 1,024 sequences, median and best of the
   repeats, the two timed alternately in the same run; whether the generated tubes are
   the declared system's numpy tubes bit for bit, and their final widths over the
   hand-written kernel's. ``--generated-only`` runs this part alone.
"""

import argparse
import time

import numba
import numpy as np
from threadpoolctl import threadpool_limits

from safemm import Box
from safemm.declare import declare_car, declare_quadrotor
from safemm.gp import GPLearner
from safemm.plants import ReferenceWind, reference_ice
from safemm.reach import embedding, reach_tube
from safemm.scenario import load_scenario
from safemm.tables import TabulatedBound


def _time(fn, repeats):
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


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
        U = np.clip(0.5 * U + np.array([10.0, 0.0]), scn.input_box.lo, scn.input_box.hi)
    return scn, system, table, U


def widths(hand, declared, rng, n_box=4000):
    c = rng.uniform(-3, 3, size=(n_box, hand.n))
    r = 10.0 ** rng.uniform(-4, 0, size=(n_box, hand.n))
    wc = rng.uniform(-0.5, 0.5, size=(n_box, hand.p))
    wr = 10.0 ** rng.uniform(-4, -0.5, size=(n_box, hand.p))
    lo, hi, wl, wh = c - r, c + r, wc - wr, wc + wr
    u = rng.uniform(hand.input_box.lo, hand.input_box.hi, size=(n_box, hand.m))
    h = hand.d(hi, u, wh, lo, wl) - hand.d(lo, u, wl, hi, wh)
    nat = np.subtract(*declared.natural_inclusion(lo, hi, u, wl, wh)[::-1])
    cen = np.subtract(*declared.centred_inclusion(lo, hi, u, wl, wh)[::-1])
    ok = h > 0
    return (np.array([np.median(nat[ok[:, i], i] / h[ok[:, i], i]) if ok[:, i].any() else np.nan
                      for i in range(hand.n)]),
            np.array([np.max(nat[ok[:, i], i] / h[ok[:, i], i]) if ok[:, i].any() else np.nan
                      for i in range(hand.n)]),
            np.array([np.median(cen[ok[:, i], i] / h[ok[:, i], i]) if ok[:, i].any() else np.nan
                      for i in range(hand.n)]))


def _alternate(fns, repeats):
    """Median and best time of each of ``fns`` (a dict), timed alternately."""
    for fn in fns.values():
        fn()
    ts = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t0)
    return {k: (float(np.median(t)), float(np.min(t))) for k, t in ts.items()}


def generated(repeats):
    numba.set_num_threads(1)
    pairs = {"quad_paper": declare_quadrotor, "car_paper": declare_car}
    print("4. generated vs hand-written compiled kernel (SoA, 1 thread), us/sequence: "
          f"median (best) of {repeats}")
    print(f"{'system':<10} {'N':>5} {'hand-written':>16} {'generated':>16} {'x median':>9} "
          f"{'x best':>7}")
    for name, make in pairs.items():
        scn, hand, table, U = _setup(name)
        declared = make(hand.params)
        x0 = Box.point(scn.x0)
        for n in (1, 1024):
            u = U[:n]
            t = _alternate({
                s: (lambda s=s: reach_tube(s, table, x0, u, scn.h, scn.substeps,
                                           backend="compiled"))
                for s in (hand, declared)}, repeats)
            (th, bh), (tg, bg) = t[hand], t[declared]
            print(f"{hand.name:<10} {n:>5} {th / n * 1e6:>7.2f} ({bh / n * 1e6:>6.2f}) "
                  f"{tg / n * 1e6:>7.2f} ({bg / n * 1e6:>6.2f}) {tg / th:>9.2f} {bg / bh:>7.2f}")
        a = reach_tube(declared, table, x0, U, scn.h, scn.substeps, backend="numpy")
        g = reach_tube(declared, table, x0, U, scn.h, scn.substeps, backend="compiled")
        k = reach_tube(hand, table, x0, U, scn.h, scn.substeps, backend="compiled")
        same = all(np.array_equal(getattr(a, f), getattr(g, f))
                   for f in ("lo", "hi", "enc_lo", "enc_hi", "certified"))
        ok = g.certified & k.certified
        wg, wk = (g.hi - g.lo)[ok, -1], (k.hi - k.lo)[ok, -1]
        rel = np.where(wk > 0, wg / np.where(wk > 0, wk, 1.0), 1.0)
        print(f"{'':<10} generated = declared numpy tube bit for bit: {same}; final width "
              f"generated / hand-written: max {np.max(rel) - 1:+.2e}, min {np.min(rel) - 1:+.2e}"
              f" (relative); certified {int(g.certified.sum())} / {int(k.certified.sum())} "
              "of 1024")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--generated-only", action="store_true",
                    help="only part 4 (generated vs hand-written kernels)")
    args = ap.parse_args()
    if args.generated_only:
        generated(args.repeats)
        return
    rng = np.random.default_rng(0)
    pairs = {"car_paper": declare_car, "quad_paper": declare_quadrotor}
    print("1. inclusion width / hand-derived width, per state (median; max; centred median)")
    for name, make in pairs.items():
        hand = load_scenario(name).system_obj()
        declared = make(hand.params)
        med, mx, cen = widths(hand, declared, rng)
        print(f"{hand.name:<10} natural median {np.array2string(med, precision=12)}")
        print(f"{'':<10} natural max    {np.array2string(mx, precision=12)}")
        print(f"{'':<10} centred median {np.array2string(cen, precision=3)}")
    print("\n2. embedding (both corners), 1024 boxes")
    for name, make in pairs.items():
        scn, hand, table, _ = _setup(name)
        declared = make(hand.params)
        lo = np.tile(scn.x0, (1024, 1)) - 0.1
        hi = lo + 0.2
        u = np.tile(scn.input_box.center, (1024, 1))
        t_h = _time(lambda: embedding(hand, table, lo, hi, u), args.repeats)
        def fresh():
            declared._memo.clear()  # time the inclusion, not the memo of the last box
            return embedding(declared, table, lo, hi, u)

        t_d = _time(fresh, args.repeats)
        print(f"{hand.name:<10} hand {t_h * 1e3:7.2f} ms   declared {t_d * 1e3:7.2f} ms   "
              f"x{t_d / t_h:.1f}")
    print(f"\n3. tubes  {'system':<10} {'N':>5} {'variant':<18} {'us/seq':>9} {'x hand numpy':>12}")
    for name, make in pairs.items():
        scn, hand, table, U = _setup(name)
        declared = make(hand.params)
        x0 = Box.point(scn.x0)
        for n in (1, 1024):
            u = U[:n]

            def run(system, backend):
                return lambda: reach_tube(system, table, x0, u, scn.h, scn.substeps,
                                          backend=backend)

            base = _time(run(hand, "numpy"), args.repeats)
            rows = [("hand numpy", base), ("hand compiled", _time(run(hand, "compiled"), args.repeats)),
                    ("declared (tape)", _time(run(declared, "numpy"), args.repeats))]
            for label, t in rows:
                print(f"{'':<9} {hand.name:<10} {n:>5} {label:<18} {t / n * 1e6:>9.1f} "
                      f"{t / base:>12.2f}")
        a = reach_tube(hand, table, x0, U[:256], scn.h, scn.substeps, backend="numpy")
        b = reach_tube(declared, table, x0, U[:256], scn.h, scn.substeps)
        ok = a.certified & b.certified
        wa, wb = (a.hi - a.lo)[ok, -1], (b.hi - b.lo)[ok, -1]
        rel = np.where(wa > 0, wb / np.where(wa > 0, wa, 1.0), 1.0)
        print(f"{'':<9} {hand.name:<10} final width declared / hand: max "
              f"{np.max(rel):.12f}, min {np.min(rel):.12f}; certified {int(a.certified.sum())} "
              f"/ {int(b.certified.sum())} of 256")
    print()
    generated(args.repeats)


if __name__ == "__main__":
    with threadpool_limits(1):
        main()
