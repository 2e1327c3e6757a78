"""A boat crossing a river from its pier to a dock between rocks on the MuJoCo plant
(issue 12's worked user system, ``safemm/examples/boat.py``), learning the current
across the river online and holding station at the pier when no certified plan is found.

    python sims/boat_river.py                     # logs/safemm-boat-<time>.rrd + .mcap
    python sims/boat_river.py --serve             # live web viewer
    python sims/boat_river.py --scenario boat_ode # the declared ODE plant

Open the recording with ``rerun logs/safemm-boat-*.rrd``; replay the MCAP with
``safemm replay logs/boat-*.mcap``.
"""

import sys

from safemm.cli import sim_main


def main() -> int:
    return sim_main("boat")


if __name__ == "__main__":
    sys.exit(main())
