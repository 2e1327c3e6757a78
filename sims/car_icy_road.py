"""A car crossing an icy road between obstacles to a goal area (paper section V-A) on the
MuJoCo plant (time-rescaled units), learning where the ice is and never hitting a block.

    python sims/car_icy_road.py                   # logs/safemm-car-<time>.rrd + .mcap
    python sims/car_icy_road.py --serve           # live web viewer
    python sims/car_icy_road.py --scenario car_paper      # the paper's ODE plant and units

Open the recording with ``rerun logs/safemm-car-*.rrd``; replay the MCAP with
``safemm replay logs/car-*.mcap``.
"""

import sys

from safemm.cli import sim_main


def main() -> int:
    return sim_main("car")


if __name__ == "__main__":
    sys.exit(main())
