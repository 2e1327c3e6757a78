"""The ``safemm`` command line: ``safemm run``, ``safemm replay``, ``safemm list``.

    safemm run quad                       # MuJoCo quadrotor, logs under logs/
    safemm run car_paper --summary-json out.json
    safemm run --scenario my.toml --steps 50 --serve
    safemm replay logs/quad-20261214-101010.mcap --rrd replay.rrd

This module (and the ``sims/`` scripts) is where a rerun recording is started; library
code only logs into the recording it is given.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

__all__ = ["main", "sim_main", "build_parser", "run_command", "replay_command"]


def _add_run_args(p: argparse.ArgumentParser) -> None:
    from safemm.logging import add_logging_args

    p.add_argument("scenario_name", nargs="?", metavar="SCENARIO",
                   help="built-in scenario: car_paper, quad_paper, car, quad")
    p.add_argument("--scenario", dest="scenario_file", metavar="FILE.toml",
                   help="a scenario file (schema: docs/scenario_schema.md)")
    p.add_argument("--plant", choices=("mujoco", "ode"), help="override the scenario's plant")
    p.add_argument("--steps", type=int, help="step limit (default: the scenario's max_steps)")
    p.add_argument("--seed", type=int, help="override the planner's seed")
    p.add_argument("--summary-json", metavar="PATH", help="write the run's summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=int, default=1,
                   help="threads of the compiled rollout (default 1, by measurement)")
    add_logging_args(p)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``safemm`` command."""
    parser = argparse.ArgumentParser(prog="safemm", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_run_args(sub.add_parser("run", help="run a closed loop (Algorithm 1)"))
    rp = sub.add_parser("replay", help="turn a recorded MCAP into a rerun recording")
    rp.add_argument("mcap", metavar="PATH.mcap")
    rp.add_argument("--rrd", metavar="OUT", help="write the recording to this .rrd file")
    rp.add_argument("--serve", action="store_true", help="serve a web viewer instead")
    sub.add_parser("list", help="list the built-in scenarios")
    return parser


def load_run_scenario(args: argparse.Namespace):
    """The scenario a ``run`` command asks for, with its overrides applied."""
    from safemm.scenario import load_scenario

    if args.scenario_file and args.scenario_name:
        raise ValueError("give either a built-in SCENARIO or --scenario FILE.toml, not both")
    source = args.scenario_file or args.scenario_name
    if not source:
        raise ValueError("name a built-in SCENARIO (see `safemm list`) or pass --scenario FILE.toml")
    scn = load_scenario(source)
    changes = {}
    if args.plant and args.plant != scn.plant:
        changes.update(plant=args.plant)
        if args.plant == "ode":
            changes.update(scene=None, physics_dt=None)
    if args.seed is not None:
        changes["seed"] = args.seed
    if changes:
        scn = dataclasses.replace(scn, **changes)
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be positive, got {args.steps}")
    return scn


def _loggers(args, scn):
    from safemm.logging import (
        McapLogger,
        RerunLogger,
        default_blueprint,
        default_mcap_path,
        start_rerun,
    )

    def factory(info, gp0):
        out = []
        if not args.no_rrd or args.serve or args.connect:
            rec = start_rerun(args, f"safemm-{scn.name}", default_blueprint(info, gp0))
            out.append(RerunLogger(rec, frames=args.frames, disconnect_on_end=not args.serve))
        if not args.no_mcap:
            out.append(McapLogger(args.mcap or default_mcap_path(scn.name), frames=args.frames))
        return out

    return factory


def _print_summary(summary: dict, stream=None) -> None:
    st = summary["solve_time_s"]
    ms = {k: (v * 1e3 if isinstance(v, float) and math.isfinite(v) else float("nan")) for k, v in st.items()}
    state = "INTERRUPTED" if summary.get("interrupted") else (
        "reached the goal" if summary["reached_goal"] else "did not reach the goal")
    print(
        f"{summary['scenario']} ({summary['plant']}): {state} in {summary['steps']} steps; "
        f"modes {summary['modes']}; unsafe entries {summary['unsafe_entries']}; "
        f"containment {summary['containment']['violations']} violations of "
        f"{summary['containment']['checked']} checked; planning median {ms['median']:.1f} ms, "
        f"p95 {ms['p95']:.1f} ms, max {ms['max']:.1f} ms",
        file=stream or sys.stdout,
    )


def run_command(args: argparse.Namespace) -> int:
    """``safemm run``: returns the exit status."""
    from threadpoolctl import threadpool_limits

    from safemm.loop import run_scenario

    scn = load_run_scenario(args)
    summary = None
    interrupted = False
    box: dict = {}

    def keep(rec):
        box["last"] = rec

    if not args.no_progress:
        print(f"{scn.name}: building the episode (a first run compiles the rollout kernels, "
              "about 25 s; later runs load them from the cache)", file=sys.stderr)
    try:
        with threadpool_limits(1):  # small matrices: BLAS threads only contend
            summary = run_scenario(
                scn,
                loggers=_loggers(args, scn),
                steps=args.steps,
                frames=args.frames and scn.plant == "mujoco",
                progress=not args.no_progress,
                on_step=keep,
                threads=args.threads,
            )
    except KeyboardInterrupt:
        interrupted = True
    if summary is None:
        summary = {"scenario": scn.name, "plant": scn.plant, "interrupted": True,
                   "steps": box["last"].k + 1 if "last" in box else 0}
        print(f"{scn.name}: INTERRUPTED after {summary['steps']} steps; logs are finalised",
              file=sys.stderr)
    else:
        _print_summary(summary)
    if args.summary_json:
        Path(args.summary_json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.summary_json).write_text(json.dumps(summary, indent=2) + "\n")
    if args.serve and not interrupted:
        _serve_until_interrupted()
    return 130 if interrupted else 0


def _serve_until_interrupted() -> None:
    print("serving the recording; press Ctrl-C to stop", file=sys.stderr)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass


def replay_command(args: argparse.Namespace) -> int:
    """``safemm replay``: re-log an MCAP into rerun and print its summary."""
    from safemm.logging import replay, start_rerun

    path = Path(args.mcap)
    if not path.is_file():
        raise FileNotFoundError(f"no such MCAP file: {path}")
    sink = argparse.Namespace(
        serve=args.serve,
        rrd=Path(args.rrd) if args.rrd else path.with_suffix(".replay.rrd"),
        no_rrd=False,
        connect=None,
    )
    rec = start_rerun(sink, f"safemm-replay-{path.stem}", None)
    if not args.serve:
        print(f"writing {sink.rrd}")
    summary = replay(path, rec, disconnect=not args.serve)
    rec.flush()
    if args.serve:
        _serve_until_interrupted()
    if summary.get("truncated"):
        print(f"{path}: the file has no footer (writer killed); replayed as far as it goes",
              file=sys.stderr)
    if "solve_time_s" in summary and "modes" in summary:
        _print_summary(summary)
    else:
        print(json.dumps(summary, indent=2))
    return 0


def sim_main(default: str, argv: list[str] | None = None) -> int:
    """``safemm run`` for the ``sims/`` scripts: the built-in scenario ``default`` unless
    ``--scenario`` names another built-in or a file; every other flag as ``safemm run``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--scenario" in argv:
        i = argv.index("--scenario")
        if i + 1 < len(argv) and not argv[i + 1].endswith(".toml"):
            name = argv[i + 1]
            del argv[i : i + 2]
            return main(["run", name, *argv])
        return main(["run", *argv])
    return main(["run", default, *argv])


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``safemm`` command."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    rest = list(sys.argv[1:] if argv is None else argv)
    if rest[:1] == ["campaign"]:  # safemm campaign run|record|report ...
        from safemm.campaign.cli import main as campaign_main

        return campaign_main(rest[1:])
    args = build_parser().parse_args(argv)
    try:
        if args.command == "run":
            return run_command(args)
        if args.command == "replay":
            return replay_command(args)
        from safemm.scenario import builtin_scenarios

        print("\n".join(builtin_scenarios()))
        return 0
    except (ValueError, TypeError, FileNotFoundError) as exc:
        msg = " ".join(str(exc).split())
        print(f"safemm: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
