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
import faulthandler
import json
import math
import os
import signal
import stat
import sys
import tempfile
import threading
import time
import warnings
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
    "EXIT_INCOMPLETE",
    "EXIT_CUT_SHORT",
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
EXIT_INCOMPLETE = 5
"""An output could not be completely written (a full disk, a removed folder, ...): the
other outputs are finalised, the summary names the incomplete file."""
EXIT_CUT_SHORT = 6
"""``safemm replay``: the MCAP file was cut short before its first message (nothing to
replay); a file cut later is replayed as far as it goes."""
INT64_MAX = 2**63 - 1
"""Largest value of an integer flag (``--steps``, ``--seed``)."""

FOXGLOVE_PORT = 8765
"""Port of the live Foxglove server of ``--foxglove`` without a value (Foxglove's usual)."""

EXIT_EPILOG = f"""\
exit status:
  {EXIT_OK}    the run finished safely (goal reached, or the step limit)
  {EXIT_BAD_INPUT}    bad input (unknown scenario, misspelt key, unusable output path, an
       existing file as an output without --force, an output that is an input or
       another output, contradictory flags, no viewer at --connect, ...): one line,
       before the run starts
  {EXIT_UNSAFE}    the run entered an unsafe box (even if interrupted afterwards)
  {EXIT_INCOMPLETE}    an output could not be completely written (full disk, removed folder):
       the other outputs are finalised, the summary names the incomplete file
  {EXIT_INTERRUPTED}  interrupted by Ctrl-C (SIGINT); logs finalised, summary says interrupted
  {EXIT_TERMINATED}  terminated by SIGTERM; the same
  (safemm replay) {EXIT_BAD_INPUT} not an MCAP file (or not a safemm run), {EXIT_CORRUPT} damaged bytes (a CRC
       that does not match), {EXIT_CUT_SHORT} cut short before its first message; a file cut
       later is replayed as far as it goes (status 0)

The terms of the summary (containment, band violation, certified return, ...) are
explained in docs/glossary.md.
"""


REPLAY_EPILOG = f"""\
exit status:
  {EXIT_OK}    replayed (a file cut short after its first message: as far as it goes, and
       the command says so)
  {EXIT_BAD_INPUT}    bad input: not an MCAP file (an .rrd, random bytes, ...), not a safemm run,
       an existing --rrd without --force, --rrd and --serve together, ...
  {EXIT_CORRUPT}    the MCAP's bytes are damaged (a CRC that does not match, an invalid record)
  {EXIT_INCOMPLETE}    the .rrd could not be completely written (full disk, ...)
  {EXIT_CUT_SHORT}    the MCAP was cut short before its first message: nothing to replay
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
    p.add_argument("--force", action="store_true",
                   help="replace existing files given as --rrd, --mcap or --summary-json (never "
                        "an input of the run, and never two outputs on one path)")
    p.add_argument("--version", action="version", version=f"safemm {_version()}")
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
    parser = argparse.ArgumentParser(prog="safemm", description="Safe learning-based predictive control "
                                     "from efficient reachability: run, replay and inspect closed loops.",
                                     epilog=EXIT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"safemm {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_run_args(sub.add_parser("run", help="run a closed loop (Algorithm 1)", epilog=EXIT_EPILOG,
                                 formatter_class=argparse.RawDescriptionHelpFormatter))
    rp = sub.add_parser("replay", help="turn a recorded MCAP into a rerun recording",
                        epilog=REPLAY_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    rp.add_argument("mcap", metavar="PATH.mcap")
    rp.add_argument("--rrd", metavar="OUT",
                    help="write the recording to this .rrd file (default PATH.replay.rrd)")
    rp.add_argument("--serve", action="store_true", help="serve a web viewer instead of writing a file")
    rp.add_argument("--force", action="store_true", help="replace an existing --rrd file")
    ls = sub.add_parser("list", help="list the built-in scenarios with their system, plant and description")
    ls.add_argument("--json", action="store_true", help="as JSON (name, system, plant, h, description)")
    lp = sub.add_parser("layout", help="print the path of a system's Foxglove layout (import it in Foxglove)")
    lp.add_argument("system", metavar="SYSTEM", help="car, quadrotor (or quad), boat")
    # parsed by safemm.campaign.cli (main() hands it the rest of the command line)
    sub.add_parser("campaign", help="run, record and report campaigns of many episodes "
                   "(`safemm campaign --help`)", add_help=False)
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
    if args.steps is not None and not 1 <= args.steps <= INT64_MAX:
        raise ValueError(f"--steps must be in 1..{INT64_MAX} (2**63 - 1), got {args.steps}")
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads must be positive, got {args.threads}")
    if args.threads is not None and args.threads > 1:
        import numba

        if args.threads > numba.config.NUMBA_NUM_THREADS:
            raise ValueError(f"--threads {args.threads}: numba has {numba.config.NUMBA_NUM_THREADS} "
                             "threads here (NUMBA_NUM_THREADS)")
    return scn


# -- output paths, checked before the run -------------------------------------------------


def _check_writable(path: Path, flag: str) -> None:
    """Raise ValueError (naming ``flag`` and ``path``) if ``path`` cannot be written."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{flag} {p} is a directory")
    if p.exists():
        if not os.access(p, os.W_OK):
            raise ValueError(f"{flag} {p} is not writable")
        return  # an existing file (or /dev/null) is written in place: its folder does not matter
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


def _check_new(path: Path, flag: str, force: bool) -> None:
    """Raise ValueError unless writing ``path`` destroys nothing: it does not exist, is
    empty, is a character device or a pipe (``/dev/null``), or ``force`` is given."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return
    except OSError as exc:
        raise ValueError(f"{flag} {path}: {exc.strerror or exc}") from None
    if stat.S_ISCHR(st.st_mode) or stat.S_ISFIFO(st.st_mode):
        return
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{flag} {path} exists and is not a regular file")
    if st.st_size > 0 and not force:
        raise ValueError(f"{flag} {path} already exists ({st.st_size} bytes): choose another path, "
                         "remove it, or pass --force to replace it")


def _identity(path: Path) -> tuple:
    """What makes two paths the same file: device and inode of an existing file (hard
    and symbolic links alike), else the resolved path."""
    try:
        st = path.stat()
        return ("inode", st.st_dev, st.st_ino)
    except OSError:
        return ("path", os.path.realpath(path))


def check_output_paths(outputs: list[tuple[str, Path]], inputs: list[tuple[str, Path]],
                       force: bool = False) -> None:
    """Check a command's output files before it starts: each writable
    (:func:`_check_writable`), none an existing non-empty file unless ``force``, none an
    input of the command, no two on one path (``/dev/null`` excepted).

    Parameters
    ----------
    outputs, inputs : list of (flag, path)
        The flag names the file in the message (``"--rrd"``, ``"the scenario file"``).

    Raises
    ------
    ValueError
        Naming the flag and the path of the first failed check.
    """
    ins = {_identity(Path(p)): (what, Path(p)) for what, p in inputs}
    seen: dict[tuple, tuple[str, Path]] = {}
    for flag, path in outputs:
        path = Path(path)
        if str(path) == os.devnull:
            continue
        key = _identity(path)
        if key in ins:
            what, inp = ins[key]
            raise ValueError(f"{flag} {path} is {what} {inp} of this command: it would be overwritten "
                             "while it is read; choose another output path")
        if key in seen:
            other, opath = seen[key]
            raise ValueError(f"{flag} {path} and {other} {opath} are the same file: give each output "
                             "its own path")
        seen[key] = (flag, path)
        _check_writable(path, flag)
        _check_new(path, flag, force)


def _run_inputs(args: argparse.Namespace, scn) -> list[tuple[str, Path]]:
    """The files a run reads: its scenario file and its MJCF scene."""
    out = []
    source = getattr(args, "scenario_file", None) or getattr(args, "scenario_name", None)
    if source and Path(source).is_file():
        out.append(("the scenario file", Path(source)))
    if scn.scene is not None:
        try:
            from safemm.plants.paths import model_path

            out.append(("the MJCF scene", Path(model_path(scn.scene))))
        except Exception:  # a missing scene fails when the plant is built, in one line
            pass
    return out


def check_flags(args: argparse.Namespace) -> None:
    """Refuse flags of a ``run`` (or ``replay``) that contradict each other: one would be
    ignored without a word."""
    serve, connect = getattr(args, "serve", False), getattr(args, "connect", None)
    rrd, mcap = getattr(args, "rrd", None), getattr(args, "mcap", None)
    if serve and connect is not None:
        raise ValueError("--serve and --connect contradict each other: --serve starts its own viewer, "
                         "--connect streams to a running one; give one")
    if rrd is not None and serve:
        raise ValueError(f"--rrd {rrd} and --serve contradict each other: --serve writes no file; give one")
    if rrd is not None and getattr(args, "no_rrd", False):
        raise ValueError(f"--rrd {rrd} and --no-rrd contradict each other; give one")
    if mcap is not None and getattr(args, "no_mcap", False):
        raise ValueError(f"--mcap {mcap} and --no-mcap contradict each other; give one")


def _probe_connect(addr: str | None, timeout_s: float = 2.0) -> None:
    """Raise ValueError (in one line) if no viewer listens at a ``--connect`` address,
    instead of a run that waits for it and ends with rerun's errors."""
    import socket
    from urllib.parse import urlsplit

    from safemm.logging import DEFAULT_CONNECT

    if addr is None:
        return
    url = DEFAULT_CONNECT if addr == "default" else addr
    parts = urlsplit(url.replace("rerun+", "", 1))
    host = parts.hostname or "127.0.0.1"
    try:
        port = parts.port or (443 if parts.scheme == "https" else 80)
    except ValueError as exc:
        raise ValueError(f"--connect {addr!r}: {exc}") from None
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise ValueError(f"--connect {url}: no rerun viewer answers at {host}:{port} "
                         f"({exc.strerror or exc}); start one with `rerun`, or drop --connect") from None


def _prepare_outputs(args: argparse.Namespace, scn) -> list[Path]:
    """Check every output of a run before it starts, and choose (and reserve) the default
    log names; return the reserved files (removed again if the run never starts)."""
    from safemm.logging import check_connect, default_mcap_path, default_rrd_path

    check_flags(args)
    check_connect(args.connect)
    if getattr(args, "foxglove", None) is not None:
        if args.no_mcap:
            raise ValueError(f"--foxglove {args.foxglove} serves the MCAP's messages live: drop --no-mcap")
        _check_port(args.foxglove)
    outputs = []
    if args.summary_json and args.summary_json != "-":
        outputs.append(("--summary-json", Path(args.summary_json)))
    if args.mcap is not None and not args.no_mcap:
        outputs.append(("--mcap", Path(args.mcap)))
    if args.rrd is not None and not args.no_rrd and not args.serve:
        outputs.append(("--rrd", Path(args.rrd)))
    check_output_paths(outputs, _run_inputs(args, scn), force=getattr(args, "force", False))
    _probe_connect(args.connect)
    reserved: list[Path] = []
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


_WRITE_ERRORS = (OSError, RuntimeError)
"""What a logger raises when its file cannot be written: OSError, and RuntimeError from
rerun's and Foxglove's writers (``Failed to write: No space left on device``)."""


class _GuardedLogger:
    """A RunLogger whose write failures (full disk, removed folder, ...) are noted in
    ``failures`` instead of ending the run: the logger stops, the other outputs go on and
    are finalised, and the file is reported incomplete.

    Parameters
    ----------
    inner : RunLogger
    flag : str
        The output's flag (``"--rrd"``, ``"--mcap"``), for the report.
    path : Path or None
        The file written (None: no file, e.g. only ``--connect``).
    failures : dict
        ``{flag: (path, reason)}``, shared by the run's loggers.
    """

    def __init__(self, inner, flag: str, path: Path | None, failures: dict) -> None:
        self.inner, self.flag, self.path, self.failures = inner, flag, path, failures

    @property
    def failed(self) -> bool:
        return self.flag in self.failures

    def _fail(self, exc: BaseException | str) -> None:
        reason = exc if isinstance(exc, str) else " ".join(str(exc).split()) or type(exc).__name__
        self.failures.setdefault(self.flag, (self.path, reason + _disk_full_hint(self.path)))

    def begin(self, info, gp) -> None:
        if not self.failed:
            try:
                self.inner.begin(info, gp)
            except _WRITE_ERRORS as exc:
                self._fail(exc)

    def log_step(self, record, gp) -> None:
        if not self.failed:
            try:
                self.inner.log_step(record, gp)
            except _WRITE_ERRORS as exc:
                self._fail(exc)

    def end(self, summary: dict) -> None:
        failed_before = self.failed
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # reported below, in one line
            try:
                self.inner.end(summary)
            except _WRITE_ERRORS as exc:
                if not failed_before:
                    self._fail(exc)
        if failed_before:
            return
        undelivered = getattr(self.inner, "delivery_error", None)
        if undelivered:
            self._fail(undelivered)
        elif self.path is not None and not _is_output(self.path):
            self._fail("the file was removed during the run")


def _disk_full_hint(path: Path | None) -> str:
    """``"; its disk is full"`` when the file system of ``path`` has no room left (the
    writers' own words do not always say so), else ``""``."""
    if path is None:
        return ""
    try:
        vfs = os.statvfs(Path(path).parent)
    except OSError:
        return ""
    return "; its disk is full" if vfs.f_bavail * vfs.f_frsize < 64 * 1024 else ""


def _is_output(path: Path) -> bool:
    """Whether ``path`` is there to open: a file (or a device such as /dev/null)."""
    try:
        mode = Path(path).stat().st_mode
    except OSError:
        return False
    return stat.S_ISREG(mode) or stat.S_ISCHR(mode) or stat.S_ISFIFO(mode)


def _loggers(args, scn, tap: _SummaryTap | None = None, failures: dict | None = None,
             compiled=None):
    from safemm.logging import (
        McapLogger,
        RerunLogger,
        default_blueprint,
        default_mcap_path,
        start_rerun,
    )

    failures = {} if failures is None else failures

    def factory(info, gp0):
        if compiled is not None:
            compiled()  # the loop builds its loggers once the kernels are loaded
        out = []
        if not args.no_rrd or args.serve or args.connect:
            flag = "--serve" if args.serve else "--rrd" if not args.no_rrd else "--connect"
            try:
                rec = start_rerun(args, f"safemm-{scn.name}", default_blueprint(info, gp0))
            except _WRITE_ERRORS as exc:  # the file's header could not be written
                failures.setdefault(flag, (args.rrd if flag == "--rrd" else None,
                                           " ".join(str(exc).split())))
            else:
                rrd = Path(args.rrd) if flag == "--rrd" else None
                out.append(_GuardedLogger(RerunLogger(rec, frames=args.frames, disconnect_on_end=not args.serve),
                                          flag, rrd, failures))
                if args.serve:
                    print(f"serving the recording: open {args.serve_web_url} "
                          f"(or `rerun --connect {args.serve_grpc_url}`)", file=sys.stderr, flush=True)
        if not args.no_mcap:
            live = getattr(args, "foxglove", None)
            path = args.mcap or default_mcap_path(scn.name)
            try:
                # an existing file is overwritten only if the checks before the run allowed it
                # (--force, or a device such as /dev/null)
                replace = getattr(args, "force", False) or (Path(path).exists() and not Path(path).is_file())
                mcap = McapLogger(path, frames=args.frames, live_port=live, overwrite=replace)
            except _WRITE_ERRORS as exc:
                failures.setdefault("--mcap", (Path(path), " ".join(str(exc).split())))
            else:
                out.append(_GuardedLogger(mcap, "--mcap", Path(path), failures))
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
    incomplete = summary.get("incomplete_outputs")
    if incomplete:
        parts.append("INCOMPLETE: " + ", ".join(f"{k} {v}" if v else k for k, v in incomplete.items())
                     + " not completely written")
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
        why = summary.get("uncertified_fallback_reasons") or {}
        if why:
            top = next(iter(why))
            every = "fell back on every step with no certified return, " if (
                uncertified == steps) else ""
            parts.append(f"{every}why: {top} ({why[top]} steps)")
    why_all = summary.get("fallback_reasons") or {}
    mostly = (not summary.get("reached_goal") and isinstance(steps, int) and steps > 0
              and isinstance(fallback, int) and 2 * fallback >= steps)
    if fallback and (fallback == steps or mostly) and not uncertified and why_all:
        # certified, but (almost) never anything else: say why it did not explore
        top = max(why_all, key=why_all.get)
        every = "every step" if fallback == steps else f"{fallback} of {steps} steps"
        parts.append(f"fell back on {every}, why: {top} ({why_all[top]} steps)")
    held, why_held = summary.get("held_steps"), summary.get("held_reasons") or {}
    if held and why_held and not summary.get("reached_goal"):
        # certified, but standing still: say why it did not move nearer the goal
        top = max(why_held, key=why_held.get)
        parts.append(f"held its station on {held} steps, why: {top} ({why_held[top]} steps)")
    outside = summary.get("outside_safe_steps")
    if outside and uncertified:
        parts.append(f"ended outside the safe box on {outside} steps")
    parts.append(f"unsafe entries {unsafe if unsafe is not None else 'n/a'}")
    band = summary.get("band_violations")
    first = summary.get("first_band_violation_step")
    parts.append(f"band violations {band if band is not None else 'n/a'}"
                 + (f" (from step {first}: the guarantees in force then were dropped; the "
                    "band assumption failed)" if band and first is not None else ""))
    cert = summary.get("return_certified_steps")
    if cert is not None:
        parts.append(f"return certified on {cert} steps"
                     + (" ([safety] certify = false: no return is proved)"
                        if summary.get("certify") is False else ""))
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


def _register_stack_dumps() -> bool:
    """``kill -USR1 PID`` prints every thread's stack to the process's real stderr (a run
    that seems stuck), a previous handler chained; False where that cannot be set up
    (no SIGUSR1, or no stderr with a file descriptor)."""
    err = sys.__stderr__
    if not hasattr(signal, "SIGUSR1") or err is None:
        return False
    # chained only to a handler that was set: SIGUSR1's default action ends the process
    chain = signal.getsignal(signal.SIGUSR1) not in (signal.SIG_DFL, None)
    try:
        faulthandler.register(signal.SIGUSR1, file=err, all_threads=True, chain=chain)
    except (AttributeError, ValueError, OSError):
        return False
    return True


def run_command(args: argparse.Namespace) -> int:
    """``safemm run``: returns the exit status (see :data:`EXIT_EPILOG`)."""
    scn = load_run_scenario(args)
    reserved = _prepare_outputs(args, scn)
    previous = _install_sigterm()
    dumps = _register_stack_dumps() if previous is not None else False
    try:
        return _run(args, scn, reserved)
    finally:
        if dumps:
            faulthandler.unregister(signal.SIGUSR1)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous[0])
            if previous[1] is not None:  # None: a handler not set from Python
                signal.signal(signal.SIGINT, previous[1])


COLD_COMPILE_NOTE = "measured 2 to 6 minutes on a busy 2-core machine"
"""What the first run's compile took when measured from a fresh clone (an empty
``SAFEMM_CACHE``, no ``__pycache__``) on the project's shared 2-core machine at a load
of 4-5: 110 s for ``boat``, 351 s for ``quad`` (``safemm run SCENARIO --steps 2
--no-frames --no-rrd --no-mcap``), 299 s for ``safemm run quad`` (339 s to its summary);
the notice prints the time it took."""


class _CompileNotice:
    """The notice of a run that compiles its rollout kernels (cold numba cache): what it
    took when measured, then the seconds so far (one updating line on a terminal, a line
    every ``every_s`` otherwise), and the time it took once the kernels are loaded."""

    def __init__(self, name: str, stream=None, every_s: float = 30.0) -> None:
        self.name, self.stream, self.every_s = name, stream or sys.stderr, float(every_s)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def start(self) -> _CompileNotice:
        print(f"{self.name}: building the episode; this first run compiles the rollout kernels "
              f"({COLD_COMPILE_NOTE}); later runs load them from the cache",
              file=self.stream, flush=True)
        self._thread = threading.Thread(target=self._tick, name="safemm-compile-notice", daemon=True)
        self._thread.start()
        return self

    def _tick(self) -> None:
        while not self._stop.wait(1.0 if self._tty else self.every_s):
            elapsed = time.monotonic() - self._t0
            if self._tty:
                self.stream.write(f"\r  compiling ... {elapsed:.0f} s")
            else:
                self.stream.write(f"  still compiling ... {elapsed:.0f} s\n")
            self.stream.flush()

    def done(self) -> None:
        """Stop the ticking (idempotent) and say how long it took."""
        if self._thread is None or self._stop.is_set():
            return
        self._stop.set()
        self._thread.join()
        print(f"{chr(13) if self._tty else ''}  kernels compiled and loaded in "
              f"{time.monotonic() - self._t0:.0f} s", file=self.stream, flush=True)

    def stop(self) -> None:
        """Stop the ticking without a word (the run failed before its kernels loaded)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()


def _glossary() -> str:
    """Where the summary's terms are explained: the source tree's docs/glossary.md if
    this package runs from one, else its name in the repository."""
    path = Path(__file__).resolve().parent.parent / "docs" / "glossary.md"
    return str(path) if path.is_file() else "docs/glossary.md of the safemm repository"


def _incomplete_line(failures: dict) -> str:
    return "; ".join(f"{flag} {path if path is not None else ''} is INCOMPLETE ({reason})".replace("  ", " ")
                     for flag, (path, reason) in failures.items())


def _write_summary_json(args, summary: dict, failures: dict) -> None:
    """Write ``--summary-json``; if the file cannot be written, print the JSON to
    standard output instead (the summary is never lost) and note the failure."""
    text = json.dumps(summary, indent=2) + "\n"
    if args.summary_json == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    path = Path(args.summary_json)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", encoding="utf-8") as f:
            f.write(text)
    except OSError as exc:
        failures["--summary-json"] = (path, f"{exc.strerror or exc}; the JSON is on standard output")
        sys.stdout.write(text)
        sys.stdout.flush()


def _run(args: argparse.Namespace, scn, reserved: list[Path]) -> int:
    from threadpoolctl import threadpool_limits

    from safemm.loop import run_scenario

    to_stdout = args.summary_json == "-"
    text_out = sys.stderr if to_stdout else sys.stdout
    summary = None
    stopped: KeyboardInterrupt | None = None
    counts = _StepCounts()
    tap = _SummaryTap()
    failures: dict[str, tuple[Path | None, str]] = {}
    notice = _CompileNotice(scn.name).start() if not args.no_progress and kernel_cache_cold() else None
    try:
        with threadpool_limits(1):  # small matrices: BLAS threads only contend
            summary = run_scenario(
                scn,
                loggers=_loggers(args, scn, tap, failures, compiled=notice.done if notice else None),
                steps=args.steps,
                frames=args.frames and scn.plant == "mujoco",
                progress=not args.no_progress,
                on_step=counts,
                threads=args.threads,
            )
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (_Terminated)
        stopped = exc
    finally:
        if notice is not None:
            notice.stop()
        _remove_empty(reserved)  # names reserved for a run that never logged
    if summary is None:
        summary = tap.summary if tap.summary is not None else counts.summary(scn)
        summary["interrupted"] = True
    if failures:
        summary["incomplete_outputs"] = {flag: str(path) if path is not None else None
                                         for flag, (path, _) in failures.items()}
    _print_summary(summary, text_out, table=True)
    if args.summary_json:
        _write_summary_json(args, summary, failures)
    rrd = args.rrd if not args.serve and not args.no_rrd else None
    complete = [(flag, Path(p)) for flag, p in (("--rrd", rrd), ("--mcap", args.mcap),
                                                 ("--summary-json", args.summary_json if not to_stdout else None))
                if p is not None and flag not in failures and _is_output(Path(p))]
    if complete:
        print("wrote " + ", ".join(str(p) for _, p in complete), file=sys.stderr)
    for flag, p in complete:
        if flag == "--rrd":
            print(f"  open the recording: rerun {p}", file=sys.stderr)
        elif flag == "--mcap":
            layout = _layout_or_none(scn.system_obj().name)
            hint = f" and import the layout {layout}" if layout is not None else ""
            print(f"  Foxglove: open {p}{hint} (`safemm layout {scn.system_obj().name}` prints its path)",
                  file=sys.stderr)
    print(f"  the summary's terms: {_glossary()}", file=sys.stderr)
    if failures:
        print(f"safemm: error: {_incomplete_line(failures)}; the other outputs are finalised",
              file=sys.stderr)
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
    if failures:
        return EXIT_INCOMPLETE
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
    """``safemm replay``: re-log an MCAP into rerun and print its summary. Statuses
    (:data:`REPLAY_EPILOG`): a file that is not an MCAP is bad input (2), damaged bytes
    :data:`EXIT_CORRUPT`, a file cut short before its first message
    :data:`EXIT_CUT_SHORT`, an ``.rrd`` that could not be completely written
    :data:`EXIT_INCOMPLETE`; each one line on standard error."""
    from safemm.logging import read_run, replay, start_rerun
    from safemm.logging.replay import CorruptMcapError, CutShortMcapError, RecordingNotDelivered

    path = Path(args.mcap)
    if not path.is_file():
        raise FileNotFoundError(f"no such MCAP file: {path}" if not path.is_dir()
                                else f"{path} is a directory, not an MCAP file")
    check_flags(args)
    sink = argparse.Namespace(
        serve=args.serve,
        rrd=Path(args.rrd) if args.rrd else path.with_suffix(".replay.rrd"),
        no_rrd=False,
        connect=None,
    )
    if not args.serve:
        check_output_paths([("--rrd", sink.rrd)], [("the MCAP", path)], force=getattr(args, "force", False))
    try:
        run = read_run(path)
    except CorruptMcapError as exc:
        print(f"safemm: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_CORRUPT
    except CutShortMcapError as exc:
        print(f"safemm: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_CUT_SHORT
    try:
        rec = start_rerun(sink, f"safemm-replay-{path.stem}", None)
    except _WRITE_ERRORS as exc:
        if args.serve:  # e.g. the viewer's port is taken
            raise ValueError(f"--serve: cannot serve the replay ({exc})") from None
        print(f"safemm: error: --rrd {sink.rrd} could not be written ({' '.join(str(exc).split())})",
              file=sys.stderr)
        return EXIT_INCOMPLETE
    if args.serve:
        print(f"serving the replay: open {sink.serve_web_url} (or `rerun --connect {sink.serve_grpc_url}`)",
              file=sys.stderr, flush=True)
    else:
        print(f"writing {sink.rrd}", file=sys.stderr)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a failed write is reported below, in one line
        warnings.simplefilter("ignore", UserWarning)  # a cut file: said below, in one line
        failure = None
        try:
            summary = replay(run, rec, disconnect=not args.serve)
        except RecordingNotDelivered as exc:
            failure, summary = exc.reason, exc.summary
        except _WRITE_ERRORS as exc:
            failure, summary = " ".join(str(exc).split()), None
    if failure is None and not args.serve and not _is_output(sink.rrd):
        failure = "the file was removed during the replay"
    if args.serve and failure is None:
        _serve_until_interrupted()
    if summary is not None and summary.get("truncated"):
        print(f"{path}: the file was cut short (no footer: the writer was killed); replayed the "
              f"{len(run.steps)} step(s) it holds", file=sys.stderr)
    if summary is not None:
        if "solve_time_s" in summary and "modes" in summary:
            _print_summary(summary)
        else:
            print(json.dumps(summary, indent=2))
    if failure is not None:
        print(f"safemm: error: --rrd {sink.rrd} is INCOMPLETE ({failure})", file=sys.stderr)
        return EXIT_INCOMPLETE
    if not args.serve:
        print(f"wrote {sink.rrd}\n  open it: rerun {sink.rrd}", file=sys.stderr)
    return 0


def _sim_parser(default: str, prog: str | None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=f"safemm run {default}, as a script; "
                                "every flag as `safemm run`", epilog=EXIT_EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_run_args(p, sim_default=default)
    return p


def sim_main(default: str, argv: list[str] | None = None) -> int:
    """``safemm run`` for the ``sims/`` scripts: the built-in scenario ``default`` unless
    ``--scenario`` names another built-in or a file; every other flag as ``safemm run``
    (no positional scenario)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    _quiet_writers()
    argv = list(sys.argv[1:] if argv is None else argv)
    prog = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else None
    args = _sim_parser(default, prog).parse_args(argv)
    # load_scenario takes a built-in name or a file alike
    args.scenario_file, args.scenario_name = None, args.scenario_arg
    return _guarded(lambda: run_command(args))


def _quiet_writers() -> None:
    """Silence the writers' own messages about a failed write (rerun: six lines for a
    full disk; Foxglove: one per message); the command reports every incomplete output
    itself, in one line. ``RUST_LOG=warn`` brings rerun's back."""
    import logging

    os.environ.setdefault("RUST_LOG", "off")
    logging.getLogger("foxglove.log_sink_set").setLevel(logging.ERROR)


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
    if any("case_studies.md" in r["description"] for r in rows):  # on stderr: stdout is one row a line
        print("(case_studies.md A / B: the paper's sections V-A / V-B; docs/case_studies.md says where "
              "each number is)", file=sys.stderr)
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
    _quiet_writers()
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
