"""A car crossing an icy road between obstacles to a goal area (paper section V-A) on the
MuJoCo plant (time-rescaled units), learning where the ice is and never hitting a block.

    python sims/car_icy_road.py                   # logs/safemm-car-<time>.rrd + .mcap
    python sims/car_icy_road.py --serve           # live web viewer
    python sims/car_icy_road.py --scenario car_paper      # the paper's ODE plant and units

Open the recording with ``rerun logs/safemm-car-*.rrd``; replay the MCAP with
``safemm replay logs/car-*.mcap``.
"""

import sys

from safemm.cli import main as safemm_main


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    name = "car"
    if "--scenario" in argv and not argv[argv.index("--scenario") + 1].endswith(".toml"):
        i = argv.index("--scenario")
        name = argv.pop(i + 1)
        argv.pop(i)
    return safemm_main(["run", name, *argv] if "--scenario" not in argv else ["run", *argv])


if __name__ == "__main__":
    sys.exit(main())
