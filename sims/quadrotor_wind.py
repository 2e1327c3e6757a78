"""Planar quadrotor climbing through an altitude-dependent wind to a goal box (paper
section V-B) on the MuJoCo plant, learning the wind online and never touching a pillar.

    python sims/quadrotor_wind.py                 # logs/safemm-quad-<time>.rrd + .mcap
    python sims/quadrotor_wind.py --serve         # live web viewer
    python sims/quadrotor_wind.py --scenario quad_paper   # the paper's ODE plant

Open the recording with ``rerun logs/safemm-quad-*.rrd``; replay the MCAP with
``safemm replay logs/quad-*.mcap``.
"""

import sys

from safemm.cli import main as safemm_main


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    name = "quad"
    if "--scenario" in argv and not argv[argv.index("--scenario") + 1].endswith(".toml"):
        i = argv.index("--scenario")
        name = argv.pop(i + 1)
        argv.pop(i)
    return safemm_main(["run", name, *argv] if "--scenario" not in argv else ["run", *argv])


if __name__ == "__main__":
    sys.exit(main())
