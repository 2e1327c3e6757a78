"""How wide a wind band the quadrotor's station keeping can be certified for, and how
wide the band the planner hands it actually is.

Run::

    python benchmarks/bench_quad_certificate.py

Two tables:

* **Invariant box vs band.** For wind bands ``+-dw`` around the feed-forward of
  ``tests/test_certify.py`` (``(0.95, 5.26)`` m/s^2, hover point ``(-3, -1)``, the
  ``quad_paper`` scenario's input box and safe set), whether
  :meth:`safemm.certify.ReturnCertifier.invariant_box` finds a certified
  forward-invariant box, its widths in the states and the time it took.
* **The band at the hover altitude.** The GP of a scenario (``quad_paper``: the
  paper's ``sigma_n = 0.1``; the same with ``sigma_n = 0.001``) after ``N``
  observations at altitudes around ``z = -1`` m (noise-free truth, spread 0.05 m),
  queried through the loop's tables over ``z in [-1.05, -0.95]``: the half-widths of
  the ``(w1, w2)`` band that the certificate would have to survive, and the number of
  observations the GP's data rule kept.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from safemm.certify import ReturnCertifier
from safemm.loop import _bound_for, build_episode
from safemm.reach import IntervalBound
from safemm.safety import make_safety
from safemm.scenario import load_scenario

WIND_FF = (0.95, 5.26)
"""Feed-forward wind of the invariant-box table (m/s^2)."""
TARGET = (-3.0, -1.0)
"""Hover point (y, z) of the invariant-box table (m)."""


def invariant_table(bands) -> None:
    scn = load_scenario("quad_paper")
    system = scn.system_obj()
    policy = make_safety(system, scn.h, scn.input_box, scn.safe, wind_ff=WIND_FF,
                         target=TARGET)
    cert = ReturnCertifier(system, policy, scn.unsafe, scn.safe)
    print("| band dw (m/s^2) | invariant box | widths (y, vy, z, vz, theta, omega) | ms |")
    print("|---|---|---|---|")
    for dw in bands:
        bound = IntervalBound(np.array(WIND_FF) - dw, np.array(WIND_FF) + dw)
        t0 = time.perf_counter()
        inv = cert.invariant_box(bound)
        ms = 1e3 * (time.perf_counter() - t0)
        widths = "-" if inv is None else ", ".join(f"{v:.3f}" for v in inv[2] - inv[1])
        print(f"| {dw:g} | {'yes' if inv is not None else 'no'} | {widths} | {ms:.0f} |")


def band_table(counts, sigma_ns, seed: int) -> None:
    print()
    print("| scenario | sigma_n | observations fed | kept | band half-width (w1, w2) |")
    print("|---|---|---|---|---|")
    for sn in sigma_ns:
        scn = load_scenario("quad_paper")
        scn = dataclasses.replace(scn, gp=dataclasses.replace(scn.gp, sigma_n=sn))
        ep = build_episode(scn)
        rng = np.random.default_rng(seed)
        fed = 0
        for n in counts:
            while fed < n:
                z = np.array([-1.0 + 0.05 * rng.standard_normal()])
                w = np.asarray(ep.plant.truth(z[None]), float).reshape(-1)
                ep.gp.update(z, w)
                fed += 1
            lo, hi = _bound_for(ep).box_bounds(np.array([[-1.05]]), np.array([[-0.95]]))
            half = 0.5 * (np.asarray(hi, float)[0] - np.asarray(lo, float)[0])
            print(f"| {scn.name} | {sn:g} | {fed} | {ep.gp.n_obs_} | "
                  f"{half[0]:.4f}, {half[1]:.4f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    invariant_table([0.005, 0.01, 0.02, 0.03, 0.05, 0.1, 0.3])
    band_table([0, 10, 30, 100, 300], [0.1, 0.001], args.seed)


if __name__ == "__main__":
    main()
