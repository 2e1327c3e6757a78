"""The hover sets of the base design against those of the faster pole sets (issue 18).

At stations under the reference wind (case study B), for each pole set of
:class:`safemm.hover.StationCertifier` and each band level certified for the station's
``|G|`` range, prints the set's half-height in ``z`` (what the band over the set's
altitudes grows with), its lateral half-width ``b`` and the roll acceleration's range
over it, and the half-height per unit of band. Certificates come from the disk cache
(``$SAFEMM_CACHE/hover``) when present.

    python benchmarks/bench_pole_sets.py [--z 0 0.5 1.0]
"""

from __future__ import annotations

import argparse

import numpy as np

from safemm.box import Box
from safemm.hover import StationCertifier, hover_law
from safemm.plants.truths import ReferenceWind
from safemm.systems import make_system


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--z", type=float, nargs="+", default=[0.0, 0.5, 1.0])
    args = ap.parse_args()
    u = Box(np.array([0.0, -2 * np.pi]), np.array([40.0, 2 * np.pi]))
    sc = StationCertifier(make_system("quadrotor"), u, ())
    wind = ReferenceWind()
    print("| z (m) | \\|G\\| range | poles | band | half-height z (m) | half-height / band | "
          "b (m) | u2 (rad/s^2) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for z in args.z:
        ff = wind(np.array([[z]]))[0]
        dg, levels = sc._levels_for(float(np.hypot(ff[0], sc.design.a_g - ff[1])))
        for beta, ell, d in levels:
            law = hover_law((0.0, z), ff, d, u)
            _, lo, hi = sc.station_set(law, ell)
            half = 0.5 * (hi - lo)
            print(f"| {z:g} | [{dg.g_lo:g}, {dg.g_hi:g}] | {d.poles} | {beta:g} | "
                  f"{half[2]:.3f} | {half[2] / beta:.2f} | {ell.radius[0]:.3f} | "
                  f"+-{ell.u_hi[1]:.2f} |")


if __name__ == "__main__":
    main()
