"""Planar quadrotor climbing through an altitude-dependent wind to a goal box (paper
section V-B) on the MuJoCo plant, learning the wind online and never touching a pillar.

    python sims/quadrotor_wind.py                 # logs/safemm-quad-<time>.rrd + .mcap
    python sims/quadrotor_wind.py --serve         # live web viewer
    python sims/quadrotor_wind.py --scenario quad_paper   # the paper's ODE plant

Open the recording with ``rerun logs/safemm-quad-*.rrd``; replay the MCAP with
``safemm replay logs/quad-*.mcap``.
"""

import sys

from safemm.cli import sim_main


def main() -> int:
    return sim_main("quad")


if __name__ == "__main__":
    sys.exit(main())
