"""The ``safemm`` command line: ``safemm run``, ``safemm replay``, ``safemm list``,
``safemm layout``.

    safemm run quad                       # MuJoCo quadrotor, logs under logs/
    safemm run car_paper --summary-json out.json
    safemm run --scenario my.toml --steps 50 --serve
    safemm run quad --foxglove            # also live to Foxglove (ws://127.0.0.1:8765)
    safemm replay logs/quad-20261214-101010.mcap --rrd replay.rrd
    safemm layout quadrotor               # path of the Foxglove layout

This module (and the ``sims/`` scripts) is where a rerun recording is started; library
code only logs into the recording it is given.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

__all__ = [
    "main",
    "sim_main",
    "build_parser",
    "run_command",
    "replay_command",
    "summary_line",
    "kernel_cache_cold",
    "EXIT_OK",
    "EXIT_BAD_INPUT",
    "EXIT_UNSAFE",
    "EXIT_INTERRUPTED",
    "EXIT_TERMINATED",
    "EXIT_CORRUPT",
    "FOXGLOVE_PORT",
]

EXIT_OK = 0
"""The run finished and never entered an unsafe box (goal reached or step limit)."""
EXIT_BAD_INPUT = 2
"""Bad input, reported in one line before the run starts."""
EXIT_UNSAFE = 3
"""The run entered an unsafe box (also when it was interrupted afterwards)."""
EXIT_INTERRUPTED = 130
"""Stopped by Ctrl-C (SIGINT); the logs are finalised."""
EXIT_TERMINATED = 143
"""Stopped by SIGTERM; the logs are finalised."""
EXIT_CORRUPT = 4
"""``safemm replay``: the MCAP file is corrupted (damaged bytes, not merely cut short)."""

FOXGLOVE_PORT = 8765
"""Port of the live Foxglove server of ``--foxglove`` without a value (Foxglove's usual)."""

EXIT_EPILOG = f"""\
exit status:
  {EXIT_OK}    the run finished safely (goal reached, or the step limit)
  {EXIT_BAD_INPUT}    bad input (unknown scenario, misspelt key, unusable output path,
       existing --mcap, bad --connect URL, ...): one line, before the run starts
  {EXIT_UNSAFE}    the run entered an unsafe box (even if interrupted afterwards)
  {EXIT_INTERRUPTED}  interrupted by Ctrl-C (SIGINT); logs finalised, summary says interrupted
  {EXIT_TERMINATED}  terminated by SIGTERM; the same
  {EXIT_CORRUPT}    (safemm replay) the MCAP file is corrupted, not merely cut short
"""


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("safemm")
    except Exception:  # not installed (run from a source tree)
        from safemm import __version__

        return __version__


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that a run stops as on Ctrl-C."""


def _add_run_args(p: argparse.ArgumentParser, sim_default: str | None = None) -> None:
    from safemm.logging import add_logging_args

    if sim_default is None:
        p.add_argument("scenario_name", nargs="?", metavar="SCENARIO",
                       help="built-in scenario (`safemm list` shows them)")
        p.add_argument("--scenario", dest="scenario_file", metavar="FILE.toml",
                       help="a scenario file (schema: docs/scenario_schema.md)")
    else:
        p.add_argument("--scenario", dest="scenario_arg", metavar="NAME|FILE.toml", default=sim_default,
                       help=f"built-in scenario (`safemm list` shows them) or a scenario file "
                            f"(default {sim_default})")
    p.add_argument("--plant", choices=("mujoco", "ode"), help="override the scenario's plant")
    p.add_argument("--steps", type=int, help="step limit (default: the scenario's max_steps)")
    p.add_argument("--seed", type=int, help="override the planner's seed")
    p.add_argument("--summary-json", metavar="PATH",
                   help="write the run's summary as JSON ('-': to standard output, and the "
                        "one-line summary to standard error)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=int, default=1,
                   help="threads of the compiled rollout (default 1, by measurement)")
    add_logging_args(p)
    p.add_argument("--foxglove", nargs="?", type=_port, const=FOXGLOVE_PORT, default=None, metavar="PORT",
                   help=f"also serve the run live to Foxglove on ws://127.0.0.1:PORT (default {FOXGLOVE_PORT}; "
                        "0: any free port), beside the MCAP file")


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a port must be an integer in 0..65535, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a port must be in 0..65535, got {port}")
    return port


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``safemm`` command."""
    parser = argparse.ArgumentParser(prog="safemm", description=__doc__.splitlines()[0],
                                     epilog=EXIT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"safemm {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_run_args(sub.add_parser("run", help="run a closed loop (Algorithm 1)", epilog=EXIT_EPILOG,
                                 formatter_class=argparse.RawDescriptionHelpFormatter))
    rp = sub.add_parser("replay", help="turn a recorded MCAP into a rerun recording")
    rp.add_argument("mcap", metavar="PATH.mcap")
    rp.add_argument("--rrd", metavar="OUT", help="write the recording to this .rrd file")
    rp.add_argument("--serve", action="store_true", help="serve a web viewer instead")
    ls = sub.add_parser("list", help="list the built-in scenarios with their system, plant and description")
    ls.add_argument("--json", action="store_true", help="as JSON (name, system, plant, h, description)")
    lp = sub.add_parser("layout", help="print the path of a system's Foxglove layout (import it in Foxglove)")
    lp.add_argument("system", metavar="SYSTEM", help="car, quadrotor (or quad)")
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
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads must be positive, got {args.threads}")
    return scn


# -- output paths, checked before the run -------------------------------------------------


def _check_writable(path: Path, flag: str) -> None:
    """Raise ValueError (naming ``flag`` and ``path``) if ``path`` cannot be written."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{flag} {p} is a directory")
    if p.exists() and not os.access(p, os.W_OK):
        raise ValueError(f"{flag} {p} is not writable")
    anc = p.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise ValueError(f"{flag} {p}: {anc} is not a directory")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {p}: the folder {anc} is not writable")
    try:  # access() says yes to root on read-only or special file systems: try it
        with tempfile.TemporaryFile(dir=anc):
            pass
    except OSError as exc:
        raise ValueError(f"{flag} {p}: cannot write in {anc} ({exc.strerror or exc})") from None


def _prepare_outputs(args: argparse.Namespace, scn) -> list[Path]:
    """Check every output of a run before it starts, and choose (and reserve) the default
    log names; return the reserved files (removed again if the run never starts)."""
    from safemm.logging import check_connect, default_mcap_path, default_rrd_path

    check_connect(args.connect)
    if getattr(args, "foxglove", None) is not None:
        if args.no_mcap:
            raise ValueError(f"--foxglove {args.foxglove} serves the MCAP's messages live: drop --no-mcap")
        _check_port(args.foxglove)
    reserved: list[Path] = []
    if args.summary_json and args.summary_json != "-":
        _check_writable(Path(args.summary_json), "--summary-json")
    if args.mcap is not None and not args.no_mcap:
        mp = Path(args.mcap)
        if mp.exists() and (not mp.is_file() or mp.stat().st_size > 0):
            raise ValueError(f"--mcap {mp} already exists (choose another path or remove it)")
        _check_writable(mp, "--mcap")
    if args.rrd is not None and not args.no_rrd and not args.serve:
        _check_writable(Path(args.rrd), "--rrd")
    try:
        if args.rrd is None and not args.no_rrd and not args.serve:
            args.rrd = default_rrd_path(f"safemm-{scn.name}")
            reserved.append(args.rrd)
        if args.mcap is None and not args.no_mcap:
            args.mcap = default_mcap_path(scn.name)
            reserved.append(args.mcap)
    except BaseException:
        _remove_empty(reserved)
        raise
    return reserved


def _check_port(port: int, host: str = "127.0.0.1") -> None:
    """Raise ValueError (naming the port) if ``host:port`` cannot be listened on."""
    import socket

    if port == 0:
        return
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise ValueError(f"--foxglove {port}: cannot listen on {host}:{port} ({exc.strerror or exc}); "
                             "choose another port, or 0 for any free one") from None


def _remove_empty(paths: list[Path]) -> None:
    for p in paths:
        try:
            if p.is_file() and p.stat().st_size == 0:
                p.unlink()
        except OSError:
            pass


class _SummaryTap:
    """A RunLogger that keeps the summary the loop closes its loggers with (also the
    summary of an interrupted run, which ``run_scenario`` does not return)."""

    def __init__(self) -> None:
        self.summary: dict | None = None

    def begin(self, info, gp) -> None:
        pass

    def log_step(self, record, gp) -> None:
        pass

    def end(self, summary: dict) -> None:
        self.summary = dict(summary)


def _loggers(args, scn, tap: _SummaryTap | None = None):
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
            if args.serve:
                print(f"serving the recording: open {args.serve_web_url} "
                      f"(or `rerun --connect {args.serve_grpc_url}`)", file=sys.stderr, flush=True)
        if not args.no_mcap:
            live = getattr(args, "foxglove", None)
            mcap = McapLogger(args.mcap or default_mcap_path(scn.name), frames=args.frames, live_port=live)
            out.append(mcap)
            if mcap.live_url is not None:
                print(f"serving the run to Foxglove: {mcap.live_url} (Open connection > Foxglove WebSocket; "
                      f"layout {_layout_or_none(info.system)})", file=sys.stderr, flush=True)
        if out and tap is not None:
            out.append(tap)
        return out

    return factory


def _layout_or_none(system: str) -> str | None:
    """Path of the system's installed Foxglove layout, or None if it has none."""
    from safemm.logging.foxglove_layout import layout_path

    try:
        return str(layout_path(system))
    except (ValueError, FileNotFoundError):
        return None


# -- the summary ---------------------------------------------------------------------------


def _ms(summary: dict) -> dict[str, float]:
    st = summary.get("solve_time_s") or {}
    return {k: (v * 1e3 if isinstance(v, (int, float)) and math.isfinite(v) else float("nan"))
            for k, v in ((k, st.get(k)) for k in ("median", "p95", "max"))}


def summary_safe(summary: dict) -> bool:
    """Whether a run summary says the run stayed safe: its ``safe`` key, else
    ``unsafe_entries == 0`` (summaries of older versions)."""
    from safemm.logging.events import summary_safe as safe

    return safe(summary)


def summary_line(summary: dict) -> str:
    """The one-line summary of a run. An unsafe run's line starts with ``UNSAFE`` after
    the scenario, before anything about the goal."""
    unsafe = summary.get("unsafe_entries", summary.get("unsafe_hits"))
    safe = summary_safe(summary)
    steps = summary.get("steps", "?")
    parts = []
    if not safe:
        parts.append(f"UNSAFE: entered an unsafe box on {unsafe if unsafe is not None else '?'} step(s)")
    if summary.get("interrupted"):
        parts.append(f"INTERRUPTED after {steps} steps")
    elif summary.get("reached_goal"):
        parts.append(f"reached the goal in {steps} steps")
    else:
        parts.append(f"did not reach the goal in {steps} steps")
    modes = summary.get("modes")
    if modes is not None:
        parts.append(f"modes {modes}")
    fallback = summary.get("fallback_steps", (modes or {}).get("fallback"))
    if fallback is not None:
        parts.append(f"fallback steps {fallback}")
    uncertified = summary.get("uncertified_fallback_steps")
    if uncertified:
        parts.append(f"{uncertified} of them with no certified return (Assumption 1 assumed)")
    outside = summary.get("outside_safe_steps")
    if outside and uncertified:
        parts.append(f"ended outside the safe box on {outside} steps")
    parts.append(f"unsafe entries {unsafe if unsafe is not None else 'n/a'}")
    band = summary.get("band_violations")
    parts.append(f"band violations {band if band is not None else 'n/a'}")
    cert = summary.get("return_certified_steps")
    if cert is not None:
        parts.append(f"return certified on {cert} steps")
    cont = summary.get("containment")
    if isinstance(cont, dict):
        parts.append(f"containment {cont.get('violations', '?')} violations of {cont.get('checked', '?')} checked")
    if "solve_time_s" in summary:
        ms = _ms(summary)
        parts.append(f"planning median {ms['median']:.1f} ms, p95 {ms['p95']:.1f} ms, max {ms['max']:.1f} ms")
    head = f"{summary.get('scenario', '?')} ({summary.get('plant', '?')})"
    return f"{head}: " + "; ".join(parts)


def _print_summary(summary: dict, stream=None, table: bool = False) -> None:
    """The summary table (``table``), then the one-line summary, always the last line."""
    if table:
        print(summary_table(summary), file=stream or sys.stdout)
    print(summary_line(summary), file=stream or sys.stdout)


class _StepCounts:
    """Counts of the steps seen (``on_step``), for the summary of an interrupted run
    without loggers (the loop returns none then); keeps no record (frames are large)."""

    def __init__(self) -> None:
        self.steps = self.unsafe = self.band = 0
        self.modes = {"goal": 0, "explore": 0, "fallback": 0}

    def __call__(self, rec) -> None:
        self.steps += 1
        self.unsafe += bool(rec.unsafe_hit)
        self.band += bool(getattr(rec, "band_violation", False))
        self.modes[rec.mode] = self.modes.get(rec.mode, 0) + 1

    def summary(self, scn) -> dict:
        return {
            "scenario": scn.name, "plant": scn.plant, "reached_goal": False, "safe": self.unsafe == 0,
            "steps": self.steps, "unsafe_entries": self.unsafe, "band_violations": self.band,
            "fallback_steps": self.modes.get("fallback", 0), "modes": dict(self.modes), "interrupted": True,
        }


# -- numba's kernel cache ------------------------------------------------------------------


def kernel_cache_cold() -> bool:
    """Whether the compiled rollout kernels are missing from numba's cache (the first
    run then compiles them): no kernel of :mod:`safemm._kernels` has a cache index yet
    (a run compiles only the kernels of its layout, so a warm cache need not hold them
    all); True when it cannot be told."""
    try:
        from numba.core.registry import CPUDispatcher

        from safemm import _kernels

        entry = [v for v in vars(_kernels).values()
                 if isinstance(v, CPUDispatcher) and v.targetoptions.get("inline") != "always"]
        if not entry:
            return True
        for disp in entry:
            cache = getattr(disp, "_cache", None)
            if cache is not None and cache._cache_file._load_index():
                return False
        return True
    except Exception:
        return True


# -- commands ------------------------------------------------------------------------------


def _install_sigterm():
    """Make SIGTERM stop the run like Ctrl-C, and SIGINT stop it even when the run was
    started with SIGINT ignored (a background job of a non-interactive shell, where
    Python keeps the ignore); return the previous handlers ``(sigterm, sigint)`` (or
    None when not in the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    old_int = signal.getsignal(signal.SIGINT)
    if old_int is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)

    fired = []

    def handler(signum, frame):
        if not fired:  # once: a second SIGTERM must not break the loggers' closing
            fired.append(signum)
            raise _Terminated()

    return signal.signal(signal.SIGTERM, handler), old_int


def run_command(args: argparse.Namespace) -> int:
    """``safemm run``: returns the exit status (see :data:`EXIT_EPILOG`)."""
    scn = load_run_scenario(args)
    reserved = _prepare_outputs(args, scn)
    previous = _install_sigterm()
    try:
        return _run(args, scn, reserved)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous[0])
            if previous[1] is not None:  # None: a handler not set from Python
                signal.signal(signal.SIGINT, previous[1])


def _run(args: argparse.Namespace, scn, reserved: list[Path]) -> int:
    from threadpoolctl import threadpool_limits

    from safemm.loop import run_scenario

    to_stdout = args.summary_json == "-"
    text_out = sys.stderr if to_stdout else sys.stdout
    summary = None
    stopped: KeyboardInterrupt | None = None
    counts = _StepCounts()
    tap = _SummaryTap()
    if not args.no_progress and kernel_cache_cold():
        print(f"{scn.name}: building the episode (this first run compiles the rollout kernels, "
              "about 25 s; later runs load them from the cache)", file=sys.stderr)
    try:
        with threadpool_limits(1):  # small matrices: BLAS threads only contend
            summary = run_scenario(
                scn,
                loggers=_loggers(args, scn, tap),
                steps=args.steps,
                frames=args.frames and scn.plant == "mujoco",
                progress=not args.no_progress,
                on_step=counts,
                threads=args.threads,
            )
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (_Terminated)
        stopped = exc
    finally:
        _remove_empty(reserved)  # names reserved for a run that never logged
    if summary is None:
        summary = tap.summary if tap.summary is not None else counts.summary(scn)
        summary["interrupted"] = True
    _print_summary(summary, text_out, table=True)
    if args.summary_json:
        text = json.dumps(summary, indent=2) + "\n"
        if to_stdout:
            sys.stdout.write(text)
            sys.stdout.flush()
        else:
            Path(args.summary_json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.summary_json).write_text(text)
    written = [str(p) for p in (args.rrd if not args.serve else None, args.mcap,
                                args.summary_json if not to_stdout else None)
               if p is not None and Path(p).is_file()]
    if written:
        print("wrote " + ", ".join(written), file=sys.stderr)
    if args.mcap is not None and Path(args.mcap).is_file():
        layout = _layout_or_none(scn.system_obj().name)
        if layout is not None:
            print(f"Foxglove: open {args.mcap} and import the layout {layout}", file=sys.stderr)
    if stopped is not None:
        print(f"{scn.name}: {'TERMINATED' if isinstance(stopped, _Terminated) else 'INTERRUPTED'} "
              f"after {summary.get('steps', 0)} steps; logs are finalised", file=sys.stderr)
    elif args.serve:
        stopped = _serve_until_interrupted()
    if not summary_safe(summary):
        return EXIT_UNSAFE
    if isinstance(stopped, _Terminated):
        return EXIT_TERMINATED
    if stopped is not None:
        return EXIT_INTERRUPTED
    return EXIT_OK


def _serve_until_interrupted() -> KeyboardInterrupt | None:
    """Keep a served viewer alive until Ctrl-C; return the interrupt only if it was a
    SIGTERM (a Ctrl-C here ends the serving, not the run)."""
    try:
        # inside the try: a Ctrl-C right after the line is read still ends the serving
        print("serving the recording; press Ctrl-C to stop", file=sys.stderr, flush=True)
        while True:
            time.sleep(1.0)
    except _Terminated as exc:
        return exc
    except KeyboardInterrupt:
        return None


def replay_command(args: argparse.Namespace) -> int:
    """``safemm replay``: re-log an MCAP into rerun and print its summary; a corrupted
    file is one line on standard error and :data:`EXIT_CORRUPT`."""
    from safemm.logging import read_run, replay, start_rerun
    from safemm.logging.replay import CorruptMcapError

    path = Path(args.mcap)
    if not path.is_file():
        raise FileNotFoundError(f"no such MCAP file: {path}")
    try:
        run = read_run(path)
    except CorruptMcapError as exc:
        print(f"safemm: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_CORRUPT
    sink = argparse.Namespace(
        serve=args.serve,
        rrd=Path(args.rrd) if args.rrd else path.with_suffix(".replay.rrd"),
        no_rrd=False,
        connect=None,
    )
    if not args.serve:
        _check_writable(sink.rrd, "--rrd")
    rec = start_rerun(sink, f"safemm-replay-{path.stem}", None)
    if args.serve:
        print(f"serving the replay: open {sink.serve_web_url} (or `rerun --connect {sink.serve_grpc_url}`)",
              file=sys.stderr, flush=True)
    else:
        print(f"writing {sink.rrd}")
    summary = replay(run, rec, disconnect=not args.serve)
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


def _sim_parser(default: str, prog: str | None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=f"safemm run {default}, as a script; "
                                "every flag as `safemm run`", epilog=EXIT_EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"safemm {_version()}")
    _add_run_args(p, sim_default=default)
    return p


def sim_main(default: str, argv: list[str] | None = None) -> int:
    """``safemm run`` for the ``sims/`` scripts: the built-in scenario ``default`` unless
    ``--scenario`` names another built-in or a file; every other flag as ``safemm run``
    (no positional scenario)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    argv = list(sys.argv[1:] if argv is None else argv)
    prog = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else None
    args = _sim_parser(default, prog).parse_args(argv)
    # load_scenario takes a built-in name or a file alike
    args.scenario_file, args.scenario_name = None, args.scenario_arg
    return _guarded(lambda: run_command(args))


def _guarded(command) -> int:
    """Run a command; bad input becomes one line on standard error and status 2."""
    try:
        return command()
    except (ValueError, TypeError, FileNotFoundError, FileExistsError, NotADirectoryError,
            IsADirectoryError, PermissionError) as exc:
        msg = " ".join(str(exc).split())
        print(f"safemm: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except _Terminated:  # outside the run (which handles its own): before or after it
        return EXIT_TERMINATED
    except BrokenPipeError:  # `safemm list | head`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


def list_command(args: argparse.Namespace) -> int:
    """``safemm list``: the built-in scenarios, one per line (name, system, plant, h,
    description), or as JSON with ``--json``."""
    from safemm.scenario import builtin_scenarios, load_scenario

    rows = []
    for name in builtin_scenarios():
        scn = load_scenario(name)
        rows.append({"name": name, "system": scn.system if isinstance(scn.system, str) else str(scn.system),
                     "plant": scn.plant, "h": scn.h, "description": scn.description})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    width = max(len(r["name"]) for r in rows)
    sys_w = max(len(r["system"]) for r in rows)
    for r in rows:
        print(f"{r['name']:<{width}}  {r['system']:<{sys_w}}  {r['plant']:<6}  h={r['h']:g} s  "
              f"{r['description']}")
    return 0


def summary_table(summary: dict) -> str:
    """The main figures of a run's summary as an aligned two-column table (printed before
    the one-line summary): outcome, safety, modes, the safety net, planning times."""
    ms = _ms(summary) if "solve_time_s" in summary else None
    cont = summary.get("containment") or {}
    modes = summary.get("modes") or {}
    rows = [
        ("outcome", "INTERRUPTED" if summary.get("interrupted") else
         "goal reached" if summary.get("reached_goal") else "goal not reached"),
        ("steps", summary.get("steps", "?")),
        ("safe", "yes" if summary_safe(summary) else
         f"NO ({summary.get('unsafe_entries', '?')} unsafe entries)"),
        ("modes goal / explore / fallback",
         f"{modes.get('goal', '?')} / {modes.get('explore', '?')} / {modes.get('fallback', '?')}"),
        ("return certified on", f"{summary.get('return_certified_steps', 'n/a')} steps"),
        ("fallback without a certified return",
         f"{summary.get('uncertified_fallback_steps', 'n/a')} steps"),
        ("containment violations / checked",
         f"{cont.get('violations', '?')} / {cont.get('checked', '?')}"),
        ("band violations", summary.get("band_violations", "n/a")),
    ]
    if ms is not None:
        rows.append(("planning median / p95 / max",
                     f"{ms['median']:.1f} / {ms['p95']:.1f} / {ms['max']:.1f} ms"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``safemm`` command."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    rest = list(sys.argv[1:] if argv is None else argv)
    if rest[:1] == ["campaign"]:  # safemm campaign run|record|report ...
        from safemm.campaign.cli import main as campaign_main

        return campaign_main(rest[1:])
    args = build_parser().parse_args(argv)

    def command() -> int:
        if args.command == "run":
            return run_command(args)
        if args.command == "replay":
            return replay_command(args)
        if args.command == "layout":
            from safemm.logging.foxglove_layout import layout_path

            print(layout_path(args.system))
            return 0
        return list_command(args)

    return _guarded(command)


if __name__ == "__main__":
    sys.exit(main())
