"""The quadrotor's certified hover sets against the band they are certified for (issue 18).

For each ``|G|`` range of :class:`safemm.hover.StationCertifier` and each band level
(m/s^2, both wind channels in the hover frame), prints whether
:func:`safemm.hover.certify_hover` certifies a set, its half-widths in the hover frame
``(b, vb, a_a, va)`` and in roll (rad, at the range's smallest ``|G|``), the thrust and
roll-acceleration ranges over it, the growths also certified, and the verification time
(median of ``--repeats``, no disk cache).

    python benchmarks/bench_invariant.py [--repeats 3] [--bands 0.02 0.08 0.16 0.32 0.4]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from safemm.hover import HoverDesign, certify_hover

RANGES = ((4.0, 4.5), (4.5, 5.25), (5.25, 6.0), (6.0, 7.0), (7.0, 9.0), (9.0, 11.0), (11.0, 14.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--bands", type=float, nargs="+", default=[0.02, 0.08, 0.16, 0.32, 0.40])
    args = ap.parse_args()
    base = HoverDesign()
    print(f"poles {base.poles}, cells {base.cells}, |G| cells {base.g_cells}, "
          "residual 1e-4 on (vy, vz, omega)', sample-and-hold 1 ms")
    print("| |G| (m/s^2) | band | certified | b, vb, a_a, va | roll (rad) | u1 | u2 | grown | time (s) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for g_lo, g_hi in RANGES:
        d = dataclasses.replace(base, g_lo=g_lo, g_hi=g_hi)
        for beta in args.bands:
            times, out = [], None
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                out = certify_hover(d, beta, residual=[1e-4, 1e-4, 1e-4])
                times.append(time.perf_counter() - t0)
            t = float(np.median(times))
            if isinstance(out, str):
                print(f"| [{g_lo}, {g_hi}] | {beta} | no: {out} | | | | | | {t:.2f} |")
                continue
            r = out.radius
            grown = max((s for s, _, _ in out.grown), default=1.0)
            print(f"| [{g_lo}, {g_hi}] | {beta} | yes | {np.round(r[:4], 3).tolist()} | "
                  f"{r[4] / g_lo:.3f} | [{out.u_lo[0]:.2f}, {out.u_hi[0]:.2f}] | "
                  f"[{out.u_lo[1]:.2f}, {out.u_hi[1]:.2f}] | x{grown:g} | {t:.2f} |")


if __name__ == "__main__":
    main()
