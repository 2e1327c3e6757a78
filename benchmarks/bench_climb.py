"""Climbs (``safemm.climb``) in the closed loop: the quadrotor with certified returns at
moving stations (``[safety] certify = true, returns = "stations"``, ``[gp] novelty =
0.2``) over winds and starts: goal reached, steps, climbs, unsafe entries, uncertified
fallback steps, containment, final altitude, largest roll, planning median.

    python benchmarks/bench_climb.py                          # the table of docs/invariant_sets.md
    python benchmarks/bench_climb.py --scenario quad --physical --winds gradient --starts -3

Winds: ``reference`` (case study B), ``constant`` (``tests/_const_wind.py``), ``gradient``
(``tests/_gradient_wind.py``). A start is the ``y`` of ``x0`` (``y = 0`` is under the
pillar).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

TESTS = Path(__file__).resolve().parent.parent / "tests"
WINDS = {"reference": "reference_wind", "constant": f"{TESTS / '_const_wind.py'}:wind",
         "gradient": f"{TESTS / '_gradient_wind.py'}:wind"}


def main() -> None:
    import numpy as np

    from safemm.loop import run_scenario
    from safemm.scenario import load_scenario

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="quad_paper")
    ap.add_argument("--winds", nargs="+", default=["gradient", "constant", "reference"],
                    choices=sorted(WINDS))
    ap.add_argument("--starts", nargs="+", type=float, default=[-3.0, 0.0])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--novelty", type=float, default=0.2)
    ap.add_argument("--physical", action="store_true",
                    help="thrust u1 in [0, u1_max] instead of the paper's [-u1_max, u1_max]")
    args = ap.parse_args()
    print("| wind | start y (m) | seed | reached | steps | climbs | fallback | unsafe | "
          "uncertified fallback | containment violations | z at the end (m) | largest "
          "\\|theta\\| (rad) | planning median (ms) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    base = load_scenario(args.scenario)
    if args.physical:
        from safemm.box import Box

        lo = base.input_box.lo.copy()
        lo[0] = 0.0
        base = dataclasses.replace(base, input_box=Box(lo, base.input_box.hi))
    for wind in args.winds:
        for y0 in args.starts:
            for seed in args.seeds:
                x0 = list(base.x0)
                x0[0] = y0
                scn = dataclasses.replace(
                    base, truth=WINDS[wind], seed=seed, x0=tuple(x0), max_steps=args.steps,
                    gp=dataclasses.replace(base.gp, novelty=args.novelty),
                    safety=dataclasses.replace(base.safety, certify=True, returns="stations"))
                seen = {"climbs": 0, "theta": 0.0, "z": float("nan")}

                def on_step(rec, seen=seen):
                    seen["climbs"] += any(e.startswith("climb:") for e in rec.events)
                    seen["theta"] = max(seen["theta"], float(np.max(np.abs(rec.plant_path[:, 4]))))
                    seen["z"] = float(rec.x_next[2])

                s = run_scenario(scn, progress=False, on_step=on_step)
                print(f"| {wind} | {y0:g} | {seed} | {'yes' if s['reached_goal'] else 'no'} | "
                      f"{s['steps']} | {seen['climbs']} | {s['modes']['fallback']} | "
                      f"{s['unsafe_entries']} | {s['uncertified_fallback_steps']} | "
                      f"{s['containment']['violations']} of {s['containment']['checked']} | "
                      f"{seen['z']:.2f} | {seen['theta']:.2f} | "
                      f"{1e3 * s['solve_time_s']['median']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
