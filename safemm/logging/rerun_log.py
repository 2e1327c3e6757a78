"""Log a closed-loop run to rerun (:class:`RerunLogger`).

Library code never calls ``rr.init``: the caller owns the :class:`rerun.RecordingStream`
(see :func:`safemm.logging.start_rerun` for the command-line helper).

Entity tree (``<plane>`` is e.g. ``X_Y`` or ``psi_v``)::

    scene/                   main plane (RunInfo.plane); planes/<plane>/ for the extra ones
        safe, goal, unsafe   static boxes (unsafe only where its projection is bounded)
        labels               the sets' names at their centres
        axes                 axes, ticks, tick labels and axis titles with units
        tube                 the plan's boxes at every sub-step end, coloured and labelled
                             by mode (cleared when the plan in force has none)
        enclosures           certified enclosures of the sub-steps (lighter)
        predicted            box predicted for the next state (cleared when there is
                             none; labelled with the mode when no tube is drawn)
        path                 the plant's trajectory so far: the open piece (at most
                             RerunLogger.PATH_PIECE_STEPS steps, re-logged each step)
        path/<j>             closed pieces, logged once each (the .rrd grows linearly)
        state                the plant's current state
        heading              the car's heading / the quadrotor's thrust axis (main plane)
    world/                   3-D view of the MuJoCo scene (RunInfo.mjcf_path), z up:
        bodies, hidden       the model's geoms, bodies posed each step
                             (:mod:`safemm.logging.rerun_world`)
        sets/safe|goal|unsafe, plan/tube|predicted, path, heading   as in the scene, on the
                             plane of the main state pair (car: the road; quadrotor: its plane)
    gp/<output>/...          1-D input: mean, band, bounds, truth, obs against the input,
                             with axes and legend
    gp/mean|sd|truth/...     2-D input: images over the grid in metres, with the
                             observations, axes and a colour bar (fixed scale)
    series/state|input/<name>      scalars, one colour per signal (:mod:`safemm.logging.colors`)
    series/timing/<name>           planning and step time (ms), h/2 and h
    series/telemetry/<name>        cost, GP size, mode, 0/1 checks, band excess
    camera                   MuJoCo frames (JPEG)
    info, summary            Markdown (summary updated at the end of the run)
    log/events, log/mode     text logs (:mod:`safemm.logging.events`: band violations
                             warn, unsafe entries are errors)

Every value is logged with its true sign. rerun's 2-D views are y-down, so each 2-D root
(``scene``, ``planes/<plane>``, ``gp/...``) carries a static :class:`rerun.Transform3D`
that mirrors its second axis (:data:`FLIP`): "up" is up in the viewer while hover,
selection and the dataframe show the data as logged.

Time lines: ``step`` (the step index ``k``) and ``time`` (seconds). Step ``k``'s plan,
boxes and telemetry are logged at ``step = k``; the GP after the step's update, which is
the one the next plan uses, at ``step = k + 1``.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import rerun as rr

from safemm.box import Box
from safemm.logging.colors import MODE_COLORS, PALETTE, rgba, signal_color
from safemm.logging.events import (
    ERROR,
    INFO,
    MODE_LABELS,
    WARNING,
    step_log_lines,
    summary_level,
    summary_safe,
)
from safemm.records import MODES, GPSnapshot, RunInfo, StepRecord

__all__ = ["RerunLogger", "MODE_COLORS", "MODE_LABELS", "plane_path", "plane_extent", "colormap", "finite_for_drawing",
           "drawable_corners", "nice_ticks", "plot_frame", "gp_plot_range", "field_frame", "FLIP", "HEADINGS"]

SAFE_COLOR = PALETTE["safe"]
GOAL_BOX_COLOR = PALETTE["goal"]
UNSAFE_COLOR = PALETTE["unsafe"]
PATH_COLOR = PALETTE["vehicle"]
TRUTH_COLOR = PALETTE["truth"]

FLIP = rr.Transform3D(scale=[1.0, -1.0, 1.0])
"""Static transform of every 2-D root: mirrors the second axis at the view level."""

HEADINGS = {
    "car": ("psi", lambda a: (math.cos(a), math.sin(a)), 2.2),
    "quadrotor": ("theta", lambda a: (-math.sin(a), math.cos(a)), 0.3),
}
"""Per system: the angle's state name, the direction it gives on the main plane (car:
heading ``(cos psi, sin psi)`` in (X, Y); quadrotor: thrust axis ``(-sin theta,
cos theta)`` in (y, z), eq. (23)), and the arrow's lift above that plane in the 3-D view (m)."""

# A few samples of the viridis colour map, interpolated linearly.
_VIRIDIS = np.array(
    [[68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
     [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37]], dtype=float
)


def colormap(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """Map ``values`` (any shape) to viridis RGB, shape ``values.shape + (3,)``, uint8."""
    v = np.asarray(values, dtype=float)
    lo = float(np.nanmin(v)) if lo is None else lo
    hi = float(np.nanmax(v)) if hi is None else hi
    s = np.clip((v - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.zeros_like(v)
    pos = s * (len(_VIRIDIS) - 1)
    i = np.minimum(pos.astype(int), len(_VIRIDIS) - 2)
    frac = (pos - i)[..., None]
    return ((1 - frac) * _VIRIDIS[i] + frac * _VIRIDIS[i + 1]).round().astype(np.uint8)


def nice_ticks(lo: float, hi: float, target: int = 6) -> np.ndarray:
    """Round tick values (steps of 1, 2, 2.5 or 5 times a power of ten) inside
    ``[lo, hi]``, about ``target`` of them."""
    lo, hi = float(lo), float(hi)
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi <= lo:
        raise ValueError(f"ticks need a finite range lo < hi, got [{lo}, {hi}]")
    raw = (hi - lo) / max(int(target), 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = np.arange(first, hi + 1e-9 * step, step)
    return np.where(np.abs(ticks) < 1e-12 * step, 0.0, ticks)


def _tick_text(v: float, step: float) -> str:
    digits = max(0, -math.floor(math.log10(step) + 1e-9)) if step < 1 else 0
    if step * 10 ** digits % 1 > 1e-6:  # a step of 2.5 needs one more digit
        digits += 1
    return f"{v:.{digits}f}"


def plot_frame(xlim: tuple[float, float], ylim: tuple[float, float], right: float = 0.0) -> tuple[list[float], list[float]]:
    """Data bounds ``(x_range, y_range)`` of a 2-D plot of ``xlim`` by ``ylim`` with room
    for the tick labels and axis titles drawn by the logger (true signs; the blueprint
    mirrors the second range); ``right`` widens the right margin by that fraction of the
    width (the GP legend)."""
    dx, dy = xlim[1] - xlim[0], ylim[1] - ylim[0]
    return [xlim[0] - 0.16 * dx, xlim[1] + 0.04 * dx + right * dx], [ylim[0] - 0.2 * dy, ylim[1] + 0.1 * dy]


def plane_path(info: RunInfo, plane: tuple[int, int]) -> str:
    """Entity path of a state plane: ``scene`` for ``info.plane``, else ``planes/<a>_<b>``."""
    if tuple(plane) == tuple(info.plane):
        return "scene"
    return f"planes/{info.state_names[plane[0]]}_{info.state_names[plane[1]]}"


def plane_extent(info: RunInfo, plane: tuple[int, int]) -> Box:
    """Finite drawing extent of a plane: hull of the safe and goal boxes (and the finite
    parts of the unsafe boxes) on it, padded by 5 %; only used to clip infinite boxes."""
    dims = list(plane)
    lo, hi = [], []
    for d in dims:
        vals = [info.safe.lo[d], info.safe.hi[d], info.goal.lo[d], info.goal.hi[d], info.x0[d]]
        vals += [b.lo[d] for b in info.unsafe] + [b.hi[d] for b in info.unsafe]
        fin = [v for v in vals if np.isfinite(v)]
        a, b = (min(fin), max(fin)) if fin else (-1.0, 1.0)
        pad = 0.05 * (b - a) if b > a else 1.0
        lo.append(a - pad)
        hi.append(b + pad)
    return Box(lo, hi)


def gp_plot_range(gp: GPSnapshot, j: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """``(zlim, wlim)`` of the 1-D GP plot of output ``j``: the grid by the band, truth and
    data of ``gp`` (the first snapshot, whose band is the widest), padded."""
    z = np.asarray(gp.grid, float)[:, 0]
    vals = [gp.mean[:, j] + gp.beta * gp.sd[:, j], gp.mean[:, j] - gp.beta * gp.sd[:, j]]
    if gp.truth is not None:
        vals.append(gp.truth[:, j])
    if len(gp.w_obs):
        vals.append(gp.w_obs[:, j])
    v = np.concatenate(vals)
    v = v[np.isfinite(v)]
    lo, hi = (float(v.min()), float(v.max())) if v.size else (-1.0, 1.0)
    pad_v = 0.08 * (hi - lo) if hi > lo else 1.0
    zlo, zhi = float(z.min()), float(z.max())
    if zhi <= zlo:
        zlo, zhi = zlo - 1.0, zhi + 1.0
    return (zlo, zhi), (lo - pad_v, hi + pad_v)


def field_frame(gp: GPSnapshot) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
    """``(xlim, ylim, bar_x)`` of a 2-D GP field plot: the grid's cells in the inputs'
    units and the horizontal span of its colour bar, to the right of the field."""
    gx_n, gy_n = gp.grid_shape
    grid = np.asarray(gp.grid, float).reshape(gx_n, gy_n, 2)
    gx, gy = grid[:, 0, 0], grid[0, :, 1]
    dx = (gx[-1] - gx[0]) / max(gx_n - 1, 1) or 1.0
    dy = (gy[-1] - gy[0]) / max(gy_n - 1, 1) or 1.0
    xlim = (float(gx[0] - dx / 2), float(gx[-1] + dx / 2))
    ylim = (float(gy[0] - dy / 2), float(gy[-1] + dy / 2))
    w = xlim[1] - xlim[0]
    return xlim, ylim, (xlim[1] + 0.05 * w, xlim[1] + 0.1 * w)


def field_plot_xlim(gp: GPSnapshot) -> tuple[float, float]:
    """Horizontal range a field plot needs: the field and its colour bar with labels."""
    xlim, _, bar = field_frame(gp)
    return xlim[0], bar[1] + 0.22 * (xlim[1] - xlim[0])


def finite_for_drawing(a: np.ndarray, extent: Box) -> np.ndarray:
    """``a`` (shape ``(..., 2)``) with its infinite entries moved to ``extent``'s border
    (drawing only; finite entries are unchanged)."""
    return np.where(np.isfinite(a), a, np.clip(a, extent.lo, extent.hi))


def drawable_corners(lo, hi, dims: list[int], extent: Box | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Corners ``lo2, hi2`` (shape ``(B, 2)``) of the boxes ``[lo, hi]`` on ``dims`` that
    can be drawn, shared by both loggers.

    ``lo``/``hi`` may be None (no box: empty result), one box ``(n,)``, or ``(B, n)`` with
    any ``B >= 0`` (a shifted plan has fewer boxes than a full one). Infinite corners (free
    components, diverged rollouts) are moved to ``extent``'s border; boxes with a NaN
    corner on ``dims`` (no prediction) or with ``hi < lo`` are left out.

    Raises
    ------
    ValueError
        If ``lo`` and ``hi`` differ in shape, or have no column for one of ``dims``.
    """
    if lo is None or hi is None:
        return np.zeros((0, 2)), np.zeros((0, 2))
    lo_a, hi_a = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    if lo_a.shape != hi_a.shape:
        raise ValueError(f"box corners differ in shape: lo {lo_a.shape}, hi {hi_a.shape}")
    if lo_a.size == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    lo_a, hi_a = np.atleast_2d(lo_a), np.atleast_2d(hi_a)
    if lo_a.ndim != 2 or lo_a.shape[1] <= max(dims):
        raise ValueError(f"boxes of shape {lo_a.shape} have no components {dims} to draw")
    lo2, hi2 = lo_a[:, dims], hi_a[:, dims]
    if extent is not None:
        lo2 = finite_for_drawing(lo2, extent)
        hi2 = finite_for_drawing(hi2, extent)
    with np.errstate(invalid="ignore"):
        keep = np.all(np.isfinite(lo2) & np.isfinite(hi2) & (hi2 >= lo2), axis=1)
    return lo2[keep], hi2[keep]


def _boxes(lo: np.ndarray | None, hi: np.ndarray | None, dims: list[int], extent: Box | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``mins, sizes`` of the drawable boxes ``[lo, hi]`` on ``dims``, true signs
    (:func:`drawable_corners`: None gives no box, NaN boxes are left out, infinite corners
    are drawn at ``extent``'s border, finite corners are kept as they are)."""
    lo2, hi2 = drawable_corners(lo, hi, dims, extent)
    return lo2, hi2 - lo2


LABEL_COLOR = (25, 25, 25)
"""Colour of label text (rerun draws a label in its point's colour on a grey plate)."""

_LEVELS = {INFO: rr.TextLogLevel.INFO, WARNING: rr.TextLogLevel.WARN, ERROR: rr.TextLogLevel.ERROR}

TELEMETRY_LABELS = {
    "cost": "cost of the plan",
    "gp_size": "GP observations",
    "mode": f"mode ({', '.join(f'{i} {m}' for i, m in enumerate(MODES))})",
    "contained": "next state in predicted box",
    "band_violation": "observation outside the GP band",
    "return_certified": "plan ends in a certified return set",
    "band_excess": "largest distance outside the GP band",
}
"""Series under ``series/telemetry`` and their legends (the 0/1 checks are
``contained``, ``band_violation``, ``return_certified``)."""

TIMING_LABELS = {
    "solve_ms": "planning (ms)",
    "step_ms": "whole step (ms)",
    "h_half_ms": "h/2 (ms)",
    "h_ms": "h (ms)",
}
"""Series under ``series/timing`` (milliseconds) and their legends."""

GP_LEGEND_MARGIN = 0.42
"""Right margin (fraction of the plot's width) of the 1-D GP plot that holds the legend."""

CHECKS = ("contained", "band_violation", "return_certified")
"""The 0/1 telemetry series."""

_TELEMETRY_COLORS = {
    "cost": PALETTE["plan"], "gp_size": PALETTE["gp_mean"], "mode": PALETTE["vehicle"],
    "contained": PALETTE["safe"], "band_violation": PALETTE["unsafe"], "return_certified": PALETTE["bound"],
    "band_excess": PALETTE["unsafe"],
}
_TIMING_COLORS = {"solve_ms": PALETTE["plan"], "step_ms": PALETTE["gp_mean"], "h_half_ms": PALETTE["ref"], "h_ms": PALETTE["ref_strong"]}


def telemetry_scalars(record: StepRecord) -> dict[str, float]:
    """The finite telemetry values of a step (``return_certified`` only when checked,
    ``band_excess`` only when there was an observation)."""
    out = {
        "mode": float(MODES.index(record.mode)),
        "contained": float(bool(record.contained)),
        "gp_size": float(record.gp_size),
        "cost": float(record.cost),
        "band_violation": float(bool(record.band_violation)),
    }
    if record.band_excess is not None and np.size(record.band_excess):
        out["band_excess"] = float(np.max(np.asarray(record.band_excess, dtype=float)))
    if record.return_certified is not None:
        out["return_certified"] = float(bool(record.return_certified))
    return {k: v for k, v in out.items() if np.isfinite(v)}


def timing_scalars(record: StepRecord, h: float) -> dict[str, float]:
    """Planning and step time of a step and the ``h/2``, ``h`` references, in ms."""
    out = {"solve_ms": 1e3 * float(record.solve_time_s), "step_ms": 1e3 * float(record.step_time_s),
           "h_half_ms": 500.0 * float(h), "h_ms": 1e3 * float(h)}
    return {k: v for k, v in out.items() if np.isfinite(v)}


def format_value(v) -> str:
    """A summary value as short text: floats to 4 significant digits, dicts as
    ``key value`` pairs, lists joined."""
    if isinstance(v, bool) or v is None:
        return {True: "yes", False: "no", None: "-"}[v]
    if isinstance(v, (float, np.floating)):
        return "nan" if not np.isfinite(v) else f"{float(v):.4g}"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, dict):
        return ", ".join(f"{k} {format_value(x)}" for k, x in v.items())
    if isinstance(v, (list, tuple, np.ndarray)):
        return "(" + ", ".join(format_value(x) for x in v) + ")"
    return str(v)


def summary_markdown(summary: dict) -> str:
    """The run's summary as a Markdown table (rounded floats)."""
    head = "# Run summary\n\n"
    if not summary_safe(summary):
        head += "**UNSAFE: the plant entered an unsafe box.**\n\n"
    if summary.get("interrupted"):
        head += "*The run was interrupted.*\n\n"
    rows = "\n".join(f"| {k.replace('_', ' ')} | {format_value(v)} |" for k, v in summary.items())
    return f"{head}| | |\n|---|---|\n{rows}\n"


class RerunLogger:
    """A :class:`~safemm.records.RunLogger` that writes to a rerun recording.

    Parameters
    ----------
    recording : rerun.RecordingStream
        Where to log; the caller sets its sinks (file, viewer) and calls ``rr.init``-like
        setup. This class never does.
    frames : bool
        Log the camera frames of MuJoCo plants (JPEG, quality 80).
    disconnect_on_end : bool
        :meth:`end` disconnects the recording's sinks, which finalises an ``.rrd`` file
        (footer written) even if the process is about to be interrupted again; pass
        ``False`` to keep a served viewer alive after the run.
    flush_timeout_s : float
        How long :meth:`end` waits for the sinks to take the data (s); a viewer given to
        ``--connect`` that never came up must not hang the end of a run.
    world : bool
        Draw the 3-D MuJoCo world (``world/``) when the run names its MJCF
        (``RunInfo.mjcf_path``).
    """

    def __init__(self, recording: rr.RecordingStream, frames: bool = True, disconnect_on_end: bool = True,
                 flush_timeout_s: float = 5.0, world: bool = True) -> None:
        if not isinstance(recording, rr.RecordingStream):
            raise TypeError(f"recording must be a rerun.RecordingStream, got {type(recording).__name__}")
        self.rec = recording
        self.frames = bool(frames)
        self.disconnect_on_end = bool(disconnect_on_end)
        self.flush_timeout_s = float(flush_timeout_s)
        self.delivery_error: str | None = None
        """Why :meth:`end` could not deliver the whole recording (a full disk, a viewer
        that never came up), or None."""
        self.draw_world = bool(world)
        self.info: RunInfo | None = None
        self.world = None  # a MujocoWorld once begin() loaded the MJCF
        self._world_plane: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._paths: dict[object, list[np.ndarray]] = {}  # the open piece's segments, per drawing
        self._path_steps = 0  # steps in the open piece of the path
        self._path_pieces = 0  # closed pieces logged so far
        self._extents: dict[tuple[int, int], Box] = {}
        self._field_ranges: dict[str, tuple[float, float]] = {}
        self._mode: str | None = None
        self._last_time: tuple[int, float] | None = None  # (step, t) after the last step
        self._ended = False

    PATH_PIECE_STEPS = 20
    """Steps per closed piece of the drawn path (see :meth:`_log_path`)."""

    POSES_PER_STEP = 8
    """Most body poses logged per step in the 3-D view (from the plant's fine path)."""

    # -- helpers ---------------------------------------------------------------------------
    def _log_path(self, key, root: str, seg: np.ndarray, closing: bool) -> None:
        """Draw the path with a size per step bounded in the length of the run.

        Re-logging the whole path every step made the ``.rrd`` grow quadratically. The
        path is drawn in pieces of :attr:`PATH_PIECE_STEPS` steps: ``<root>/path`` holds
        the open piece (re-logged each step, at most that many steps long); when it is
        full it is logged once to ``<root>/path/<j>``, where it stays, ``<root>/path`` is
        cleared and the next piece starts at its last point. At every step of the time
        line the pieces together draw the whole path so far. ``seg`` has 2 columns (a
        plane) or 3 (the 3-D world).
        """
        pts = self._paths[key]
        pts.append(seg)
        xy = np.vstack(pts)
        if xy.shape[1] == 2:
            strip = rr.LineStrips2D([xy], colors=PATH_COLOR, radii=rr.Radius.ui_points(2.0), draw_order=15.0)
        else:
            strip = rr.LineStrips3D([xy], colors=PATH_COLOR, radii=rr.Radius.ui_points(2.0))
        if closing:
            self.rec.log(f"{root}/path/{self._path_pieces}", strip)
            self.rec.log(f"{root}/path", rr.Clear(recursive=False))
            self._paths[key] = [xy[-1:]]
        else:
            self.rec.log(f"{root}/path", strip)

    def _planes(self) -> list[tuple[int, int]]:
        info = self.info
        return [tuple(info.plane)] + [tuple(p) for p in info.extra_planes]

    def _time(self, step: int, t: float) -> None:
        self.rec.set_time("step", sequence=int(step))
        self.rec.set_time("time", duration=float(t))

    def _axes(self, root: str, xlim, ylim, xlabel: str, ylabel: str) -> None:
        """Static axes of a 2-D plot at ``<root>/axes``: the frame's left and bottom
        edges, ticks with their values, light grid lines and the axis titles."""
        rec = self.rec
        (x0, x1), (y0, y1) = xlim, ylim
        dx, dy = x1 - x0, y1 - y0
        xt, yt = nice_ticks(x0, x1), nice_ticks(y0, y1)
        sx = xt[1] - xt[0] if len(xt) > 1 else dx
        sy = yt[1] - yt[0] if len(yt) > 1 else dy
        axis = [np.array([[x0, y1], [x0, y0], [x1, y0]])]
        ticks = [np.array([[x, y0], [x, y0 - 0.02 * dy]]) for x in xt] + [np.array([[x0, y], [x0 - 0.015 * dx, y]]) for y in yt]
        grid = [np.array([[x, y0], [x, y1]]) for x in xt] + [np.array([[x0, y], [x1, y]]) for y in yt]
        rec.log(f"{root}/axes/grid", rr.LineStrips2D(grid, colors=PALETTE["grid"], radii=rr.Radius.ui_points(0.5), draw_order=-20.0), static=True)
        rec.log(f"{root}/axes/lines", rr.LineStrips2D(axis + ticks, colors=PALETTE["axis"], radii=rr.Radius.ui_points(1.0), draw_order=30.0), static=True)
        pos = [[x, y0 - 0.06 * dy] for x in xt] + [[x0 - 0.07 * dx, y] for y in yt]
        text = [_tick_text(x, sx) for x in xt] + [_tick_text(y, sy) for y in yt]
        rec.log(f"{root}/axes/ticks", rr.Points2D(pos, labels=text, colors=LABEL_COLOR, radii=rr.Radius.ui_points(0.1),
                                                   show_labels=True, draw_order=31.0), static=True)
        rec.log(f"{root}/axes/titles", rr.Points2D([[x0 + 0.5 * dx, y0 - 0.12 * dy], [x0 + 0.06 * dx, y1 + 0.06 * dy]],
                                                    labels=[xlabel, ylabel], colors=LABEL_COLOR, radii=rr.Radius.ui_points(0.1),
                                                    show_labels=True, draw_order=31.0), static=True)

    # -- RunLogger -------------------------------------------------------------------------
    def begin(self, info: RunInfo, gp: GPSnapshot | None) -> None:
        """Log the static scene, the axes, the 3-D world, the series styles, the start
        state and the first GP."""
        if not isinstance(info, RunInfo):
            raise TypeError(f"info must be a RunInfo, got {type(info).__name__}")
        self.info = info
        rec = self.rec
        self._path_steps = self._path_pieces = 0
        for plane in self._planes():
            dims, root, ext = list(plane), plane_path(info, plane), plane_extent(info, plane)
            rec.log(root, FLIP, static=True)
            m, s = _boxes(info.safe.lo, info.safe.hi, dims, ext)
            rec.log(f"{root}/safe", rr.Boxes2D(mins=m, sizes=s, colors=rgba(SAFE_COLOR, 60), radii=rr.Radius.ui_points(1.5),
                                               draw_order=1.0), static=True)
            m, s = _boxes(info.goal.lo, info.goal.hi, dims, ext)
            rec.log(f"{root}/goal", rr.Boxes2D(mins=m, sizes=s, colors=rgba(GOAL_BOX_COLOR, 90),
                                               radii=rr.Radius.ui_points(1.5), draw_order=2.0), static=True)
            drawn = [b for b in info.unsafe if np.any(np.isfinite(b.lo[dims]) | np.isfinite(b.hi[dims]))]
            centers, names = [], []
            for label, box in [("safe", info.safe), ("goal", info.goal)]:
                lo2, hi2 = drawable_corners(box.lo, box.hi, dims, ext)
                if len(lo2):
                    centers.append([(lo2[0, 0] + hi2[0, 0]) / 2, hi2[0, 1] - 0.04 * (ext.hi[1] - ext.lo[1])])
                    names.append(label)
            if drawn:
                m, s = _boxes(np.array([b.lo for b in drawn]), np.array([b.hi for b in drawn]), dims, ext)
                rec.log(f"{root}/unsafe", rr.Boxes2D(mins=m, sizes=s, colors=rgba(UNSAFE_COLOR, 150), radii=rr.Radius.ui_points(2.0),
                                                     draw_order=3.0), static=True)
                for mm, ss in zip(m, s):
                    centers.append(list(mm + ss / 2))
                    names.append("unsafe")
            if centers:
                rec.log(f"{root}/labels", rr.Points2D(centers, labels=names, colors=LABEL_COLOR, radii=rr.Radius.ui_points(0.1),
                                                      show_labels=True, draw_order=25.0), static=True)
            (a, b), (ua, ub) = ((info.state_names[i] for i in plane), (info.state_units[i] for i in plane))
            self._axes(root, (ext.lo[0], ext.hi[0]), (ext.lo[1], ext.hi[1]), f"{a} ({ua})", f"{b} ({ub})")
            self._paths[plane] = [np.asarray(info.x0, float)[dims][None]]
            self._extents[plane] = ext
        for group, names, units in (("state", info.state_names, info.state_units), ("input", info.input_names, info.input_units)):
            for i, (name, unit) in enumerate(zip(names, units)):
                rec.log(f"series/{group}/{name}", rr.SeriesLines(names=f"{name} ({unit})", colors=signal_color(name, i)), static=True)
        for name, label in TELEMETRY_LABELS.items():
            rec.log(f"series/telemetry/{name}", rr.SeriesLines(names=label, colors=_TELEMETRY_COLORS[name]), static=True)
        for name, label in TIMING_LABELS.items():
            ref = name.startswith("h")
            rec.log(f"series/timing/{name}", rr.SeriesLines(names=label, colors=_TIMING_COLORS[name], widths=1.0 if ref else 2.0),
                    static=True)
        rec.log("info", rr.TextDocument(_info_markdown(info), media_type=rr.MediaType.MARKDOWN), static=True)
        self._begin_world(info)
        self._time(0, 0.0)
        rec.log("summary", rr.TextDocument(f"# Run summary\n\n*Run {info.scenario} in progress.*\n", media_type=rr.MediaType.MARKDOWN))
        for name, v in zip(info.state_names, np.asarray(info.x0, float)):
            rec.log(f"series/state/{name}", rr.Scalars(float(v)))
        for plane in self._planes():
            self._log_state(plane, np.asarray(info.x0, float), PATH_COLOR)
        if self.world is not None:
            self._log_world_state(np.asarray(info.x0, float), PATH_COLOR)
        rec.log("log/events", rr.TextLog(f"run {info.scenario} started ({info.system}, {info.plant} plant)", level=rr.TextLogLevel.INFO))
        if gp is not None:
            self._begin_gp(gp)
            self._log_gp(gp)

    def _heading(self, x: np.ndarray) -> tuple[float, float] | None:
        spec = HEADINGS.get(self.info.system)
        if spec is None or spec[0] not in self.info.state_names:
            return None
        return spec[1](float(x[self.info.state_names.index(spec[0])]))

    def _log_state(self, plane, x: np.ndarray, color) -> None:
        """The state marker on ``plane`` and, on the main plane, the heading arrow."""
        root, dims = plane_path(self.info, plane), list(plane)
        p = x[dims][None]
        self.rec.log(f"{root}/state", rr.Points2D(p, colors=color, radii=rr.Radius.ui_points(6.0), draw_order=20.0))
        d = self._heading(x)
        if tuple(plane) == tuple(self.info.plane) and d is not None:
            ext = self._extents[plane]
            length = 0.06 * float(np.hypot(*(ext.hi - ext.lo)))
            self.rec.log(f"{root}/heading", rr.Arrows2D(origins=p, vectors=[[length * d[0], length * d[1]]], colors=color,
                                                        radii=rr.Radius.ui_points(2.0), draw_order=21.0))

    # -- 3-D world -----------------------------------------------------------------------------
    def _begin_world(self, info: RunInfo) -> None:
        """Load the MJCF and log its geoms, the sets on the main plane and the view's
        coordinate system; an ODE plant's run (no MJCF) draws its main plane on the ground
        (:class:`~safemm.logging.rerun_world.PlaneWorld`); a MuJoCo run whose MJCF cannot
        be loaded draws nothing in 3-D."""
        self.world, self._world_plane = None, None
        if not self.draw_world or (not info.mjcf_path and info.plant != "ode"):
            return
        from safemm.logging.rerun_world import MujocoWorld, PlaneWorld

        if not info.mjcf_path:  # an ODE plant: the main plane on the ground
            self.world = PlaneWorld(info.state_names, tuple(info.plane), self._extents[tuple(info.plane)])
        else:
            try:
                self.world = MujocoWorld(info.mjcf_path, info.state_names)
            except (ImportError, ValueError) as exc:
                warnings.warn(f"rerun: no 3-D view of the MuJoCo world: {exc}", RuntimeWarning, stacklevel=3)
                return
        rec = self.rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.world.log_geoms(rec)
        self._world_plane = self.world.plane_axes(tuple(info.plane))
        if self._world_plane is None:
            return
        self._paths["world"] = [self._to_world(np.asarray(info.x0, float)[list(info.plane)][None])]
        dims, ext = list(info.plane), self._extents[tuple(info.plane)]
        label_at, label_text = [], []
        for name, color, boxes in (("safe", SAFE_COLOR, [info.safe]), ("goal", PALETTE["plan_goal"], [info.goal]),
                                   ("unsafe", UNSAFE_COLOR, list(info.unsafe))):
            lo, hi = (np.array([getattr(b, c) for b in boxes]) for c in ("lo", "hi"))
            arch = self._boxes3d(lo, hi, dims, ext, color, None, fill=name != "unsafe")
            if arch is not None:
                rec.log(f"world/sets/{name}", arch, static=True)
                lo2, hi2 = drawable_corners(lo, hi, dims, ext)
                label_at.append(self._to_world((lo2 + hi2) / 2) + 0.5 * HEADINGS.get(info.system, ("", None, 1.0))[2] * np.cross(*self._world_plane[1:]))
                label_text += [name] * len(lo2)
        if label_text:
            rec.log("world/sets/labels", rr.Points3D(np.vstack(label_at), labels=label_text, colors=(255, 255, 255),
                                                     radii=rr.Radius.ui_points(0.1), show_labels=True), static=True)

    def _to_world(self, ab: np.ndarray) -> np.ndarray:
        """Points ``(N, 2)`` of the main plane as world points ``(N, 3)``."""
        o, a, b = self._world_plane
        return o + ab[:, :1] * a + ab[:, 1:2] * b

    def _boxes3d(self, lo, hi, dims, ext, color, label: str | None, fill: bool = False, alpha: int = 255):
        """The boxes ``[lo, hi]`` of the main plane as thin 3-D boxes in that plane (None
        when none is drawable)."""
        lo2, hi2 = drawable_corners(lo, hi, dims, ext)
        if not len(lo2):
            return None
        o, a, b = self._world_plane
        normal = np.abs(np.cross(a, b))
        centers = self._to_world((lo2 + hi2) / 2)
        half = np.abs(np.outer((hi2 - lo2)[:, 0] / 2, a)) + np.abs(np.outer((hi2 - lo2)[:, 1] / 2, b)) + 0.02 * normal
        return rr.Boxes3D(centers=centers, half_sizes=half, colors=rgba(color, 70 if fill else alpha),
                          fill_mode="solid" if fill else rr.components.FillMode.MajorWireframe, radii=rr.Radius.ui_points(1.5),
                          labels=None if label is None else [label] * len(lo2), show_labels=label is not None)

    def _log_world_state(self, x: np.ndarray, color) -> None:
        """Vehicle heading arrow above the main plane in the 3-D view."""
        if self._world_plane is None:
            return
        d = self._heading(x)
        if d is None:
            return
        o, a, b = self._world_plane
        lift = HEADINGS[self.info.system][2] * np.cross(a, b)
        ext = self._extents[tuple(self.info.plane)]
        length = 0.06 * float(np.hypot(*(ext.hi - ext.lo)))
        p = self._to_world(x[list(self.info.plane)][None])[0] + lift
        self.rec.log("world/heading", rr.Arrows3D(origins=[p], vectors=[length * (d[0] * a + d[1] * b)], colors=color,
                                                  radii=0.01 * length * 2))

    def _log_world_step(self, record: StepRecord, color, label: str, closing: bool) -> None:
        info, rec, world = self.info, self.rec, self.world
        path = np.asarray(record.plant_path, float)
        if len(path):
            idx = np.unique(np.linspace(0, len(path) - 1, min(self.POSES_PER_STEP, len(path))).round().astype(int))
            for i in idx:
                self._time(record.k, record.t + info.h * (i + 1) / len(path))
                world.log_poses(rec, path[i])
        self._time(record.k, record.t)
        world.log_poses(rec, np.asarray(record.x_next, float))
        if self._world_plane is None:
            return
        dims, ext = list(info.plane), self._extents[tuple(info.plane)]
        tube = self._boxes3d(record.tube_lo, record.tube_hi, dims, ext, color, None)
        rec.log("world/plan/tube", tube if tube is not None else rr.Clear(recursive=False))
        pred = self._boxes3d(record.predicted_lo, record.predicted_hi, dims, ext, PALETTE["reached"], None if tube is not None else label)
        rec.log("world/plan/predicted", pred if pred is not None else rr.Clear(recursive=False))
        if len(path):
            self._log_path("world", "world", self._to_world(path[:, dims]), closing)
        self._log_world_state(np.asarray(record.x_next, float), color)

    def log_step(self, record: StepRecord, gp: GPSnapshot | None) -> None:
        """Log step ``k``: plan boxes, path, 3-D poses, series, events, frame; then the
        updated GP."""
        if self.info is None:
            raise RuntimeError("RerunLogger.log_step called before begin()")
        if record.mode not in MODES:
            raise ValueError(f"record.mode must be one of {MODES}, got {record.mode!r}")
        info, rec = self.info, self.rec
        self._time(record.k, record.t)
        color = MODE_COLORS[record.mode]
        label = MODE_LABELS[record.mode]
        self._path_steps += 1
        closing = self._path_steps >= self.PATH_PIECE_STEPS
        for plane in self._planes():
            dims, root, ext = list(plane), plane_path(info, plane), self._extents[plane]
            # a step without a new plan may have no tube (only safety actions in force), a
            # shorter one (a shifted plan), no enclosures, or no prediction (NaN): what is
            # missing is cleared, so that the previous step's boxes do not linger
            m, s = _boxes(record.tube_lo, record.tube_hi, dims, ext)
            tube_drawn = len(m) > 0
            if tube_drawn:
                rec.log(f"{root}/tube", rr.Boxes2D(mins=m, sizes=s, colors=rgba(color, 255), labels=label,
                                                   radii=rr.Radius.ui_points(1.0), draw_order=12.0))
            else:
                rec.log(f"{root}/tube", rr.Clear(recursive=False))
            m, s = _boxes(record.enc_lo, record.enc_hi, dims, ext)
            if len(m):
                rec.log(f"{root}/enclosures", rr.Boxes2D(mins=m, sizes=s, colors=rgba(color, 70), radii=rr.Radius.ui_points(0.75), draw_order=11.0))
            else:
                rec.log(f"{root}/enclosures", rr.Clear(recursive=False))
            m, s = _boxes(record.predicted_lo, record.predicted_hi, dims, ext)
            if len(m):
                # with no tube drawn, the predicted box is what shows the mode (fallback)
                rec.log(f"{root}/predicted", rr.Boxes2D(mins=m, sizes=s, colors=PALETTE["reached"], labels=None if tube_drawn else label,
                                                        radii=rr.Radius.ui_points(2.0), draw_order=13.0))
            else:
                rec.log(f"{root}/predicted", rr.Clear(recursive=False))
            self._log_path(plane, root, np.asarray(record.plant_path, float)[:, dims], closing)
            self._log_state(plane, np.asarray(record.x_next, float), rgba(color, 255))
        if self.world is not None:
            self._log_world_step(record, color, label, closing)
        if closing:
            self._path_pieces += 1
            self._path_steps = 0
        for name, v in zip(info.state_names, np.asarray(record.x, float)):
            rec.log(f"series/state/{name}", rr.Scalars(float(v)))
        for name, v in zip(info.input_names, np.asarray(record.u, float)):
            rec.log(f"series/input/{name}", rr.Scalars(float(v)))
        for name, v in telemetry_scalars(record).items():
            rec.log(f"series/telemetry/{name}", rr.Scalars(v))
        for name, v in timing_scalars(record, info.h).items():
            rec.log(f"series/timing/{name}", rr.Scalars(v))
        for line in step_log_lines(record, self._mode):
            rec.log("log/mode" if line.kind == "mode" else "log/events", rr.TextLog(line.text, level=_LEVELS[line.level]))
        self._mode = record.mode
        if self.frames and record.frame is not None:
            rec.log("camera", rr.Image(np.asarray(record.frame, dtype=np.uint8)).compress(jpeg_quality=80))
        self._time(record.k + 1, record.t + info.h)
        self._last_time = (record.k + 1, record.t + info.h)
        for name, v in zip(info.state_names, np.asarray(record.x_next, float)):
            rec.log(f"series/state/{name}", rr.Scalars(float(v)))
        if gp is not None:
            self._log_gp(gp)

    def log_encoded_frame(self, k: int, t: float, data: bytes, media_type: str = "image/jpeg") -> None:
        """Log an already-compressed camera frame at step ``k`` (used by the replay)."""
        self._time(k, t)
        self.rec.log("camera", rr.EncodedImage(contents=data, media_type=media_type))

    def end(self, summary: dict) -> None:
        """Log the summary (a Markdown table, at the last step) and the "run ended" line,
        flush and (by default) disconnect the recording; idempotent."""
        if self._ended:
            return
        self._ended = True
        if self._last_time is not None:  # after the last state, also when frames came later
            self._time(*self._last_time)
        self.rec.log("summary", rr.TextDocument(summary_markdown(summary), media_type=rr.MediaType.MARKDOWN))
        prefix = "" if summary_safe(summary) else "UNSAFE: "
        keys = ("steps", "reached_goal", "modes", "unsafe_entries", "band_violations", "containment", "interrupted")
        short = "; ".join(f"{k.replace('_', ' ')} {format_value(summary[k])}" for k in keys if k in summary)
        self.rec.log("log/events", rr.TextLog(f"{prefix}run ended: {short}", level=_LEVELS[summary_level(summary)]))
        try:
            # bounded: a --connect sink whose viewer never came up would block forever
            self.rec.flush(timeout_sec=self.flush_timeout_s)
        except Exception as exc:
            self.delivery_error = " ".join(str(exc).split()) or type(exc).__name__
            warnings.warn(f"rerun: the recording was not fully delivered ({exc})",
                          RuntimeWarning, stacklevel=2)
        if self.disconnect_on_end:
            self._disconnect()

    def _disconnect(self) -> None:
        """Disconnect the recording's sinks, at most ``flush_timeout_s`` (s): a file sink
        whose write failed (a full disk) never returns from rerun 0.41's disconnect, so it
        runs in a daemon thread, and a sink that does not close in time is a delivery
        error (the run then reports the file as incomplete)."""
        import threading

        done = threading.Event()

        def close() -> None:
            try:
                self.rec.disconnect()
            finally:
                done.set()

        threading.Thread(target=close, name="rerun-disconnect", daemon=True).start()
        if not done.wait(self.flush_timeout_s):
            self.delivery_error = self.delivery_error or "the recording's sink did not close"
            # rerun's exit handler would wait on the same sink forever: the process could
            # not exit. Every recording of this package flushes and closes in its end().
            rr.unregister_shutdown()

    # -- GP ------------------------------------------------------------------------------
    def _begin_gp(self, gp: GPSnapshot) -> None:
        """Static parts of the GP plots from the first snapshot: mirrors, axes, legends,
        the fields' fixed colour scales and their colour bars."""
        info, rec = self.info, self.rec
        q = np.asarray(gp.grid).shape[1]
        names = info.disturbance_names
        zin = [f"{info.state_names[i]} ({info.state_units[i]})" for i in info.gp_inputs]
        if q == 1:
            for j, name in enumerate(names):
                root = f"gp/{name}"
                rec.log(root, FLIP, static=True)
                zlim, wlim = gp_plot_range(gp, j)
                self._axes(root, zlim, wlim, zin[0], name)
                if j == len(names) - 1:
                    self._legend(root, gp, zlim, wlim)
        elif q == 2:
            vals = [gp.mean] + ([gp.truth] if gp.truth is not None else [gp.mean + gp.beta * gp.sd, gp.mean - gp.beta * gp.sd])
            vlo = float(min(np.min(v) for v in vals))
            vhi = float(max(np.max(v) for v in vals))
            if vhi <= vlo:
                vlo, vhi = vlo - 1.0, vhi + 1.0
            shi = float(np.max(gp.sd)) if np.max(gp.sd) > 0 else 1.0
            self._field_ranges = {"mean": (vlo, vhi), "truth": (vlo, vhi), "sd": (0.0, shi)}
            xlim, ylim, bar = field_frame(gp)
            gx_n, gy_n = gp.grid_shape
            cell = [(xlim[1] - xlim[0]) / gx_n, (ylim[1] - ylim[0]) / gy_n, 1.0]
            keys = ["mean", "sd"] + (["truth"] if gp.truth is not None else [])
            for key in keys:
                for name in names:
                    root = f"gp/{key}" if len(names) == 1 else f"gp/{key}/{name}"
                    rec.log(root, FLIP, static=True)
                    self._axes(root, xlim, ylim, zin[0], zin[1])
                    # one image pixel is one grid cell, in the inputs' units
                    rec.log(f"{root}/image", rr.Transform3D(translation=[xlim[0], ylim[0], 0.0], scale=cell), static=True)
                    lo, hi = self._field_ranges[key]
                    ramp = colormap(np.linspace(lo, hi, 64)[:, None], lo, hi)  # row 0 = lo, drawn at the bottom
                    bh = ylim[1] - ylim[0]
                    rec.log(f"{root}/colorbar", rr.Transform3D(translation=[bar[0], ylim[0], 0.0], scale=[bar[1] - bar[0], bh / 64, 1.0]),
                            static=True)
                    rec.log(f"{root}/colorbar", rr.Image(ramp), static=True)
                    t = nice_ticks(lo, hi, 5)
                    step = t[1] - t[0] if len(t) > 1 else hi - lo
                    ty = ylim[0] + (t - lo) / (hi - lo) * bh
                    w = xlim[1] - xlim[0]
                    rec.log(f"{root}/colorbar_ticks", rr.Points2D(np.stack([np.full(len(t), bar[1] + 0.08 * w), ty], 1),
                                                                  labels=[_tick_text(v, step) for v in t], colors=LABEL_COLOR,
                                                                  radii=rr.Radius.ui_points(0.1), show_labels=True, draw_order=31.0),
                            static=True)
                    rec.log(f"{root}/colorbar_title", rr.Points2D([[bar[1] + 0.05 * w, ylim[1] + 0.06 * bh]], labels=[f"{key} {name}"],
                                                                  colors=LABEL_COLOR, radii=rr.Radius.ui_points(0.1),
                                                                  show_labels=True, draw_order=31.0), static=True)

    def _legend(self, root: str, gp: GPSnapshot, zlim, wlim) -> None:
        """Legend of the 1-D GP plot, right of its frame (:data:`GP_LEGEND_MARGIN`)."""
        rec = self.rec
        dz, dw = zlim[1] - zlim[0], wlim[1] - wlim[0]
        items = [("mean", PALETTE["gp_mean"]), (f"±{gp.beta:g} sd", PALETTE["gp_band"]),
                 ("bound", PALETTE["bound"]), ("truth", PALETTE["truth"]), ("obs.", PALETTE["obs"])]
        x0, x1 = zlim[1] + 0.06 * dz, zlim[1] + 0.14 * dz
        ys = [wlim[1] - (0.04 + 0.1 * i) * dw for i in range(len(items))]
        rec.log(f"{root}/legend/lines", rr.LineStrips2D([[[x0, y], [x1, y]] for y in ys[:-1]], colors=[c for _, c in items[:-1]],
                                                        radii=rr.Radius.ui_points(2.5), draw_order=32.0), static=True)
        rec.log(f"{root}/legend/obs", rr.Points2D([[(x0 + x1) / 2, ys[-1]]], colors=PALETTE["obs"],
                                                  radii=rr.Radius.ui_points(3.0), draw_order=32.0), static=True)
        rec.log(f"{root}/legend/labels", rr.Points2D([[x1 + 0.16 * dz, y] for y in ys], labels=[t for t, _ in items],
                                                     colors=LABEL_COLOR, radii=rr.Radius.ui_points(0.1),
                                                     show_labels=True, draw_order=33.0), static=True)

    def _log_gp(self, gp: GPSnapshot) -> None:
        info, rec = self.info, self.rec
        q = np.asarray(gp.grid).shape[1]
        names = info.disturbance_names
        if q == 1:
            z = np.asarray(gp.grid, float)[:, 0]
            order = np.argsort(z)
            z = z[order]
            for j, name in enumerate(names):
                mu, sd = gp.mean[order, j], gp.sd[order, j]
                up, lo = mu + gp.beta * sd, mu - gp.beta * sd
                root = f"gp/{name}"
                rec.log(f"{root}/mean", rr.LineStrips2D([np.stack([z, mu], 1)], colors=PALETTE["gp_mean"], radii=rr.Radius.ui_points(2.0), draw_order=5.0))
                band = [np.stack([z, up], 1), np.stack([z, lo], 1)]
                rec.log(f"{root}/band", rr.LineStrips2D(band, colors=PALETTE["gp_band"], radii=rr.Radius.ui_points(1.5), draw_order=4.0))
                if gp.truth is not None:
                    rec.log(f"{root}/truth", rr.LineStrips2D([np.stack([z, gp.truth[order, j]], 1)], colors=TRUTH_COLOR, radii=rr.Radius.ui_points(1.5), draw_order=6.0))
                if len(gp.z_obs):
                    rec.log(f"{root}/obs", rr.Points2D(np.stack([gp.z_obs[:, 0], gp.w_obs[:, j]], 1), colors=PALETTE["obs"], radii=rr.Radius.ui_points(3.0), draw_order=8.0))
                if gp.bound_boxes_lo is not None and len(gp.bound_boxes_lo):
                    lo_b = np.stack([gp.bound_boxes_lo[:, 0], gp.bound_w_lo[:, j]], 1)
                    hi_b = np.stack([gp.bound_boxes_hi[:, 0], gp.bound_w_hi[:, j]], 1)
                    m, s = _boxes(lo_b, hi_b, [0, 1])
                    rec.log(f"{root}/bounds", rr.Boxes2D(mins=m, sizes=s, colors=rgba(PALETTE["bound"], 150), radii=rr.Radius.ui_points(0.75), draw_order=7.0))
                else:
                    rec.log(f"{root}/bounds", rr.Clear(recursive=False))
        elif q == 2:
            gx_n, gy_n = gp.grid_shape
            fields = {"mean": gp.mean, "sd": gp.sd}
            if gp.truth is not None:
                fields["truth"] = gp.truth
            if not self._field_ranges:
                self._begin_gp(gp)
            for key, vals in fields.items():
                for j, name in enumerate(names):
                    # image row r = r-th value of the second input: the root's mirror puts
                    # row 0 at the bottom (the pixel scale is logged once, in _begin_gp)
                    img = np.asarray(vals, float)[:, j].reshape(gx_n, gy_n).T
                    root = f"gp/{key}" if len(names) == 1 else f"gp/{key}/{name}"
                    rec.log(f"{root}/image", rr.Image(colormap(img, *self._field_ranges.get(key, (None, None)))))
                    if len(gp.z_obs):
                        rec.log(f"{root}/obs", rr.Points2D(np.asarray(gp.z_obs, float), colors=(255, 255, 255), radii=rr.Radius.ui_points(3.0), draw_order=10.0))
        else:
            raise ValueError(f"GP snapshots with {q} inputs cannot be drawn (only 1 or 2)")


def _info_markdown(info: RunInfo) -> str:
    rows = [f"| state | {n} | {u} |" for n, u in zip(info.state_names, info.state_units)]
    rows += [f"| input | {n} | {u} |" for n, u in zip(info.input_names, info.input_units)]
    return (
        f"# {info.scenario}\n\n{info.system} on the {info.plant} plant; h = {info.h:g} s, horizon D = {info.horizon}, "
        f"{info.substeps} sub-steps, beta = {info.beta:g}.\n\n| | name | unit |\n|---|---|---|\n" + "\n".join(rows) + "\n\n"
        "**Scene:** safe set green, goal yellow, unsafe red; the plan's certified boxes coloured by mode "
        "(goal dark yellow, explore blue, fallback orange), their enclosures lighter, the box predicted for the "
        "next state black; the arrow is the heading (car) or thrust axis (quadrotor).\n\n"
        "**GP:** mean purple, band light purple, certified bounds the plan used teal, truth pink, observations black.\n\n"
        "**Log:** band violations are warnings, unsafe entries errors.\n"
    )
