"""Logging of closed-loop runs: rerun (live or ``.rrd``), MCAP (Foxglove) and MCAP replay.

The loggers implement :class:`safemm.records.RunLogger`. Library code never sets up a
rerun recording itself: the caller creates the :class:`rerun.RecordingStream` and passes it
to :class:`RerunLogger`. :func:`start_rerun` is the one place where a recording gets its
sinks (file, gRPC connection, served web viewer); it is meant for the command line and the
simulation scripts, not for library code::

    parser = argparse.ArgumentParser()
    add_logging_args(parser)
    args = parser.parse_args()
    loggers = []
    if not args.no_rrd or args.serve or args.connect:
        rec = start_rerun(args, "safemm-car", default_blueprint(info, gp0))
        loggers.append(RerunLogger(rec, frames=args.frames, disconnect_on_end=not args.serve))
    if not args.no_mcap:
        loggers.append(McapLogger(args.mcap or default_mcap_path("car"), frames=args.frames))
    logger = MultiLogger(loggers)
    try:
        logger.begin(info, gp0)
        ...
    finally:
        logger.end(summary)
"""

from __future__ import annotations

import argparse
import os
import re
import time
import warnings
from collections.abc import Iterable
from pathlib import Path
from urllib.parse import quote

import rerun as rr
import rerun.blueprint as rrb

from safemm.logging.blueprint import default_blueprint
from safemm.logging.foxglove_layout import foxglove_layout
from safemm.logging.mcap_log import McapLogger
from safemm.logging.replay import read_run, replay
from safemm.logging.rerun_log import RerunLogger
from safemm.records import GPSnapshot, RunInfo, RunLogger, StepRecord

__all__ = [
    "RerunLogger",
    "McapLogger",
    "MultiLogger",
    "default_blueprint",
    "replay",
    "read_run",
    "foxglove_layout",
    "add_logging_args",
    "start_rerun",
    "default_rrd_path",
    "default_mcap_path",
    "unique_log_path",
    "safe_file_stem",
    "check_connect",
    "LOG_DIR",
]

LOG_DIR = Path("logs")
"""Folder of the default log files (relative to the working directory)."""


def _stamp() -> str:
    return time.strftime("%Y%m%d-%H%M%S")


def safe_file_stem(name: str) -> str:
    """``name`` as a file name stem that stays in its folder: every character other than
    letters, digits, ``.``, ``_`` and ``-`` becomes ``_`` and leading dots are dropped
    (a scenario named ``../x`` is written as ``_x``, not outside ``logs/``)."""
    if not isinstance(name, str):
        raise TypeError(f"a file name stem must be a string, got {type(name).__name__}: {name!r}")
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", name).lstrip(".")
    return stem or "run"


def unique_log_path(name: str, suffix: str, folder: str | Path | None = None) -> Path:
    """``<folder>/<name>-<timestamp><suffix>`` (folder :data:`LOG_DIR` by default, created),
    reserved by creating it empty and exclusively: a second call in the same second, in
    this process or another, gets ``-2``, ``-3``, ... appended instead of the same file.

    Raises
    ------
    ValueError
        If the folder cannot be created or written (the message names it).
    """
    base = Path(LOG_DIR if folder is None else folder)
    try:
        base.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot create the log folder {base}: {exc.strerror or exc}") from None
    stem = f"{safe_file_stem(name)}-{_stamp()}"
    for i in range(1, 10_000):
        path = base / (f"{stem}{suffix}" if i == 1 else f"{stem}-{i}{suffix}")
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
        except FileExistsError:
            continue
        except OSError as exc:
            raise ValueError(f"cannot write in the log folder {base}: {exc.strerror or exc}") from None
        return path
    raise ValueError(f"no free log file name {stem}-N{suffix} in {base}")


def default_rrd_path(app_id: str) -> Path:
    """``logs/<app_id>-<timestamp>.rrd``, unique and reserved (:func:`unique_log_path`)."""
    return unique_log_path(app_id, ".rrd")


def default_mcap_path(name: str) -> Path:
    """``logs/<name>-<timestamp>.mcap``, unique and reserved (:func:`unique_log_path`;
    :class:`McapLogger` accepts the empty reserved file)."""
    return unique_log_path(name, ".mcap")


def check_connect(addr: str | None) -> None:
    """Check a ``--connect`` address before a run starts (``None`` and ``"default"``, the
    viewer's standard address, pass).

    Raises
    ------
    ValueError
        If rerun cannot parse ``addr`` as a viewer's gRPC URL; the message names it.
    """
    if addr is None or addr == "default":
        return
    if not isinstance(addr, str) or not addr.strip():
        raise ValueError(f"--connect needs a rerun URL such as {DEFAULT_CONNECT}, got {addr!r}")
    try:
        rr.GrpcSink(addr)  # only parses the URL; connects when a recording uses it
    except Exception as exc:
        raise ValueError(f"--connect {addr!r} is not a rerun viewer URL (such as {DEFAULT_CONNECT}): {exc}") from None


DEFAULT_CONNECT = "rerun+http://127.0.0.1:9876/proxy"
"""The standard address of a running rerun viewer."""

WEB_PORT = 9090
"""Port of the web viewer served by ``--serve``."""


class MultiLogger:
    """Fan a run out to several :class:`~safemm.records.RunLogger`.

    ``begin`` and ``log_step`` stop at the first failing logger and re-raise; ``end``
    calls every logger's ``end`` even if some fail, then re-raises the first failure.

    Parameters
    ----------
    loggers : iterable of RunLogger
    """

    def __init__(self, loggers: Iterable[RunLogger]) -> None:
        self.loggers = list(loggers)
        for lg in self.loggers:
            if not all(callable(getattr(lg, name, None)) for name in ("begin", "log_step", "end")):
                raise TypeError(f"{lg!r} is not a RunLogger (needs begin, log_step, end)")

    def begin(self, info: RunInfo, gp: GPSnapshot | None) -> None:
        for lg in self.loggers:
            lg.begin(info, gp)

    def log_step(self, record: StepRecord, gp: GPSnapshot | None) -> None:
        for lg in self.loggers:
            lg.log_step(record, gp)

    def end(self, summary: dict) -> None:
        first: BaseException | None = None
        for lg in self.loggers:
            try:
                lg.end(summary)
            except BaseException as exc:
                if first is None:
                    first = exc
                else:
                    warnings.warn(f"{type(lg).__name__}.end failed too: {exc!r}", stacklevel=2)
        if first is not None:
            raise first


def add_logging_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the logging flags to ``parser`` and return it.

    ``--rrd PATH`` (default ``logs/<app>-<timestamp>.rrd``), ``--serve`` (serve a web
    viewer instead of writing the file), ``--connect [ADDR]`` (stream to a running viewer,
    default its standard address), ``--mcap PATH`` (default
    ``logs/<name>-<timestamp>.mcap``), ``--no-mcap``, ``--no-rrd``, ``--frames/--no-frames``
    (camera frames of MuJoCo plants, on by default).
    """
    g = parser.add_argument_group("logging")
    g.add_argument("--rrd", type=Path, default=None, metavar="PATH", help="rerun file (default logs/<app>-<timestamp>.rrd)")
    g.add_argument("--serve", action="store_true", help="serve a rerun web viewer instead of writing the .rrd")
    g.add_argument("--connect", nargs="?", const="default", default=None, metavar="ADDR",
                   help="stream to a running rerun viewer (default address if ADDR is omitted)")
    g.add_argument("--mcap", type=Path, default=None, metavar="PATH", help="MCAP file (default logs/<name>-<timestamp>.mcap)")
    g.add_argument("--no-mcap", action="store_true", help="do not write the MCAP file")
    g.add_argument("--no-rrd", action="store_true", help="do not write the .rrd file")
    g.add_argument("--frames", action=argparse.BooleanOptionalAction, default=True, help="log MuJoCo camera frames")
    return parser


def start_rerun(args: argparse.Namespace, app_id: str, blueprint: rrb.BlueprintLike | None) -> rr.RecordingStream:
    """Create the run's recording and give it its sinks from ``args``.

    This is the only function of the package that sets up rerun sinks; library code takes
    a :class:`rerun.RecordingStream` instead. ``--serve`` serves a web viewer (gRPC + web,
    no file); otherwise the recording goes to ``--rrd`` (default
    ``logs/<app_id>-<timestamp>.rrd``) unless ``--no-rrd``, and also to the viewer at
    ``--connect``. With no sink at all the returned recording is disabled.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed with :func:`add_logging_args`.
    app_id : str
        Rerun application id, also the default file stem.
    blueprint : rerun blueprint or None
        Default layout sent with the recording.

    Returns
    -------
    rerun.RecordingStream
        The recording; ``args.rrd`` is set to the file written (the default path when
        it was ``None``). With ``--serve``, ``args.serve_grpc_url`` and
        ``args.serve_web_url`` are set to the served addresses; give the logger
        ``disconnect_on_end=False`` (and :func:`replay` ``disconnect=False``) so that
        the viewer outlives the run.

    Raises
    ------
    ValueError
        If ``--connect`` is not a rerun URL (:func:`check_connect`).
    """
    if not isinstance(app_id, str) or not app_id:
        raise ValueError(f"app_id must be a non-empty string, got {app_id!r}")
    if args.serve:
        rec = rr.RecordingStream(app_id)
        url = rec.serve_grpc(default_blueprint=blueprint)
        rr.serve_web_viewer(connect_to=url, open_browser=False, web_port=WEB_PORT)
        args.serve_grpc_url = url
        args.serve_web_url = f"http://127.0.0.1:{WEB_PORT}/?url={quote(url, safe='')}"
        return rec
    sinks: list = []
    if not args.no_rrd:
        if args.rrd is None:
            args.rrd = default_rrd_path(app_id)
        Path(args.rrd).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(args.rrd)))
    if args.connect is not None:
        check_connect(args.connect)
        sinks.append(rr.GrpcSink() if args.connect == "default" else rr.GrpcSink(args.connect))
    if not sinks:
        return rr.RecordingStream(app_id, default_enabled=False)
    rec = rr.RecordingStream(app_id)
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    return rec
