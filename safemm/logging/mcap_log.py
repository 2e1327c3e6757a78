"""Log a closed-loop run to an MCAP file with Foxglove-native messages (:class:`McapLogger`).

Topics (``log_time`` = wall-clock start of the run + simulated time):

=================  =========================  =============================================
topic              schema                     content
=================  =========================  =============================================
/run/info          safemm.RunInfo (JSON)      the run's static description, once
/run/record        safemm.StepRecord (JSON)   every step, enough to rebuild it (replay)
/run/gp            safemm.GPSnapshot (JSON)   GP after begin (``after_step = -1``) and steps
/state             safemm.State (JSON)        ``k``, ``t`` and one field per state
/input             safemm.Input (JSON)        ``k``, ``t`` and one field per input
/telemetry         safemm.Telemetry (JSON)    mode, planning time, containment, GP size,
                                              band violation, return certificate
/scene/static      foxglove.SceneUpdate       safe, goal and unsafe boxes (main plane)
/scene/plan        foxglove.SceneUpdate       plan tube (labelled by mode), enclosures,
                                              predicted box; deleted when absent
/scene/path        foxglove.SceneUpdate       the plant's trajectory, one LinePrimitive a step
/tf                foxglove.FrameTransform    ``world`` -> ``plant`` on the main plane
/log               foxglove.Log               events and mode changes (band violations
                                              WARNING, unsafe entries ERROR)
/camera            foxglove.CompressedImage   MuJoCo frames (JPEG)
=================  =========================  =============================================

The 3-D scene shows the main plane ``RunInfo.plane`` as ``(x, y)`` with ``z = 0``; boxes
are cubes 2 % of the plane's extent thick, infinite corners drawn at the border of the
plane's extent. Metadata records: ``scenario`` (RunInfo.config as JSON), ``run``,
``versions`` (safemm, numpy, mujoco, rerun-sdk, mcap, foxglove-sdk) and, written by
:meth:`McapLogger.end`, ``summary``. The MJCF scene and every file it includes are
attachments. The writer flushes at least once a second, so a killed run loses at most the
last second.
"""

from __future__ import annotations

import io
import json
import time
import warnings
import xml.etree.ElementTree as ET
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import BinaryIO

import foxglove
import numpy as np
from foxglove import channels as fch
from foxglove import messages as fm

from safemm.logging import codec
from safemm.logging.events import (
    ERROR,
    INFO,
    MODE_LABELS,
    WARNING,
    step_log_lines,
    summary_level,
    summary_safe,
)
from safemm.logging.rerun_log import MODE_COLORS, drawable_corners, plane_extent
from safemm.records import MODES, GPSnapshot, RunInfo, StepRecord

__all__ = ["McapLogger", "package_versions", "mjcf_files", "TOPICS"]

TOPICS = {
    "info": "/run/info",
    "record": "/run/record",
    "gp": "/run/gp",
    "state": "/state",
    "input": "/input",
    "telemetry": "/telemetry",
    "static": "/scene/static",
    "plan": "/scene/plan",
    "path": "/scene/path",
    "tf": "/tf",
    "log": "/log",
    "camera": "/camera",
}
"""Topic of each channel."""

FLUSH_PERIOD_S = 1.0
"""Longest wall time between two flushes (s)."""

_VERSIONED = ("safemm", "numpy", "mujoco", "rerun-sdk", "mcap", "foxglove-sdk")


def package_versions() -> dict[str, str]:
    """Installed versions of the packages a run depends on (``"missing"`` if absent)."""
    out = {}
    for name in _VERSIONED:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def mjcf_files(path: str | Path) -> list[Path]:
    """The MJCF file ``path`` and every file it ``<include>``s, recursively, in order.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist (a missing included file only warns).
    """
    root = Path(path)
    if not root.is_file():
        raise FileNotFoundError(f"MJCF file not found: {root}")
    seen: list[Path] = []

    def visit(p: Path) -> None:
        p = p.resolve()
        if p in seen:
            return
        seen.append(p)
        try:
            tree = ET.parse(p)
        except ET.ParseError as exc:
            warnings.warn(f"cannot parse MJCF {p} for includes: {exc}", stacklevel=3)
            return
        for inc in tree.iter("include"):
            f = inc.get("file")
            if f is None:
                continue
            child = (p.parent / f)
            if child.is_file():
                visit(child)
            else:
                warnings.warn(f"MJCF {p} includes {f!r}, which does not exist", stacklevel=3)

    visit(root)
    return seen


def _color(rgb: tuple[int, int, int], alpha: float) -> fm.Color:
    return fm.Color(r=rgb[0] / 255, g=rgb[1] / 255, b=rgb[2] / 255, a=alpha)


_IDENTITY = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def _cubes(lo: np.ndarray | None, hi: np.ndarray | None, dims: list[int], ext, thick: float, z: float, color: fm.Color) -> list[fm.CubePrimitive]:
    """Cubes of the drawable boxes ``[lo, hi]`` on ``dims`` (see
    :func:`~safemm.logging.rerun_log.drawable_corners`: None gives none, NaN boxes are
    left out, infinite corners are drawn at ``ext``'s border)."""
    lo2, hi2 = drawable_corners(lo, hi, dims, ext)
    c, s = (lo2 + hi2) / 2, hi2 - lo2
    return [
        fm.CubePrimitive(
            pose=fm.Pose(position=fm.Vector3(x=float(ci[0]), y=float(ci[1]), z=z), orientation=_IDENTITY),
            size=fm.Vector3(x=float(si[0]), y=float(si[1]), z=thick),
            color=color,
        )
        for ci, si in zip(c, s)
    ]


def _label(lo: np.ndarray | None, hi: np.ndarray | None, dims: list[int], ext, z: float, text: str,
           rgb: tuple[int, int, int]) -> list[fm.TextPrimitive]:
    """A text label at the top edge of the last drawable box ``[lo, hi]`` (fixed size on
    screen, facing the camera); none if no box can be drawn."""
    lo2, hi2 = drawable_corners(lo, hi, dims, ext)
    if not len(lo2):
        return []
    pos = fm.Vector3(x=float((lo2[-1, 0] + hi2[-1, 0]) / 2), y=float(hi2[-1, 1]), z=float(z))
    return [fm.TextPrimitive(pose=fm.Pose(position=pos, orientation=_IDENTITY), billboard=True, font_size=14.0,
                             scale_invariant=True, color=_color(rgb, 1.0), text=text)]


_LEVELS = {INFO: fm.LogLevel.Info, WARNING: fm.LogLevel.Warning, ERROR: fm.LogLevel.Error}


def _row_schema(title: str, names: tuple[str, ...], units: tuple[str, ...]) -> dict:
    props = {"k": {"type": "integer", "description": "step index"}, "t": {"type": "number", "description": "time (s)"}}
    props.update({n: {"type": "number", "description": u} for n, u in zip(names, units)})
    return {"title": title, "type": "object", "properties": props, "required": ["k", "t", *names]}


_TELEMETRY_SCHEMA = {
    "title": "safemm.Telemetry",
    "type": "object",
    "properties": {
        "k": {"type": "integer"},
        "t": {"type": "number", "description": "time (s)"},
        "mode": {"type": "string", "enum": list(MODES)},
        "mode_index": {"type": "integer", "description": ", ".join(f"{i}={m}" for i, m in enumerate(MODES))},
        "solve_time_s": {**codec.NUMBER, "description": "planning time (s)"},
        "step_time_s": {**codec.NUMBER, "description": "whole step wall time (s)"},
        "contained": {"type": "integer", "description": "1 if the next state is in its predicted box"},
        "unsafe_hit": {"type": "integer"},
        "feasible": {"type": "integer"},
        "gp_size": {"type": "integer"},
        "cost": codec.NUMBER,
        "solver_status": {"type": "string"},
        "band_violation": {"type": "integer", "description": "1 if the observation lay outside the GP band the planner used"},
        "band_excess": {"type": ["number", "string", "null"],
                        "description": "largest distance of the observation outside that band (0 inside; null: no observation)"},
        "return_certified": {"type": ["integer", "null"],
                             "description": "1 if the plan ends in a certified return set, 0 if not, null if not checked"},
    },
}


class McapLogger:
    """A :class:`~safemm.records.RunLogger` writing a Foxglove-readable MCAP file.

    Parameters
    ----------
    path : str, Path or binary file object
        Destination; a path must not exist (or be an empty file, such as one reserved by
        :func:`safemm.logging.default_mcap_path`) unless ``overwrite``; parent folders
        are created.
    frames : bool
        Write the camera frames (JPEG, quality 80).
    overwrite : bool
        Allow replacing an existing file.

    Raises
    ------
    FileExistsError
        If ``path`` exists, is not empty, and ``overwrite`` is false.
    """

    def __init__(self, path: str | Path | BinaryIO, frames: bool = True, overwrite: bool = False) -> None:
        if isinstance(path, (str, Path)):
            p = Path(path)
            if p.exists() and not overwrite:
                if not p.is_file() or p.stat().st_size > 0:
                    raise FileExistsError(f"MCAP file already exists: {p} (pass overwrite=True to replace it)")
                overwrite = True  # an empty file: a reserved name, nothing to lose
            p.parent.mkdir(parents=True, exist_ok=True)
            target: str | BinaryIO = str(p)
        elif hasattr(path, "write") and hasattr(path, "seek"):
            target = path
        else:
            raise TypeError(f"path must be a str, Path or seekable binary file, got {type(path).__name__}")
        self.path = path
        self.frames = bool(frames)
        self._ctx = foxglove.Context()
        self._writer = foxglove.open_mcap(target, allow_overwrite=overwrite, context=self._ctx)
        ctx = self._ctx
        self._ch_info = foxglove.Channel(TOPICS["info"], schema=codec.INFO_SCHEMA, context=ctx)
        self._ch_record = foxglove.Channel(TOPICS["record"], schema=codec.RECORD_SCHEMA, context=ctx)
        self._ch_gp = foxglove.Channel(TOPICS["gp"], schema=codec.GP_SCHEMA, context=ctx)
        self._ch_tele = foxglove.Channel(TOPICS["telemetry"], schema=_TELEMETRY_SCHEMA, context=ctx)
        self._ch_static = fch.SceneUpdateChannel(TOPICS["static"], context=ctx)
        self._ch_plan = fch.SceneUpdateChannel(TOPICS["plan"], context=ctx)
        self._ch_path = fch.SceneUpdateChannel(TOPICS["path"], context=ctx)
        self._ch_tf = fch.FrameTransformChannel(TOPICS["tf"], context=ctx)
        self._ch_log = fch.LogChannel(TOPICS["log"], context=ctx)
        self._ch_cam: fch.CompressedImageChannel | None = None
        self._ch_state: foxglove.Channel | None = None
        self._ch_input: foxglove.Channel | None = None
        self.info: RunInfo | None = None
        self._t0_ns = time.time_ns()
        self._last_flush = time.monotonic()
        self._path_end: np.ndarray | None = None
        self._mode: str | None = None
        self._t_last = 0.0
        self._gp_static: dict[str, np.ndarray | None] = {}
        self._ended = False

    # -- helpers ---------------------------------------------------------------------------
    def _ns(self, t: float) -> int:
        return self._t0_ns + int(round(float(t) * 1e9))

    def _stamp(self, t: float) -> fm.Timestamp:
        ns = self._ns(t)
        return fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)

    def _log(self, t: float, level: fm.LogLevel, text: str) -> None:
        self._ch_log.log(fm.Log(timestamp=self._stamp(t), level=level, message=text, name="safemm"), log_time=self._ns(t))

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_PERIOD_S:
            self._writer.flush()
            self._last_flush = now

    def _geometry(self) -> tuple[list[int], object, float]:
        info = self.info
        dims = list(info.plane)
        ext = plane_extent(info, info.plane)
        return dims, ext, 0.02 * float(np.min(ext.width))

    # -- RunLogger -------------------------------------------------------------------------
    def begin(self, info: RunInfo, gp: GPSnapshot | None) -> None:
        """Write metadata, attachments, the static scene, the start state and the first GP."""
        if not isinstance(info, RunInfo):
            raise TypeError(f"info must be a RunInfo, got {type(info).__name__}")
        self.info = info
        ctx, w = self._ctx, self._writer
        w.write_metadata("scenario", {"config": json.dumps(codec.jsonable(info.config)), "scenario": info.scenario})
        w.write_metadata("run", {"system": info.system, "plant": info.plant, "info": json.dumps(codec.info_to_json(info))})
        w.write_metadata("versions", package_versions())
        if info.mjcf_path:
            try:
                files = mjcf_files(info.mjcf_path)
            except FileNotFoundError as exc:
                warnings.warn(f"MJCF not attached: {exc}", stacklevel=2)
                files = []
            base = files[0].parent if files else None
            for f in files:
                try:
                    name = str(f.relative_to(base))
                except ValueError:
                    name = str(f)
                st = f.stat()
                w.attach(log_time=self._t0_ns, create_time=int(st.st_mtime_ns), name=name, media_type="application/xml", data=f.read_bytes())
        self._ch_state = foxglove.Channel(TOPICS["state"], schema=_row_schema("safemm.State", info.state_names, info.state_units), context=ctx)
        self._ch_input = foxglove.Channel(TOPICS["input"], schema=_row_schema("safemm.Input", info.input_names, info.input_units), context=ctx)
        if self.frames and info.plant == "mujoco":
            self._ch_cam = fch.CompressedImageChannel(TOPICS["camera"], context=ctx)
        self._ch_info.log(codec.info_to_json(info), log_time=self._ns(0.0))
        dims, ext, thick = self._geometry()
        ents = [
            fm.SceneEntity(timestamp=self._stamp(0.0), frame_id="world", id="safe",
                           cubes=_cubes(info.safe.lo, info.safe.hi, dims, ext, thick / 4, -thick, _color((150, 150, 150), 0.15))),
            fm.SceneEntity(timestamp=self._stamp(0.0), frame_id="world", id="goal",
                           cubes=_cubes(info.goal.lo, info.goal.hi, dims, ext, thick / 2, -thick / 2, _color((0, 190, 150), 0.35))),
        ]
        if info.unsafe:
            lo = np.array([b.lo for b in info.unsafe])
            hi = np.array([b.hi for b in info.unsafe])
            ents.append(fm.SceneEntity(timestamp=self._stamp(0.0), frame_id="world", id="unsafe",
                                       cubes=_cubes(lo, hi, dims, ext, thick, 0.0, _color((220, 40, 40), 0.6))))
        self._ch_static.log(fm.SceneUpdate(entities=ents), log_time=self._ns(0.0))
        x0 = np.asarray(info.x0, float)
        self._path_end = x0[dims][None]
        self._ch_state.log({"k": 0, "t": 0.0, **{n: float(v) for n, v in zip(info.state_names, x0)}}, log_time=self._ns(0.0))
        self._tf(0.0, x0)
        self._log(0.0, fm.LogLevel.Info, f"run {info.scenario} started ({info.system}, {info.plant} plant)")
        if gp is not None:
            self._log_gp(-1, 0.0, gp)
        self._writer.flush()
        self._last_flush = time.monotonic()

    def _log_gp(self, after_step: int, t: float, gp: GPSnapshot) -> None:
        """GP snapshot as JSON; the grid and the truth only when they changed (``null``
        with ``same_grid`` / ``same_truth`` true means "as in the previous message")."""
        d = {"after_step": after_step, **codec.gp_to_json(gp)}
        for key in ("grid", "truth"):
            cur = getattr(gp, key)
            prev = self._gp_static.get(key)
            same = cur is not None and prev is not None and prev.shape == np.shape(cur) and np.array_equal(prev, cur)
            d[f"same_{key}"] = bool(same)
            if same:
                d[key] = None
            else:
                self._gp_static[key] = None if cur is None else np.array(cur, dtype=float)
        self._ch_gp.log(d, log_time=self._ns(t))

    def _tf(self, t: float, x: np.ndarray) -> None:
        info = self.info
        a, b = info.plane
        angle = 0.0
        for name in ("psi", "theta"):
            if name in info.state_names:
                angle = float(x[info.state_names.index(name)])
                break
        rot = fm.Quaternion(x=0.0, y=0.0, z=float(np.sin(angle / 2)), w=float(np.cos(angle / 2)))
        self._ch_tf.log(
            fm.FrameTransform(timestamp=self._stamp(t), parent_frame_id="world", child_frame_id="plant",
                              translation=fm.Vector3(x=float(x[a]), y=float(x[b]), z=0.0), rotation=rot),
            log_time=self._ns(t),
        )

    def log_step(self, record: StepRecord, gp: GPSnapshot | None) -> None:
        """Write step ``k`` on every topic; flush if a second has passed since the last flush."""
        if self.info is None:
            raise RuntimeError("McapLogger.log_step called before begin()")
        if record.mode not in MODES:
            raise ValueError(f"record.mode must be one of {MODES}, got {record.mode!r}")
        info, t = self.info, float(record.t)
        ns, stamp = self._ns(t), self._stamp(t)
        self._ch_record.log(codec.record_to_json(record), log_time=ns)
        names_x = {n: float(v) for n, v in zip(info.state_names, np.asarray(record.x, float))}
        self._ch_state.log({"k": int(record.k), "t": t, **names_x}, log_time=ns)
        self._ch_input.log({"k": int(record.k), "t": t, **{n: float(v) for n, v in zip(info.input_names, np.asarray(record.u, float))}}, log_time=ns)
        self._ch_tele.log({
            "k": int(record.k), "t": t, "mode": record.mode, "mode_index": MODES.index(record.mode),
            "solve_time_s": codec.jsonable(float(record.solve_time_s)),
            "step_time_s": codec.jsonable(float(record.step_time_s)),
            "contained": int(bool(record.contained)), "unsafe_hit": int(bool(record.unsafe_hit)),
            "feasible": int(bool(record.feasible)), "gp_size": int(record.gp_size),
            "cost": codec.jsonable(float(record.cost)), "solver_status": str(record.solver_status),
            "band_violation": int(bool(record.band_violation)),
            "band_excess": None if record.band_excess is None or not np.size(record.band_excess)
            else codec.jsonable(float(np.max(np.asarray(record.band_excess, dtype=float)))),
            "return_certified": None if record.return_certified is None else int(bool(record.return_certified)),
        }, log_time=ns)
        dims, ext, thick = self._geometry()
        rgb = MODE_COLORS[record.mode]
        label = MODE_LABELS[record.mode]
        mode_kv = [fm.KeyValuePair(key="mode", value=record.mode)]
        # a step without a new plan may have no tube (only safety actions in force), a
        # shorter one (a shifted plan), no enclosures, or no prediction (NaN): an entity
        # with nothing to draw is deleted, so that the previous step's boxes do not linger
        ents, deletions = [], []
        tube = _cubes(record.tube_lo, record.tube_hi, dims, ext, thick, thick, _color(rgb, 0.5))
        if tube:
            ents.append(fm.SceneEntity(timestamp=stamp, frame_id="world", id="tube", cubes=tube, metadata=mode_kv,
                                       texts=_label(record.tube_lo, record.tube_hi, dims, ext, 2 * thick, label, rgb)))
        else:
            deletions.append(fm.SceneEntityDeletion(timestamp=stamp, id="tube"))
        enc = _cubes(record.enc_lo, record.enc_hi, dims, ext, thick / 2, thick / 2, _color(rgb, 0.15))
        if enc:
            ents.append(fm.SceneEntity(timestamp=stamp, frame_id="world", id="enclosures", cubes=enc, metadata=mode_kv))
        else:
            deletions.append(fm.SceneEntityDeletion(timestamp=stamp, id="enclosures"))
        pred = _cubes(record.predicted_lo, record.predicted_hi, dims, ext, thick * 1.5, thick * 1.5, _color((0, 0, 0), 0.7))
        if pred:
            # with no tube drawn, the predicted box is what shows the mode (fallback)
            texts = [] if tube else _label(record.predicted_lo, record.predicted_hi, dims, ext, 2 * thick, label, rgb)
            ents.append(fm.SceneEntity(timestamp=stamp, frame_id="world", id="predicted", cubes=pred, metadata=mode_kv,
                                       texts=texts))
        else:
            deletions.append(fm.SceneEntityDeletion(timestamp=stamp, id="predicted"))
        self._ch_plan.log(fm.SceneUpdate(deletions=deletions or None, entities=ents), log_time=ns)
        # one entity per step (id path/<k>, from the previous step's end): Foxglove keeps
        # them all, so the message size does not grow with the run
        seg = np.asarray(record.plant_path, float)[:, dims]
        pts = np.vstack([self._path_end, seg]) if self._path_end is not None else seg
        self._path_end = seg[-1:]
        line = fm.LinePrimitive(
            type=fm.LinePrimitiveLineType.LineStrip, thickness=2.0, scale_invariant=True,
            points=[fm.Point3(x=float(p[0]), y=float(p[1]), z=2 * thick) for p in pts], color=_color((30, 30, 30), 1.0),
        )
        entity = fm.SceneEntity(timestamp=stamp, frame_id="world", id=f"path/{record.k}", lines=[line])
        self._ch_path.log(fm.SceneUpdate(entities=[entity]), log_time=ns)
        self._tf(t, np.asarray(record.x, float))
        for line in step_log_lines(record, self._mode):
            self._log(t, _LEVELS[line.level], line.text)
        self._mode = record.mode
        if self.frames and record.frame is not None:
            if self._ch_cam is None:
                self._ch_cam = fch.CompressedImageChannel(TOPICS["camera"], context=self._ctx)
            self._ch_cam.log(fm.CompressedImage(timestamp=stamp, frame_id="camera", data=_jpeg(record.frame), format="jpeg"), log_time=ns)
        t1 = t + info.h
        x1 = np.asarray(record.x_next, float)
        self._ch_state.log({"k": int(record.k) + 1, "t": t1, **{n: float(v) for n, v in zip(info.state_names, x1)}}, log_time=self._ns(t1))
        self._tf(t1, x1)
        if gp is not None:
            self._log_gp(int(record.k), t1, gp)
        self._t_last = t1
        self._maybe_flush()

    def end(self, summary: dict) -> None:
        """Write ``summary`` as the ``summary`` metadata record and finalise the file.

        Idempotent: later calls do nothing.
        """
        if self._ended:
            return
        self._ended = True
        try:
            if self.info is not None:
                prefix = "" if summary_safe(summary) else "UNSAFE: "
                self._log(self._t_last, _LEVELS[summary_level(summary)],
                          f"{prefix}run ended: {json.dumps(codec.jsonable(summary))}")
            self._writer.write_metadata("summary", {str(k): json.dumps(codec.jsonable(v)) for k, v in summary.items()} or {"empty": "true"})
        finally:
            self._writer.close()


def _jpeg(frame: np.ndarray, quality: int = 80) -> bytes:
    from PIL import Image

    arr = np.asarray(frame)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"camera frame must be (H, W, 3) uint8, got shape {arr.shape} dtype {arr.dtype}")
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
