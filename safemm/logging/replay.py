"""Replay a recorded MCAP run into rerun (:func:`replay`).

The MCAP written by :class:`~safemm.logging.McapLogger` carries the run's
:class:`~safemm.records.RunInfo`, every :class:`~safemm.records.StepRecord` and
:class:`~safemm.records.GPSnapshot` as JSON (:mod:`safemm.logging.codec`) and the camera
frames as JPEG; the replay rebuilds them and logs them through
:class:`~safemm.logging.RerunLogger`, so the result looks exactly like a live run.

A file cut short (the writer was killed: no footer, or a last record cut off) is read as
far as it goes (:attr:`RecordedRun.truncated`; a file without MCAP's closing magic whose
last record runs past its end). A file whose bytes are damaged (a chunk's
CRC does not match, a record is invalid, or the reader runs past the end of a file that
does end with MCAP's closing magic) raises :class:`CorruptMcapError` instead: its records
cannot be trusted.
"""

from __future__ import annotations

import io
import json
import struct
import warnings
from pathlib import Path
from typing import BinaryIO

import numpy as np
import rerun as rr
from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
from mcap.reader import NonSeekingReader

from safemm.logging import codec
from safemm.logging.blueprint import default_blueprint
from safemm.logging.mcap_log import TOPICS
from safemm.logging.rerun_log import RerunLogger
from safemm.records import MODES, GPSnapshot, RunInfo, StepRecord

__all__ = ["replay", "read_run", "RecordedRun", "rebuilt_summary", "CorruptMcapError", "NotMcapError",
           "CutShortMcapError", "RecordingNotDelivered"]

_MAGIC = b"\x89MCAP0\r\n"

_CUT_SHORT = (EndOfFile, struct.error, RecordLengthLimitExceeded)
"""What the MCAP reader raises when the data ends inside a record; a killed writer also
leaves the chunk it was filling with its placeholder length (2^64 - 1), past any limit."""


class CorruptMcapError(ValueError):
    """An MCAP file whose bytes are damaged (not merely cut short); the message names the
    file and the reader's error."""


class NotMcapError(ValueError):
    """A file that is not an MCAP file at all (it does not start with MCAP's magic: an
    ``.rrd``, a text file, random bytes); the message names the file."""


class CutShortMcapError(ValueError):
    """An MCAP file cut short before its first message (an empty file, a part of the
    magic, a header only): nothing to replay; the message names the file."""


def _not_mcap(data: bytes, name: str) -> ValueError:
    """The error for ``data`` that does not start with MCAP's magic."""
    if _MAGIC.startswith(data):
        return CutShortMcapError(f"{name} is cut short: {len(data)} bytes, not even MCAP's 8-byte magic; "
                                 "nothing to replay")
    if data.startswith((b"RRF2", b"RRF0", b"RRF1")):
        return NotMcapError(f"{name} is not an MCAP file but a rerun recording: open it with `rerun {name}`")
    head = data[:8].hex(" ")
    return NotMcapError(f"{name} is not an MCAP file (it starts with the bytes {head}, not MCAP's magic "
                        f"{_MAGIC.hex(' ')})")


class RecordingNotDelivered(RuntimeError):
    """:func:`replay` could not deliver the whole recording to its sink (a full disk);
    :attr:`summary` is the run's summary all the same, :attr:`reason` rerun's word."""

    def __init__(self, reason: str, summary: dict) -> None:
        super().__init__(f"the recording was not fully delivered: {reason}")
        self.reason, self.summary = reason, summary


class RecordedRun:
    """What :func:`read_run` recovers from an MCAP file.

    Attributes
    ----------
    info : RunInfo or None
    gp0 : GPSnapshot or None
        The GP logged by ``begin``.
    steps : list of (StepRecord, GPSnapshot or None)
        In step order, each with the GP after its update.
    frames : dict of int to bytes
        JPEG camera frames by step index.
    metadata : dict of str to dict
        Metadata records by name.
    truncated : bool
        Whether the file had no footer (writer killed) or ended mid-record.
    """

    def __init__(self) -> None:
        self.info: RunInfo | None = None
        self.gp0: GPSnapshot | None = None
        self.steps: list[tuple[StepRecord, GPSnapshot | None]] = []
        self.frames: dict[int, bytes] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.truncated = False


def _protobuf_fields(buf: bytes) -> dict[int, bytes | int]:
    """Top-level fields of a protobuf message (varint and length-delimited only)."""
    out: dict[int, bytes | int] = {}
    i, n = 0, len(buf)

    def varint(j: int) -> tuple[int, int]:
        shift = value = 0
        while True:
            b = buf[j]
            value |= (b & 0x7F) << shift
            j += 1
            if not b & 0x80:
                return value, j
            shift += 7

    while i < n:
        key, i = varint(i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            out[field], i = varint(i)
        elif wire == 2:
            length, i = varint(i)
            out[field] = bytes(buf[i : i + length])
            i += length
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire} in field {field}")
    return out


def _open(source: str | Path | bytes | BinaryIO) -> bytes:
    if isinstance(source, (str, Path)):
        p = Path(source)
        if not p.is_file():
            raise FileNotFoundError(f"MCAP file not found: {p}")
        return p.read_bytes()
    if isinstance(source, (bytes, bytearray)):
        return bytes(source)
    if hasattr(source, "read"):
        source.seek(0)
        return source.read()
    raise TypeError(f"source must be a path, bytes or a binary file, got {type(source).__name__}")


def _cut_or_corrupt(exc: Exception, data: bytes, name: str) -> None:
    """Return if ``exc`` means the data was cut short (the writer was killed); raise
    :class:`CorruptMcapError` if the bytes are damaged."""
    if isinstance(exc, _CUT_SHORT) and not (len(data) > 2 * len(_MAGIC) and data.endswith(_MAGIC)):
        return
    what = " ".join(str(exc).split()) or "the data ends inside a record of a file that has its closing magic"
    raise CorruptMcapError(f"{name} is a corrupted MCAP file ({type(exc).__name__}: {what}); not replayed") from None


def read_run(source: str | Path | bytes | BinaryIO) -> RecordedRun:
    """Recover a run from an MCAP file, as far as it goes if the writer was killed.

    Chunk and data-section CRCs are checked.

    Parameters
    ----------
    source : path, bytes or binary file

    Raises
    ------
    NotMcapError
        If the data does not start with MCAP's magic (an ``.rrd``, random bytes).
    CutShortMcapError
        If the file was cut short before its first message (nothing to replay).
    CorruptMcapError
        If the file's bytes are damaged (CRC mismatch, invalid record), as opposed to cut.
    ValueError
        If the file holds no ``/run/info`` message (not a safemm run).
    """
    data = _open(source)
    name = str(source) if isinstance(source, (str, Path)) else "<stream>"
    if not data.startswith(_MAGIC):
        raise _not_mcap(data, name)
    run = RecordedRun()
    # a whole file ends with the magic after its header and footer (an 8-byte file of
    # the magic alone is cut short, not complete)
    run.truncated = not (len(data) > 2 * len(_MAGIC) and data.endswith(_MAGIC))
    try:
        for md in NonSeekingReader(io.BytesIO(data), validate_crcs=True).iter_metadata():
            run.metadata[md.name] = dict(md.metadata)
    except Exception as exc:
        _cut_or_corrupt(exc, data, name)
        run.truncated = True
    records: list[dict] = []
    gps: dict[int, GPSnapshot] = {}
    gp_static: dict[str, object] = {"grid": None, "truth": None}
    frames_by_time: dict[int, bytes] = {}
    wanted = [TOPICS[k] for k in ("info", "record", "gp", "camera")]
    try:
        reader = NonSeekingReader(io.BytesIO(data), validate_crcs=True)
        for _schema, channel, msg in reader.iter_messages(topics=wanted, log_time_order=False):
            if channel.topic == TOPICS["info"] and run.info is None:
                run.info = codec.info_from_json(json.loads(msg.data))
            elif channel.topic == TOPICS["record"]:
                d = json.loads(msg.data)
                d["_log_time"] = msg.log_time
                records.append(d)
            elif channel.topic == TOPICS["gp"]:
                d = json.loads(msg.data)
                for key in ("grid", "truth"):
                    if d.get(f"same_{key}"):
                        d[key] = gp_static[key]
                    else:
                        gp_static[key] = d.get(key)
                gps[int(d.get("after_step", -1))] = codec.gp_from_json(d)
            elif channel.topic == TOPICS["camera"]:
                fields = _protobuf_fields(msg.data)
                frames_by_time[msg.log_time] = fields.get(2, b"")
    except Exception as exc:
        _cut_or_corrupt(exc, data, name)
        run.truncated = True
    if run.info is None:
        if run.truncated:
            raise CutShortMcapError(f"{name} was cut short ({len(data)} bytes) before its first message; "
                                    "nothing to replay")
        raise ValueError(f"{name} is an MCAP file but not a safemm run (no /run/info message)")
    run.gp0 = gps.get(-1)
    for d in sorted(records, key=lambda r: int(r["k"])):
        rec = codec.record_from_json(d)
        run.steps.append((rec, gps.get(rec.k)))
        if d["_log_time"] in frames_by_time:
            run.frames[rec.k] = frames_by_time[d["_log_time"]]
    return run


def _summary(run: RecordedRun) -> dict:
    md = run.metadata.get("summary")
    if md is not None:
        out = {}
        for k, v in md.items():
            try:
                out[k] = json.loads(v)
            except json.JSONDecodeError:
                out[k] = v
        out["rebuilt"] = False
    else:
        out = rebuilt_summary(run)
    out["truncated"] = run.truncated
    return out


def _percentile(values: list[float], q: float) -> float:
    v = [x for x in values if np.isfinite(x)]
    return float(np.percentile(v, q)) if v else float("nan")


def rebuilt_summary(run: RecordedRun) -> dict:
    """A run summary with the loop's keys, rebuilt from the recorded steps (for a file
    whose writer never wrote its ``summary``): ``interrupted`` and ``rebuilt`` are true,
    ``reached_goal`` says whether the last recorded state lies in the goal box."""
    recs = [r for r, _ in run.steps]
    info = run.info
    solve = [r.solve_time_s for r in recs if r.solver_status != "committed"]
    unsafe = int(sum(bool(r.unsafe_hit) for r in recs))
    last = recs[-1].x_next if recs else (info.x0 if info is not None else None)
    reached = bool(info is not None and last is not None and info.goal.contains(np.asarray(last, float)))
    return {
        "scenario": info.scenario if info is not None else None,
        "plant": info.plant if info is not None else None,
        "system": info.system if info is not None else None,
        "reached_goal": reached,
        "safe": unsafe == 0,
        "steps": len(recs),
        "unsafe_entries": unsafe,
        "band_violations": int(sum(bool(r.band_violation) for r in recs)),
        "fallback_steps": int(sum(r.mode == "fallback" for r in recs)),
        "return_certified_steps": int(sum(r.return_certified is True for r in recs)),
        "modes": {m: int(sum(r.mode == m for r in recs)) for m in MODES},
        "containment": {
            "checked": int(sum(bool(r.containment_checked) for r in recs)),
            "violations": int(sum(bool(r.containment_checked) and not r.contained for r in recs)),
        },
        "solve_time_s": {
            "median": _percentile(solve, 50),
            "p95": _percentile(solve, 95),
            "max": float(max(solve)) if solve else float("nan"),
        },
        "final_state": None if last is None else [float(v) for v in np.asarray(last, float)],
        "interrupted": True,
        "rebuilt": True,
    }


def replay(path: str | Path | bytes | BinaryIO | RecordedRun, recording: rr.RecordingStream, *,
           disconnect: bool = True) -> dict:
    """Re-log a recorded MCAP run through :class:`RerunLogger` into ``recording``.

    Sends :func:`default_blueprint` of the run (with its first GP snapshot), then the same entities as a live run.

    Parameters
    ----------
    path : path, bytes, binary file or RecordedRun
        An MCAP written by :class:`~safemm.logging.McapLogger`, possibly without footer,
        or what :func:`read_run` recovered from one.
    recording : rerun.RecordingStream
        Destination (the caller sets its sink).
    disconnect : bool
        Disconnect the recording at the end, which finalises an ``.rrd`` file; pass
        ``False`` when serving a viewer that must outlive the replay.

    Returns
    -------
    dict
        The run's summary: from the ``summary`` metadata, or rebuilt from the messages if
        the writer never finished (``rebuilt: True``); ``truncated`` says whether the
        file was cut. A cut file also raises a :class:`UserWarning`.

    Raises
    ------
    CorruptMcapError
        If the file is damaged (see :func:`read_run`).
    RecordingNotDelivered
        If the recording could not be delivered to its sink (a full disk).
    """
    if not isinstance(recording, rr.RecordingStream):
        raise TypeError(f"recording must be a rerun.RecordingStream, got {type(recording).__name__}")
    run = path if isinstance(path, RecordedRun) else read_run(path)
    if run.truncated:
        warnings.warn(
            f"MCAP {path if isinstance(path, (str, Path)) else '<stream>'} is truncated (no footer: the writer was "
            f"killed); replaying the {len(run.steps)} step(s) recovered",
            UserWarning,
            stacklevel=2,
        )
    recording.send_blueprint(default_blueprint(run.info, run.gp0))
    logger = RerunLogger(recording, disconnect_on_end=disconnect)
    summary = _summary(run)
    logger.begin(run.info, run.gp0)
    for rec, gp in run.steps:
        logger.log_step(rec, gp)
        if rec.k in run.frames:
            logger.log_encoded_frame(rec.k, rec.t, run.frames[rec.k])
    logger.end(summary)
    if logger.delivery_error is not None:
        raise RecordingNotDelivered(logger.delivery_error, summary)
    return summary
