"""Long runs: resident memory, planning time and log sizes over thousands of steps.

    python benchmarks/bench_long_run.py [--scenario car_paper] [--steps 2000]
                                        [--variants fixed old] [--json OUT]

The scenario's goal is moved where it can never be reached (a small box walled in by
four unsafe boxes; still a legal goal: not covered by the unsafe set, inside the GP
domain), so the run explores for the whole ``--steps`` and never ends early. Both
loggers write to a temporary folder (rerun ``.rrd`` and MCAP, no camera frames).

Every variant runs in its own process (so that resident memory is its own):

* ``fixed``: the code as it is.
* ``old``: version 1's two memory and log-size behaviours put back in the same code:
  ``Tube.select`` returning views into the batch of candidate tubes (so every stored
  plan keeps its whole batch alive) and the rerun path re-logged whole every step
  (``RerunLogger.PATH_PIECE_STEPS`` set beyond the run).
* ``nolog``: the code as it is, without loggers (the loop's own memory: the step records
  it keeps for the summary).

Reported per variant: RSS at the checkpoints (default steps 1, 100, 500, 1000, 2000;
only those within ``--steps``), and per window between checkpoints the planning median
/ p95 (``StepRecord.solve_time_s`` of the steps that solved, not those executing a
committed plan), the whole step's median, and the bytes per step added to the ``.rrd``
and the MCAP file (sizes read after a flush at each checkpoint).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CHECKPOINTS = (1, 100, 500, 1000, 2000, 5000, 10000)


def rss_mb() -> float:
    """Resident set size of this process (MB), from ``/proc/self/statm``."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def unreachable(scn, max_steps: int):
    """``scn`` with its goal walled in by unsafe boxes (exploration forever)."""
    from safemm.box import Box

    n = len(scn.x0)
    if scn.system == "car":  # (X, Y, psi, v): a pocket at X = 6.5 m, Y = 0 behind a wall
        dims, c, r, w = (0, 1), (6.5, 0.0), 0.1, 0.3
    else:  # quadrotor (y, vy, z, ...): a pocket in the (y, z) plane around the goal's centre
        dims, c, r, w = (0, 2), tuple(scn.goal.center[[0, 2]]), 0.05, 0.2
    lo, hi = scn.goal.lo.copy(), scn.goal.hi.copy()
    for d, cd in zip(dims, c):
        lo[d], hi[d] = cd - r, cd + r
    goal = Box(lo, hi)

    def wall(xlo, xhi, ylo, yhi):
        blo, bhi = np.full(n, -np.inf), np.full(n, np.inf)
        blo[list(dims)], bhi[list(dims)] = (xlo, ylo), (xhi, yhi)
        return Box(blo, bhi)

    (cx, cy), g, t = c, r + 0.05, r + 0.05 + w  # a 5 cm gap between goal and wall
    walls = [
        wall(cx - t, cx + t, cy + g, cy + t),
        wall(cx - t, cx + t, cy - t, cy - g),
        wall(cx - t, cx - g, cy - t, cy + t),
        wall(cx + g, cx + t, cy - t, cy + t),
    ]
    return dataclasses.replace(scn, goal=goal, unsafe=tuple(scn.unsafe) + tuple(walls), max_steps=max_steps,
                               name=f"{scn.name}_unreachable")  # validated again


def _old_behaviour() -> None:
    """Version 1's views in ``Tube.select`` and whole-path re-logging in rerun."""
    from safemm import reach
    from safemm.logging.rerun_log import RerunLogger

    def select_view(self, i):
        sl = slice(i, i + 1) if np.ndim(i) == 0 else np.asarray(i)
        return reach.Tube(self.lo[sl], self.hi[sl],
                          None if self.enc_lo is None else self.enc_lo[sl],
                          None if self.enc_hi is None else self.enc_hi[sl],
                          self.certified[sl], self.t, self.substeps, self.method)

    reach.Tube.select = select_view
    RerunLogger.PATH_PIECE_STEPS = 10**12


def run_variant(scenario: str, steps: int, variant: str, folder: Path) -> dict:
    """One long run in this process; returns checkpoints and per-step series."""
    import rerun as rr

    from safemm.logging import McapLogger, RerunLogger
    from safemm.loop import run_scenario
    from safemm.scenario import load_scenario

    if variant == "old":
        _old_behaviour()
    scn = unreachable(load_scenario(scenario), steps)
    rrd, mcap = folder / f"{variant}.rrd", folder / f"{variant}.mcap"
    rec = rr.RecordingStream(f"bench-long-{variant}")
    rec.save(str(rrd))
    loggers = [RerunLogger(rec, frames=False), McapLogger(mcap, frames=False)]
    active = [] if variant == "nolog" else loggers
    marks = [c for c in CHECKPOINTS if c <= steps]
    if steps not in marks:
        marks.append(steps)
    marks = set(marks)
    solve, step, committed, points = [], [], [], []
    t0 = time.perf_counter()

    def on_step(r):
        k = r.k + 1  # steps done
        solve.append(r.solve_time_s)
        step.append(r.step_time_s)
        committed.append(r.solver_status == "committed")
        if k in marks:
            rec.flush()
            loggers[1]._writer.flush()
            points.append({"step": k, "rss_mb": rss_mb(), "rrd_bytes": os.path.getsize(rrd),
                           "mcap_bytes": os.path.getsize(mcap), "gp_size": int(r.gp_size),
                           "wall_s": time.perf_counter() - t0})
            print(f"  [{variant}] step {k}: RSS {points[-1]['rss_mb']:.0f} MB, "
                  f"rrd {points[-1]['rrd_bytes'] / 1e6:.2f} MB, gp {r.gp_size}, "
                  f"{points[-1]['wall_s']:.0f} s", file=sys.stderr, flush=True)

    summary = run_scenario(scn, loggers=active, progress=False, on_step=on_step)
    final = {"rrd_bytes": os.path.getsize(rrd), "mcap_bytes": os.path.getsize(mcap)}
    return {"variant": variant, "scenario": scn.name, "steps": int(summary["steps"]),
            "reached": bool(summary.get("reached", False)), "points": points, "final": final,
            "solve_s": solve, "step_s": step, "committed": committed}


def windows(res: dict) -> list[dict]:
    """Per window between checkpoints: timing and bytes per step."""
    solve, step = np.array(res["solve_s"]), np.array(res["step_s"])
    planned = ~np.array(res["committed"], bool)
    rows, prev = [], {"step": 0, "rrd_bytes": 0, "mcap_bytes": 0}
    for p in res["points"]:
        a, b = prev["step"], p["step"]
        sl = slice(a, b)
        s = solve[sl][planned[sl]]
        rows.append({
            "from": a, "to": b, "rss_mb": p["rss_mb"], "gp_size": p["gp_size"],
            "plan_med_ms": 1e3 * float(np.median(s)) if s.size else float("nan"),
            "plan_p95_ms": 1e3 * float(np.percentile(s, 95)) if s.size else float("nan"),
            "step_med_ms": 1e3 * float(np.median(step[sl])),
            "rrd_b_per_step": (p["rrd_bytes"] - prev["rrd_bytes"]) / max(b - a, 1),
            "mcap_b_per_step": (p["mcap_bytes"] - prev["mcap_bytes"]) / max(b - a, 1),
        })
        prev = p
    return rows


def print_table(res: dict) -> None:
    print(f"\n{res['scenario']} [{res['variant']}]: {res['steps']} steps, goal reached: {res['reached']}, "
          f"final .rrd {res['final']['rrd_bytes'] / 1e6:.2f} MB, MCAP {res['final']['mcap_bytes'] / 1e6:.2f} MB")
    print(f"{'steps':>11} {'RSS MB':>7} {'gp N':>5} {'plan med':>9} {'plan p95':>9} {'step med':>9} "
          f"{'rrd B/step':>11} {'mcap B/step':>12}")
    for w in windows(res):
        print(f"{w['from']:>5}-{w['to']:<5} {w['rss_mb']:>7.0f} {w['gp_size']:>5} {w['plan_med_ms']:>7.1f}ms "
              f"{w['plan_p95_ms']:>7.1f}ms {w['step_med_ms']:>7.1f}ms {w['rrd_b_per_step']:>11.0f} "
              f"{w['mcap_b_per_step']:>12.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="car_paper")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--variants", nargs="+", default=["fixed", "old"], choices=["fixed", "old", "nolog"])
    ap.add_argument("--json", help="write the results as JSON")
    ap.add_argument("--child", help=argparse.SUPPRESS)  # variant run in this process
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        with tempfile.TemporaryDirectory() as d:
            res = run_variant(args.scenario, args.steps, args.child, Path(d))
        Path(args.out).write_text(json.dumps(res))
        return
    results = []
    with tempfile.TemporaryDirectory() as d:
        for v in args.variants:
            out = Path(d) / f"{v}.json"
            env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
            subprocess.run([sys.executable, __file__, "--scenario", args.scenario, "--steps", str(args.steps),
                            "--child", v, "--out", str(out)], check=True, env=env)
            res = json.loads(out.read_text())
            results.append(res)
            print_table(res)
    if args.json:
        Path(args.json).write_text(json.dumps(
            [{k: r[k] for k in ("variant", "scenario", "steps", "reached", "points", "final")}
             | {"windows": windows(r)} for r in results], indent=1))


if __name__ == "__main__":
    main()
