"""Log a closed-loop run to an MCAP file with Foxglove-native messages (:class:`McapLogger`),
and optionally stream the same messages to a live Foxglove WebSocket server.

Topics (``log_time`` = wall-clock start of the run + simulated time):

======================  =========================  ========================================
topic                   schema                     content
======================  =========================  ========================================
/run/info               safemm.RunInfo (JSON)      the run's static description, once
/run/record             safemm.StepRecord (JSON)   every step, enough to rebuild it (replay)
/run/gp                 safemm.GPSnapshot (JSON)   GP after begin (``after_step = -1``) and
                                                   steps (base64 arrays; for the replay)
/gp/plot                safemm.GPPlot (JSON)       the same GP as plain float arrays that a
                                                   Plot panel draws (:func:`gp_plot_message`)
/gp/grid                foxglove.Grid              2-D GP on the plane: fields ``mean``, ``sd``
/gp/truth_grid          foxglove.Grid              2-D truth on the plane (field ``truth``)
/state                  safemm.State (JSON)        ``k``, ``t`` and one field per state
/input                  safemm.Input (JSON)        ``k``, ``t`` and one field per input
/telemetry              safemm.Telemetry (JSON)    mode, planning time, containment, GP
                                                   size, band violation, return certificate
/scene/static           foxglove.SceneUpdate       safe, goal and unsafe boxes, labelled
/scene/plan             foxglove.SceneUpdate       plan tube (labelled by mode), enclosures,
                                                   predicted box; deleted when absent
/scene/path             foxglove.SceneUpdate       the plant's trajectory, one line a step
/scene/vehicle          foxglove.SceneUpdate       heading (car) or thrust (quadrotor)
                                                   arrow, frame ``plant``
/scene/mujoco           foxglove.SceneUpdate       the MJCF's geoms (groups 0-2), one entity
                                                   per body (:mod:`.foxglove_scene`)
/scene/mujoco/hidden    foxglove.SceneUpdate       its other geoms (collision shapes)
/tf                     foxglove.FrameTransform    ``plane`` -> ``plant`` (state on the plane)
/tf/static              foxglove.FrameTransforms   ``world`` -> ``plane``, once
/tf/mujoco              foxglove.FrameTransforms   ``world`` -> ``mj/<body>`` per state
/log                    foxglove.Log               events and mode changes (band violations
                                                   WARNING, unsafe entries ERROR)
/camera                 foxglove.CompressedImage   MuJoCo frames (JPEG)
======================  =========================  ========================================

Frames: ``world`` is MuJoCo's world. ``plane`` carries the main plane ``RunInfo.plane`` as
its ``(x, y)``: its axes are the world directions of the MJCF's slide joints named like the
plane's states (car ``X``, ``Y``: the road; quadrotor ``y``, ``z``: the vertical plane the
vehicle flies in), so the certified boxes lie in the MuJoCo world; without an MJCF the
built-in systems get the same axes and others the identity. Boxes are cubes 2 % of the
plane's extent thick, infinite corners drawn at the border of the plane's extent.
Metadata records: ``scenario`` (RunInfo.config as JSON), ``run``, ``versions`` (safemm,
numpy, mujoco, rerun-sdk, mcap, foxglove-sdk) and, written by :meth:`McapLogger.end`,
``summary``. The MJCF scene and every file it includes are attachments. The writer
flushes at least once a second, so a killed run loses at most the last second.

With ``live_port`` the messages also go to a Foxglove WebSocket server
(``foxglove.start_server``, :attr:`McapLogger.live_url`); the messages logged once (static
scene, frames, MuJoCo geoms) are sent again to a client that subscribes later, and
:meth:`McapLogger.end` stops the server.
"""

from __future__ import annotations

import io
import json
import threading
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
from safemm.logging.colors import MODE_COLORS, PALETTE
from safemm.logging.events import (
    ERROR,
    INFO,
    MODE_LABELS,
    WARNING,
    step_log_lines,
    summary_level,
    summary_safe,
)
from safemm.logging.foxglove_scene import MujocoScene
from safemm.logging.rerun_log import drawable_corners, plane_extent
from safemm.records import MODES, GPSnapshot, RunInfo, StepRecord

__all__ = ["McapLogger", "package_versions", "mjcf_files", "TOPICS", "gp_plot_message", "plane_axes",
           "PLANE_AXES", "HEADING_STATES"]

TOPICS = {
    "info": "/run/info",
    "record": "/run/record",
    "gp": "/run/gp",
    "gp_plot": "/gp/plot",
    "gp_grid": "/gp/grid",
    "gp_truth_grid": "/gp/truth_grid",
    "state": "/state",
    "input": "/input",
    "telemetry": "/telemetry",
    "static": "/scene/static",
    "plan": "/scene/plan",
    "path": "/scene/path",
    "vehicle": "/scene/vehicle",
    "mujoco": "/scene/mujoco",
    "mujoco_hidden": "/scene/mujoco/hidden",
    "tf": "/tf",
    "tf_static": "/tf/static",
    "tf_mujoco": "/tf/mujoco",
    "log": "/log",
    "camera": "/camera",
}
"""Topic of each channel."""

FLUSH_PERIOD_S = 1.0
"""Longest wall time between two flushes (s)."""

PLANE_AXES = {
    "car": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "quadrotor": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
}
"""World directions of the main plane's two axes for the built-in systems, used when
there is no MJCF to read them from (car: the road ``(X, Y)``; quadrotor: ``(y, z)``)."""

HEADING_STATES = {"psi": (1.0, 0.0), "theta": (0.0, 1.0)}
"""State that turns the vehicle in the plane, and the direction (in the vehicle's frame)
of the arrow that shows it: the car's heading ``psi`` along its x axis, the quadrotor's
roll ``theta`` by its thrust axis (body z, the plane's y)."""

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


def _labels_each(lo: np.ndarray, hi: np.ndarray, dims: list[int], ext, z: float, text: str,
                 rgb: tuple[int, int, int]) -> list[fm.TextPrimitive]:
    """A text label at the centre of every drawable box ``[lo, hi]``."""
    lo2, hi2 = drawable_corners(lo, hi, dims, ext)
    c = (lo2 + hi2) / 2
    return [fm.TextPrimitive(pose=fm.Pose(position=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(z)), orientation=_IDENTITY),
                             billboard=True, font_size=14.0, scale_invariant=True, color=_color(rgb, 1.0), text=text)
            for p in c]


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
        "h": {"type": "number", "description": "control step (s): the planning time's budget"},
        "half_h": {"type": "number", "description": "h / 2 (s), a reference line for the planning time"},
    },
}


def _rot_quat(axes: np.ndarray) -> fm.Quaternion:
    """Quaternion of the rotation whose matrix has columns ``axes`` (orthonormal, det 1)."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(axes, dtype=float).reshape(-1))
    return fm.Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0]))


def plane_axes(info: RunInfo, scene: MujocoScene | None = None) -> np.ndarray:
    """World directions of the ``plane`` frame's axes, as the columns of a rotation matrix
    ``(3, 3)``: the plane's two states along the MJCF slide joints named after them, else
    :data:`PLANE_AXES` of the system, else the identity; the third axis completes a
    right-handed frame.

    Raises
    ------
    ValueError
        If the two directions found are not orthogonal unit vectors (they are named).
    """
    names = [info.state_names[i] for i in info.plane]
    axes = None
    if scene is not None:
        found = [scene.joint_axis(n) for n in names]
        if all(a is not None for a in found):
            axes = found
    if axes is None and info.system in PLANE_AXES:
        axes = [np.array(a, float) for a in PLANE_AXES[info.system]]
    if axes is None:
        return np.eye(3)
    a, b = (np.asarray(v, float) for v in axes)
    if not (np.isclose(np.linalg.norm(a), 1) and np.isclose(np.linalg.norm(b), 1) and abs(a @ b) < 1e-9):
        raise ValueError(f"the plane's states {names} move along {a.tolist()} and {b.tolist()}, "
                         "which are not orthogonal unit vectors")
    return np.stack([a, b, np.cross(a, b)], axis=1)


def _floats(a) -> list:
    """Plain JSON numbers with 6 significant digits; NaN and infinities become null."""
    a = np.asarray(a, dtype=float).reshape(-1)
    out: list = [float(v) for v in np.char.mod("%.6g", np.where(np.isfinite(a), a, 0.0))]
    if not np.all(np.isfinite(a)):
        for i in np.flatnonzero(~np.isfinite(a)):
            out[i] = None
    return out


def _band(gp: GPSnapshot, idx, j: int) -> dict:
    mean, sd = np.asarray(gp.mean, float)[idx, j], np.asarray(gp.sd, float)[idx, j]
    d = {"mean": _floats(mean), "lo": _floats(mean - gp.beta * sd), "hi": _floats(mean + gp.beta * sd),
         "sd": _floats(sd)}
    if gp.truth is not None:
        d["truth"] = _floats(np.asarray(gp.truth, float)[idx, j])
    return d


def gp_plot_message(info: RunInfo, gp: GPSnapshot, after_step: int, t: float, at=None) -> dict:
    """The GP as plain float arrays for Foxglove's Plot panel (topic ``/gp/plot``).

    With ``z`` the GP input names (``info.state_names[i]`` for ``i`` in ``gp_inputs``)
    and ``g`` each of ``info.disturbance_names``:

    - 1-D input: ``grid`` (node coordinates), ``g.mean``, ``g.lo``, ``g.hi`` (the band
      ``mean -+ beta sd``), ``g.sd``, ``g.truth``; ``obs.z`` and ``obs.g`` (the kept
      observations); ``bounds.z`` (centres of the GP-input boxes the plan used),
      ``bounds.g_lo`` and ``bounds.g_hi`` (their certified bounds). Plot
      ``/gp/plot.g1.mean[:]`` against ``/gp/plot.grid[:]``.
    - 2-D input: the same along the two grid lines through the node nearest ``at`` (a GP
      input point, e.g. the vehicle's): ``along_<z0>`` holds ``grid`` (the ``z0``
      coordinates) and ``g`` for the line at fixed ``z1 = along_<z0>.at``; ``along_<z1>``
      likewise. The whole field is on ``/gp/grid``.

    Every message also has ``after_step``, ``t``, ``beta``, ``inputs`` and ``outputs``.
    """
    names_in = [info.state_names[i] for i in info.gp_inputs]
    outs = list(info.disturbance_names)
    grid = np.asarray(gp.grid, float)
    msg: dict = {"after_step": int(after_step), "t": float(t), "beta": float(gp.beta), "inputs": names_in,
                 "outputs": outs}
    if grid.shape[1] == 1:
        msg["grid"] = _floats(grid[:, 0])
        for j, g in enumerate(outs):
            msg[g] = _band(gp, slice(None), j)
        z_obs, w_obs = np.asarray(gp.z_obs, float), np.asarray(gp.w_obs, float)
        msg["obs"] = {"z": _floats(z_obs[:, 0]) if z_obs.size else [],
                      **{g: _floats(w_obs[:, j]) if w_obs.size else [] for j, g in enumerate(outs)}}
        bounds: dict = {"z": []}
        if gp.bound_boxes_lo is not None and gp.bound_w_lo is not None and np.size(gp.bound_boxes_lo):
            blo, bhi = np.asarray(gp.bound_boxes_lo, float), np.asarray(gp.bound_boxes_hi, float)
            bounds["z"] = _floats((blo[:, 0] + bhi[:, 0]) / 2)
            for j, g in enumerate(outs):
                bounds[f"{g}_lo"] = _floats(np.asarray(gp.bound_w_lo, float)[:, j])
                bounds[f"{g}_hi"] = _floats(np.asarray(gp.bound_w_hi, float)[:, j])
        else:
            for g in outs:
                bounds[f"{g}_lo"], bounds[f"{g}_hi"] = [], []
        msg["bounds"] = bounds
    elif grid.shape[1] == 2 and len(gp.grid_shape) == 2:
        gx, gy = (int(s) for s in gp.grid_shape)
        xs, ys = grid.reshape(gx, gy, 2)[:, 0, 0], grid.reshape(gx, gy, 2)[0, :, 1]
        p = np.array([xs.mean(), ys.mean()]) if at is None else np.asarray(at, float).reshape(-1)[:2]
        ix, iy = int(np.argmin(np.abs(xs - p[0]))), int(np.argmin(np.abs(ys - p[1])))
        flat = np.arange(gx * gy).reshape(gx, gy)
        for name, coords, idx, fixed in ((names_in[0], xs, flat[:, iy], ys[iy]), (names_in[1], ys, flat[ix, :], xs[ix])):
            msg[f"along_{name}"] = {"grid": _floats(coords), "at": float(fixed),
                                    **{g: _band(gp, idx, j) for j, g in enumerate(outs)}}
    else:
        raise ValueError(f"a GP snapshot must have a grid of 1 or 2 inputs, got grid shape {grid.shape} "
                         f"and grid_shape {gp.grid_shape}")
    return msg


def _gp_plot_schema(info: RunInfo) -> dict:
    arr = {"type": "array", "items": {"type": ["number", "null"]}}
    band = {"type": "object", "properties": {k: arr for k in ("mean", "lo", "hi", "sd", "truth")}}
    props: dict = {"after_step": {"type": "integer"}, "t": {"type": "number", "description": "time (s)"},
                   "beta": {"type": "number"}, "inputs": {"type": "array", "items": {"type": "string"}},
                   "outputs": {"type": "array", "items": {"type": "string"}}}
    outs = list(info.disturbance_names)
    names_in = [info.state_names[i] for i in info.gp_inputs]
    if len(names_in) == 1:
        props["grid"] = {**arr, "description": f"{names_in[0]} at the grid nodes"}
        props.update({g: band for g in outs})
        props["obs"] = {"type": "object", "properties": {k: arr for k in ("z", *outs)}}
        props["bounds"] = {"type": "object", "properties": {k: arr for k in ("z", *(f"{g}_{s}" for g in outs for s in ("lo", "hi")))}}
    else:
        line = {"type": "object", "properties": {"grid": arr, "at": {"type": "number"}, **{g: band for g in outs}}}
        props.update({f"along_{n}": line for n in names_in})
    return {"title": "safemm.GPPlot", "type": "object", "properties": props}


class _Tee:
    """A channel in the file's context and, when a live server runs, the same topic in
    the server's context; messages logged with ``latch`` are kept to be sent again to a
    client that subscribes later."""

    def __init__(self, make, topic: str, live_ctx, latched: dict) -> None:
        self.topic = topic
        self.file = make(topic, None)
        self.live = None if live_ctx is None else make(topic, live_ctx)
        self._latched = latched

    def log(self, msg, log_time: int, latch: bool = False) -> None:
        self.file.log(msg, log_time=log_time)
        if self.live is not None:
            self.live.log(msg, log_time=log_time)
            if latch:
                self._latched.setdefault(self.topic, (self, []))[1].append((msg, log_time))

    def resend(self) -> None:
        """Send the latched messages again, to the live server only."""
        for msg, log_time in self._latched.get(self.topic, (self, []))[1]:
            self.live.log(msg, log_time=log_time)


class _Resender(foxglove.ServerListener):
    """Re-sends a topic's latched messages when a client subscribes to it."""

    def __init__(self, latched: dict, lock: threading.Lock) -> None:
        self._latched, self._lock = latched, lock

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            entry = self._latched.get(channel.topic)
            if entry is not None:
                entry[0].resend()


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
    live_port : int, optional
        Also serve the messages live on a Foxglove WebSocket server at this port (0: any
        free port); :attr:`live_url` is its address, :meth:`end` stops it.
    live_host : str
        Interface of the live server.

    Raises
    ------
    FileExistsError
        If ``path`` exists, is not empty, and ``overwrite`` is false.
    ValueError
        If the live server cannot start (the message names the host and port).
    """

    def __init__(self, path: str | Path | BinaryIO, frames: bool = True, overwrite: bool = False,
                 live_port: int | None = None, live_host: str = "127.0.0.1") -> None:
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
        if live_port is not None and (isinstance(live_port, bool) or not isinstance(live_port, int)
                                      or not 0 <= live_port <= 65535):
            raise ValueError(f"live_port must be an integer port in 0..65535, got {live_port!r}")
        self.path = path
        self.frames = bool(frames)
        self._ctx = foxglove.Context()
        self._live_ctx = foxglove.Context() if live_port is not None else None
        self._latched: dict = {}
        self._lock = threading.Lock()
        self.server: foxglove.WebSocketServer | None = None
        """The live server, while it runs."""
        self.live_url: str | None = None
        """``ws://host:port`` of the live server (None without one)."""
        if self._live_ctx is not None:
            try:
                self.server = foxglove.start_server(name="safemm", host=live_host, port=live_port,
                                                    context=self._live_ctx,
                                                    server_listener=_Resender(self._latched, self._lock))
            except Exception as exc:
                raise ValueError(f"cannot start the Foxglove server on {live_host}:{live_port}: {exc}") from None
            self.live_url = f"ws://{live_host}:{self.server.port}"
        self._writer = foxglove.open_mcap(target, allow_overwrite=overwrite, context=self._ctx)

        def json_channel(schema):
            return lambda topic, ctx: foxglove.Channel(topic, schema=schema, context=ctx or self._ctx)

        def typed(cls):
            return lambda topic, ctx: cls(topic, context=ctx or self._ctx)

        self._json_channel, self._typed = json_channel, typed
        self._ch_info = self._tee(json_channel(codec.INFO_SCHEMA), TOPICS["info"])
        self._ch_record = self._tee(json_channel(codec.RECORD_SCHEMA), TOPICS["record"])
        self._ch_gp = self._tee(json_channel(codec.GP_SCHEMA), TOPICS["gp"])
        self._ch_tele = self._tee(json_channel(_TELEMETRY_SCHEMA), TOPICS["telemetry"])
        self._ch_static = self._tee(typed(fch.SceneUpdateChannel), TOPICS["static"])
        self._ch_plan = self._tee(typed(fch.SceneUpdateChannel), TOPICS["plan"])
        self._ch_path = self._tee(typed(fch.SceneUpdateChannel), TOPICS["path"])
        self._ch_vehicle = self._tee(typed(fch.SceneUpdateChannel), TOPICS["vehicle"])
        self._ch_tf = self._tee(typed(fch.FrameTransformChannel), TOPICS["tf"])
        self._ch_tf_static = self._tee(typed(fch.FrameTransformsChannel), TOPICS["tf_static"])
        self._ch_log = self._tee(typed(fch.LogChannel), TOPICS["log"])
        self._ch_cam: _Tee | None = None
        self._ch_state: _Tee | None = None
        self._ch_input: _Tee | None = None
        self._ch_gp_plot: _Tee | None = None
        self._ch_grid: _Tee | None = None
        self._ch_mujoco: tuple[_Tee, _Tee, _Tee] | None = None
        self.scene: MujocoScene | None = None
        """The MuJoCo scene drawn (None without an MJCF)."""
        self.info: RunInfo | None = None
        self._t0_ns = time.time_ns()
        self._last_flush = time.monotonic()
        self._path_end: np.ndarray | None = None
        self._mode: str | None = None
        self._t_last = 0.0
        self._gp_static: dict[str, np.ndarray | None] = {}
        self._truth_grid_sent = False
        self._ended = False

    def _tee(self, make, topic: str) -> _Tee:
        with self._lock:
            return _Tee(make, topic, self._live_ctx, self._latched)

    # -- helpers ---------------------------------------------------------------------------
    def _ns(self, t: float) -> int:
        return self._t0_ns + int(round(float(t) * 1e9))

    def _stamp(self, t: float) -> fm.Timestamp:
        ns = self._ns(t)
        return fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)

    def _latch(self, ch: _Tee, msg, log_time: int) -> None:
        with self._lock:
            ch.log(msg, log_time, latch=True)

    def _log(self, t: float, level: fm.LogLevel, text: str) -> None:
        self._ch_log.log(fm.Log(timestamp=self._stamp(t), level=level, message=text, name="safemm"), self._ns(t))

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
        """Write metadata, attachments, the static scene (sets, MuJoCo geoms, frames), the
        start state and the first GP."""
        if not isinstance(info, RunInfo):
            raise TypeError(f"info must be a RunInfo, got {type(info).__name__}")
        self.info = info
        w = self._writer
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
            if files:
                try:
                    self.scene = MujocoScene(info.mjcf_path, info.state_names)
                except ValueError as exc:
                    warnings.warn(f"MuJoCo scene not drawn: {exc}", stacklevel=2)
        self._ch_state = self._tee(self._json_channel(_row_schema("safemm.State", info.state_names, info.state_units)), TOPICS["state"])
        self._ch_input = self._tee(self._json_channel(_row_schema("safemm.Input", info.input_names, info.input_units)), TOPICS["input"])
        self._ch_gp_plot = self._tee(self._json_channel(_gp_plot_schema(info)), TOPICS["gp_plot"])
        if self.frames and info.plant == "mujoco":
            self._ch_cam = self._tee(self._typed(fch.CompressedImageChannel), TOPICS["camera"])
        t0 = self._ns(0.0)
        stamp0 = self._stamp(0.0)
        self._latch(self._ch_info, codec.info_to_json(info), t0)
        axes = plane_axes(info, self.scene)
        self._latch(self._ch_tf_static, fm.FrameTransforms(transforms=[fm.FrameTransform(
            timestamp=stamp0, parent_frame_id="world", child_frame_id="plane",
            translation=fm.Vector3(x=0.0, y=0.0, z=0.0), rotation=_rot_quat(axes))]), t0)
        dims, ext, thick = self._geometry()
        ents = [
            fm.SceneEntity(timestamp=stamp0, frame_id="plane", id="safe",
                           cubes=_cubes(info.safe.lo, info.safe.hi, dims, ext, thick / 4, -thick, _color(PALETTE["safe"], 0.15)),
                           texts=_label(info.safe.lo, info.safe.hi, dims, ext, thick, "safe", PALETTE["safe"])),
            fm.SceneEntity(timestamp=stamp0, frame_id="plane", id="goal",
                           cubes=_cubes(info.goal.lo, info.goal.hi, dims, ext, thick / 2, -thick / 2, _color(PALETTE["goal"], 0.35)),
                           texts=_label(info.goal.lo, info.goal.hi, dims, ext, thick, "goal", PALETTE["goal"])),
        ]
        if info.unsafe:
            lo = np.array([b.lo for b in info.unsafe])
            hi = np.array([b.hi for b in info.unsafe])
            ents.append(fm.SceneEntity(timestamp=stamp0, frame_id="plane", id="unsafe",
                                       cubes=_cubes(lo, hi, dims, ext, thick, 0.0, _color(PALETTE["unsafe"], 0.6)),
                                       texts=_labels_each(lo, hi, dims, ext, 2 * thick, "unsafe", PALETTE["unsafe"])))
        self._latch(self._ch_static, fm.SceneUpdate(entities=ents), t0)
        self._latch(self._ch_vehicle, fm.SceneUpdate(entities=[self._vehicle(stamp0, ext, thick)]), t0)
        if self.scene is not None:
            make = self._typed(fch.SceneUpdateChannel)
            self._ch_mujoco = (self._tee(make, TOPICS["mujoco"]), self._tee(make, TOPICS["mujoco_hidden"]),
                               self._tee(self._typed(fch.FrameTransformsChannel), TOPICS["tf_mujoco"]))
            self._latch(self._ch_mujoco[0], self.scene.scene_update(stamp0, hidden=False), t0)
            self._latch(self._ch_mujoco[1], self.scene.scene_update(stamp0, hidden=True), t0)
        x0 = np.asarray(info.x0, float)
        self._path_end = x0[dims][None]
        self._ch_state.log({"k": 0, "t": 0.0, **{n: float(v) for n, v in zip(info.state_names, x0)}}, t0)
        self._tf(0.0, x0)
        self._log(0.0, fm.LogLevel.Info, f"run {info.scenario} started ({info.system}, {info.plant} plant)")
        if gp is not None:
            self._log_gp(-1, 0.0, gp, x0)
        self._writer.flush()
        self._last_flush = time.monotonic()

    def _vehicle(self, stamp: fm.Timestamp, ext, thick: float) -> fm.SceneEntity:
        """The vehicle in its own frame ``plant``: a sphere and, if a state turns it
        (:data:`HEADING_STATES`), an arrow along its heading or thrust."""
        info = self.info
        length = 0.3 * float(np.min(ext.width))
        color = _color(PALETTE["vehicle"], 1.0)
        z = 3 * thick
        ents = {"spheres": [fm.SpherePrimitive(pose=fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=z), orientation=_IDENTITY),
                                               size=fm.Vector3(x=length / 8, y=length / 8, z=length / 8), color=color)]}
        name = next((n for n in HEADING_STATES if n in info.state_names), None)
        if name is not None:
            dx, dy = HEADING_STATES[name]
            ang = float(np.arctan2(dy, dx))
            pose = fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=z),
                           orientation=fm.Quaternion(x=0.0, y=0.0, z=float(np.sin(ang / 2)), w=float(np.cos(ang / 2))))
            ents["arrows"] = [fm.ArrowPrimitive(pose=pose, shaft_length=0.75 * length, shaft_diameter=length / 15,
                                                head_length=0.25 * length, head_diameter=length / 6, color=color)]
        label = "heading" if name == "psi" else "thrust" if name == "theta" else "state"
        return fm.SceneEntity(timestamp=stamp, frame_id="plant", id="vehicle", frame_locked=True,
                              metadata=[fm.KeyValuePair(key="shows", value=label)], **ents)

    def _log_gp(self, after_step: int, t: float, gp: GPSnapshot, x: np.ndarray) -> None:
        """GP snapshot as JSON; the grid and the truth only when they changed (``null``
        with ``same_grid`` / ``same_truth`` true means "as in the previous message"); the
        same as plain arrays on ``/gp/plot`` and, for a 2-D GP on the plane, as grids."""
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
        ns = self._ns(t)
        self._ch_gp.log(d, ns)
        info = self.info
        at = np.asarray(x, float)[list(info.gp_inputs)]
        self._ch_gp_plot.log(gp_plot_message(info, gp, after_step, t, at), ns)
        if len(gp.grid_shape) == 2 and tuple(info.gp_inputs) == tuple(info.plane):
            if self._ch_grid is None:
                make = self._typed(fch.GridChannel)
                self._ch_grid = (self._tee(make, TOPICS["gp_grid"]), self._tee(make, TOPICS["gp_truth_grid"]))
            stamp = self._stamp(t)
            self._ch_grid[0].log(_grid(gp, {"mean": gp.mean[:, 0], "sd": gp.sd[:, 0]}, stamp), ns)
            if gp.truth is not None and not d["same_truth"]:
                self._latch(self._ch_grid[1], _grid(gp, {"truth": np.asarray(gp.truth, float)[:, 0]}, stamp), ns)

    def _tf(self, t: float, x: np.ndarray, bodies: bool = True) -> None:
        """``plane`` -> ``plant`` at state ``x``, and (``bodies``) the MuJoCo bodies."""
        info = self.info
        a, b = info.plane
        angle = 0.0
        for name in HEADING_STATES:
            if name in info.state_names:
                angle = float(x[info.state_names.index(name)])
                break
        rot = fm.Quaternion(x=0.0, y=0.0, z=float(np.sin(angle / 2)), w=float(np.cos(angle / 2)))
        stamp, ns = self._stamp(t), self._ns(t)
        self._ch_tf.log(
            fm.FrameTransform(timestamp=stamp, parent_frame_id="plane", child_frame_id="plant",
                              translation=fm.Vector3(x=float(x[a]), y=float(x[b]), z=0.0), rotation=rot),
            ns,
        )
        if bodies and self._ch_mujoco is not None:
            self._ch_mujoco[2].log(self.scene.transforms(x, stamp), ns)

    def log_step(self, record: StepRecord, gp: GPSnapshot | None) -> None:
        """Write step ``k`` on every topic; flush if a second has passed since the last flush."""
        if self.info is None:
            raise RuntimeError("McapLogger.log_step called before begin()")
        if record.mode not in MODES:
            raise ValueError(f"record.mode must be one of {MODES}, got {record.mode!r}")
        info, t = self.info, float(record.t)
        ns, stamp = self._ns(t), self._stamp(t)
        self._ch_record.log(codec.record_to_json(record), ns)
        names_x = {n: float(v) for n, v in zip(info.state_names, np.asarray(record.x, float))}
        self._ch_state.log({"k": int(record.k), "t": t, **names_x}, ns)
        self._ch_input.log({"k": int(record.k), "t": t, **{n: float(v) for n, v in zip(info.input_names, np.asarray(record.u, float))}}, ns)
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
            "h": float(info.h), "half_h": float(info.h) / 2,
        }, ns)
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
            ents.append(fm.SceneEntity(timestamp=stamp, frame_id="plane", id="tube", cubes=tube, metadata=mode_kv,
                                       texts=_label(record.tube_lo, record.tube_hi, dims, ext, 2 * thick, label, rgb)))
        else:
            deletions.append(fm.SceneEntityDeletion(timestamp=stamp, id="tube"))
        enc = _cubes(record.enc_lo, record.enc_hi, dims, ext, thick / 2, thick / 2, _color(rgb, 0.15))
        if enc:
            ents.append(fm.SceneEntity(timestamp=stamp, frame_id="plane", id="enclosures", cubes=enc, metadata=mode_kv))
        else:
            deletions.append(fm.SceneEntityDeletion(timestamp=stamp, id="enclosures"))
        pred = _cubes(record.predicted_lo, record.predicted_hi, dims, ext, thick * 1.5, thick * 1.5,
                      _color(PALETTE["reached"], 0.7))
        if pred:
            # with no tube drawn, the predicted box is what shows the mode (fallback)
            texts = [] if tube else _label(record.predicted_lo, record.predicted_hi, dims, ext, 2 * thick, label, rgb)
            ents.append(fm.SceneEntity(timestamp=stamp, frame_id="plane", id="predicted", cubes=pred, metadata=mode_kv,
                                       texts=texts))
        else:
            deletions.append(fm.SceneEntityDeletion(timestamp=stamp, id="predicted"))
        self._ch_plan.log(fm.SceneUpdate(deletions=deletions or None, entities=ents), ns)
        # one entity per step (id path/<k>, from the previous step's end): Foxglove keeps
        # them all, so the message size does not grow with the run
        seg = np.asarray(record.plant_path, float)[:, dims]
        pts = np.vstack([self._path_end, seg]) if self._path_end is not None else seg
        self._path_end = seg[-1:]
        line = fm.LinePrimitive(
            type=fm.LinePrimitiveLineType.LineStrip, thickness=2.0, scale_invariant=True,
            points=[fm.Point3(x=float(p[0]), y=float(p[1]), z=2 * thick) for p in pts], color=_color(PALETTE["vehicle"], 1.0),
        )
        entity = fm.SceneEntity(timestamp=stamp, frame_id="plane", id=f"path/{record.k}", lines=[line])
        self._ch_path.log(fm.SceneUpdate(entities=[entity]), ns)
        self._tf(t, np.asarray(record.x, float), bodies=False)  # posed at the previous step's end
        for line in step_log_lines(record, self._mode):
            self._log(t, _LEVELS[line.level], line.text)
        self._mode = record.mode
        if self.frames and record.frame is not None:
            if self._ch_cam is None:
                self._ch_cam = self._tee(self._typed(fch.CompressedImageChannel), TOPICS["camera"])
            self._ch_cam.log(fm.CompressedImage(timestamp=stamp, frame_id="camera", data=_jpeg(record.frame), format="jpeg"), ns)
        t1 = t + info.h
        x1 = np.asarray(record.x_next, float)
        self._ch_state.log({"k": int(record.k) + 1, "t": t1, **{n: float(v) for n, v in zip(info.state_names, x1)}}, self._ns(t1))
        self._tf(t1, x1)
        if gp is not None:
            self._log_gp(int(record.k), t1, gp, x1)
        self._t_last = t1
        self._maybe_flush()

    def end(self, summary: dict) -> None:
        """Write ``summary`` as the ``summary`` metadata record, finalise the file and stop
        the live server.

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
            try:
                self._writer.close()
            finally:
                self.stop_server()

    def stop_server(self) -> None:
        """Stop the live server, if one runs (idempotent)."""
        server, self.server = self.server, None
        if server is not None:
            server.stop()


def _grid(gp: GPSnapshot, fields: dict[str, np.ndarray], stamp: fm.Timestamp) -> fm.Grid:
    """A 2-D GP field on the ``plane`` frame as a ``foxglove.Grid`` of float32 fields: cell
    ``(row iy, column ix)`` centred on grid node ``(x_ix, y_iy)``."""
    gx, gy = (int(s) for s in gp.grid_shape)
    g = np.asarray(gp.grid, float).reshape(gx, gy, 2)
    xs, ys = g[:, 0, 0], g[0, :, 1]
    dx = float(xs[1] - xs[0]) if gx > 1 else 1.0
    dy = float(ys[1] - ys[0]) if gy > 1 else 1.0
    cols = np.stack([np.asarray(v, float).reshape(gx, gy).T for v in fields.values()], axis=-1).astype("<f4")
    pf = [fm.PackedElementField(name=n, offset=4 * i, type=fm.PackedElementFieldNumericType.Float32)
          for i, n in enumerate(fields)]
    return fm.Grid(timestamp=stamp, frame_id="plane",
                   pose=fm.Pose(position=fm.Vector3(x=float(xs[0] - dx / 2), y=float(ys[0] - dy / 2), z=0.0),
                                orientation=_IDENTITY),
                   column_count=gx, cell_size=fm.Vector2(x=dx, y=dy), row_stride=4 * len(fields) * gx,
                   cell_stride=4 * len(fields), fields=pf, data=np.ascontiguousarray(cols).tobytes())


def _jpeg(frame: np.ndarray, quality: int = 80) -> bytes:
    from PIL import Image

    arr = np.asarray(frame)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"camera frame must be (H, W, 3) uint8, got shape {arr.shape} dtype {arr.dtype}")
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
