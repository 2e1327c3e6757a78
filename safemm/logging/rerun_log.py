"""Log a closed-loop run to rerun (:class:`RerunLogger`).

Library code never calls ``rr.init``: the caller owns the :class:`rerun.RecordingStream`
(see :func:`safemm.logging.start_rerun` for the command-line helper).

Entity tree (``<plane>`` is e.g. ``X_Y`` or ``psi_v``)::

    scene/                   main plane (RunInfo.plane); planes/<plane>/ for the extra ones
        safe, goal, unsafe   static boxes (unsafe only where its projection is bounded)
        tube                 the plan's boxes at every sub-step end, coloured and labelled
                             by mode (cleared when the plan in force has none)
        enclosures           certified enclosures of the sub-steps (lighter)
        predicted            box predicted for the next state (cleared when there is
                             none; labelled with the mode when no tube is drawn)
        path                 the plant's trajectory so far: the open piece (at most
                             RerunLogger.PATH_PIECE_STEPS steps, re-logged each step)
        path/<j>             closed pieces, logged once each (the .rrd grows linearly)
        state                the plant's current state
    gp/<output>/...          1-D input: mean, band, bounds, truth, obs against the input
    gp/mean|sd|truth/...     2-D input: images over the grid with the observations
    series/state|input|telemetry/<name>   scalars
    camera                   MuJoCo frames (JPEG)
    log/events, log/mode     text logs (:mod:`safemm.logging.events`: band violations
                             warn, unsafe entries are errors)

2-D views in rerun are y-down; every 2-D position is logged with its *second coordinate
negated* so that "up" is up in the viewer (image views keep pixel coordinates with the
largest second input at the top).

Time lines: ``step`` (the step index ``k``) and ``time`` (seconds). Step ``k``'s plan,
boxes and telemetry are logged at ``step = k``; the GP after the step's update, which is
the one the next plan uses, at ``step = k + 1``.
"""

from __future__ import annotations

import warnings

import numpy as np
import rerun as rr

from safemm.box import Box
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
           "drawable_corners"]

MODE_COLORS = {"goal": (40, 170, 70), "explore": (50, 110, 230), "fallback": (245, 140, 20)}
"""RGB of each mode (goal green, explore blue, fallback orange)."""

SAFE_COLOR = (150, 150, 150)
GOAL_BOX_COLOR = (0, 190, 150)
UNSAFE_COLOR = (220, 40, 40)
PATH_COLOR = (30, 30, 30)
TRUTH_COLOR = (200, 30, 200)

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


def finite_for_drawing(a: np.ndarray, extent: Box) -> np.ndarray:
    """``a`` (shape ``(..., 2)``) with its infinite entries moved to ``extent``'s border
    (drawing only; finite entries are unchanged)."""
    return np.where(np.isfinite(a), a, np.clip(a, extent.lo, extent.hi))


def _flip(p: np.ndarray) -> np.ndarray:
    """Negate the second coordinate (rerun 2-D views are y-down)."""
    q = np.array(p, dtype=float, copy=True)
    q[..., 1] = -q[..., 1]
    return q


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
    """``mins, sizes`` of the drawable boxes ``[lo, hi]`` on ``dims``, y flipped
    (:func:`drawable_corners`: None gives no box, NaN boxes are left out, infinite corners
    are drawn at ``extent``'s border, finite corners are kept as they are)."""
    lo2, hi2 = drawable_corners(lo, hi, dims, extent)
    mins = np.stack([lo2[:, 0], -hi2[:, 1]], axis=1)
    return mins, hi2 - lo2


def _rgba(rgb: tuple[int, int, int], alpha: int) -> tuple[int, int, int, int]:
    return (rgb[0], rgb[1], rgb[2], alpha)


_LEVELS = {INFO: rr.TextLogLevel.INFO, WARNING: rr.TextLogLevel.WARN, ERROR: rr.TextLogLevel.ERROR}

TELEMETRY_LABELS = {
    "mode": f"mode ({', '.join(f'{i}={m}' for i, m in enumerate(MODES))})",
    "solve_time_s": "planning time (s)",
    "step_time_s": "step time (s)",
    "contained": "next state in predicted box (0/1)",
    "gp_size": "GP observations",
    "cost": "cost",
    "band_violation": "observation outside the GP band (0/1)",
    "band_excess": "largest distance outside the GP band",
    "return_certified": "plan ends in a certified return set (0/1)",
}
"""Series under ``series/telemetry`` and their legends."""


def telemetry_scalars(record: StepRecord) -> dict[str, float]:
    """The finite telemetry values of a step (``return_certified`` only when checked,
    ``band_excess`` only when there was an observation)."""
    out = {
        "mode": float(MODES.index(record.mode)),
        "solve_time_s": float(record.solve_time_s),
        "step_time_s": float(record.step_time_s),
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
    """

    def __init__(self, recording: rr.RecordingStream, frames: bool = True, disconnect_on_end: bool = True,
                 flush_timeout_s: float = 5.0) -> None:
        if not isinstance(recording, rr.RecordingStream):
            raise TypeError(f"recording must be a rerun.RecordingStream, got {type(recording).__name__}")
        self.rec = recording
        self.frames = bool(frames)
        self.disconnect_on_end = bool(disconnect_on_end)
        self.flush_timeout_s = float(flush_timeout_s)
        self.info: RunInfo | None = None
        self._paths: dict[tuple[int, int], list[np.ndarray]] = {}  # the open piece's segments
        self._path_steps = 0  # steps in the open piece of the path
        self._path_pieces = 0  # closed pieces logged so far
        self._extents: dict[tuple[int, int], Box] = {}
        self._mode: str | None = None
        self._last_time: tuple[int, float] | None = None  # (step, t) after the last step
        self._ended = False

    PATH_PIECE_STEPS = 20
    """Steps per closed piece of the drawn path (see :meth:`_log_path`)."""

    # -- helpers ---------------------------------------------------------------------------
    def _log_path(self, plane, root: str, seg: np.ndarray, closing: bool) -> None:
        """Draw the path with a size per step bounded in the length of the run.

        Re-logging the whole path every step made the ``.rrd`` grow quadratically. The
        path is drawn in pieces of :attr:`PATH_PIECE_STEPS` steps: ``<root>/path`` holds
        the open piece (re-logged each step, at most that many steps long); when it is
        full it is logged once to ``<root>/path/<j>``, where it stays, ``<root>/path`` is
        cleared and the next piece starts at its last point. At every step of the time
        line the pieces together draw the whole path so far.
        """
        pts = self._paths[plane]
        pts.append(seg)
        xy = np.vstack(pts)
        strip = rr.LineStrips2D([_flip(xy)], colors=PATH_COLOR, radii=rr.Radius.ui_points(2.0), draw_order=15.0)
        if closing:
            self.rec.log(f"{root}/path/{self._path_pieces}", strip)
            self.rec.log(f"{root}/path", rr.Clear(recursive=False))
            self._paths[plane] = [xy[-1:]]
        else:
            self.rec.log(f"{root}/path", strip)

    def _planes(self) -> list[tuple[int, int]]:
        info = self.info
        return [tuple(info.plane)] + [tuple(p) for p in info.extra_planes]

    def _time(self, step: int, t: float) -> None:
        self.rec.set_time("step", sequence=int(step))
        self.rec.set_time("time", duration=float(t))

    # -- RunLogger -------------------------------------------------------------------------
    def begin(self, info: RunInfo, gp: GPSnapshot | None) -> None:
        """Log the static scene, the series styles, the start state and the first GP."""
        if not isinstance(info, RunInfo):
            raise TypeError(f"info must be a RunInfo, got {type(info).__name__}")
        self.info = info
        rec = self.rec
        self._path_steps = self._path_pieces = 0
        for plane in self._planes():
            dims, root, ext = list(plane), plane_path(info, plane), plane_extent(info, plane)
            m, s = _boxes(info.safe.lo, info.safe.hi, dims, ext)
            rec.log(f"{root}/safe", rr.Boxes2D(mins=m, sizes=s, colors=SAFE_COLOR, draw_order=1.0), static=True)
            m, s = _boxes(info.goal.lo, info.goal.hi, dims, ext)
            rec.log(f"{root}/goal", rr.Boxes2D(mins=m, sizes=s, colors=GOAL_BOX_COLOR, labels="goal", draw_order=2.0), static=True)
            drawn = [b for b in info.unsafe if np.any(np.isfinite(b.lo[dims]) | np.isfinite(b.hi[dims]))]
            if drawn:
                m, s = _boxes(np.array([b.lo for b in drawn]), np.array([b.hi for b in drawn]), dims, ext)
                rec.log(f"{root}/unsafe", rr.Boxes2D(mins=m, sizes=s, colors=UNSAFE_COLOR, radii=rr.Radius.ui_points(2.5), draw_order=3.0), static=True)
            self._paths[plane] = [np.asarray(info.x0, float)[dims][None]]
            self._extents[plane] = ext
        for group, names, units in (("state", info.state_names, info.state_units), ("input", info.input_names, info.input_units)):
            for name, unit in zip(names, units):
                rec.log(f"series/{group}/{name}", rr.SeriesLines(names=f"{name} ({unit})"), static=True)
        for name, label in TELEMETRY_LABELS.items():
            rec.log(f"series/telemetry/{name}", rr.SeriesLines(names=label), static=True)
        rec.log("info", rr.TextDocument(_info_markdown(info), media_type=rr.MediaType.MARKDOWN), static=True)
        self._time(0, 0.0)
        for name, v in zip(info.state_names, np.asarray(info.x0, float)):
            rec.log(f"series/state/{name}", rr.Scalars(float(v)))
        for plane in self._planes():
            p = _flip(np.asarray(info.x0, float)[list(plane)][None])
            rec.log(f"{plane_path(info, plane)}/state", rr.Points2D(p, colors=PATH_COLOR, radii=rr.Radius.ui_points(6.0), draw_order=20.0))
        rec.log("log/events", rr.TextLog(f"run {info.scenario} started ({info.system}, {info.plant} plant)", level=rr.TextLogLevel.INFO))
        if gp is not None:
            self._log_gp(gp)

    def log_step(self, record: StepRecord, gp: GPSnapshot | None) -> None:
        """Log step ``k``: plan boxes, path, series, events, frame; then the updated GP."""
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
                rec.log(f"{root}/tube", rr.Boxes2D(mins=m, sizes=s, colors=_rgba(color, 255), labels=label,
                                                   radii=rr.Radius.ui_points(1.0), draw_order=12.0))
            else:
                rec.log(f"{root}/tube", rr.Clear(recursive=False))
            m, s = _boxes(record.enc_lo, record.enc_hi, dims, ext)
            if len(m):
                rec.log(f"{root}/enclosures", rr.Boxes2D(mins=m, sizes=s, colors=_rgba(color, 70), radii=rr.Radius.ui_points(0.75), draw_order=11.0))
            else:
                rec.log(f"{root}/enclosures", rr.Clear(recursive=False))
            m, s = _boxes(record.predicted_lo, record.predicted_hi, dims, ext)
            if len(m):
                # with no tube drawn, the predicted box is what shows the mode (fallback)
                rec.log(f"{root}/predicted", rr.Boxes2D(mins=m, sizes=s, colors=(0, 0, 0), labels=None if tube_drawn else label,
                                                        radii=rr.Radius.ui_points(2.0), draw_order=13.0))
            else:
                rec.log(f"{root}/predicted", rr.Clear(recursive=False))
            self._log_path(plane, root, np.asarray(record.plant_path, float)[:, dims], closing)
            rec.log(f"{root}/state", rr.Points2D(_flip(np.asarray(record.x_next, float)[dims][None]), colors=_rgba(color, 255), radii=rr.Radius.ui_points(6.0), draw_order=20.0))
        if closing:
            self._path_pieces += 1
            self._path_steps = 0
        for name, v in zip(info.state_names, np.asarray(record.x, float)):
            rec.log(f"series/state/{name}", rr.Scalars(float(v)))
        for name, v in zip(info.input_names, np.asarray(record.u, float)):
            rec.log(f"series/input/{name}", rr.Scalars(float(v)))
        for name, v in telemetry_scalars(record).items():
            rec.log(f"series/telemetry/{name}", rr.Scalars(v))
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
        """Log the summary as a text document, flush and (by default) disconnect the
        recording; idempotent."""
        if self._ended:
            return
        self._ended = True
        if self._last_time is not None:  # after the last state, also when frames came later
            self._time(*self._last_time)
        lines = "\n".join(f"- **{k}**: {v}" for k, v in summary.items())
        head = "# Run summary\n\n"
        if not summary_safe(summary):
            head += "**UNSAFE: the plant entered an unsafe box.**\n\n"
        self.rec.log("summary", rr.TextDocument(f"{head}{lines}\n", media_type=rr.MediaType.MARKDOWN), static=True)
        prefix = "" if summary_safe(summary) else "UNSAFE: "
        self.rec.log("log/events", rr.TextLog(f"{prefix}run ended: {summary}", level=_LEVELS[summary_level(summary)]))
        try:
            # bounded: a --connect sink whose viewer never came up would block forever
            self.rec.flush(timeout_sec=self.flush_timeout_s)
        except Exception as exc:
            warnings.warn(f"rerun: the recording was not fully delivered ({exc})",
                          RuntimeWarning, stacklevel=2)
        if self.disconnect_on_end:
            self.rec.disconnect()

    # -- GP ------------------------------------------------------------------------------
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
                rec.log(f"{root}/mean", rr.LineStrips2D([_flip(np.stack([z, mu], 1))], colors=(30, 90, 200), radii=rr.Radius.ui_points(2.0), draw_order=5.0))
                band = [_flip(np.stack([z, up], 1)), _flip(np.stack([z, lo], 1))]
                rec.log(f"{root}/band", rr.LineStrips2D(band, colors=(120, 160, 230), radii=rr.Radius.ui_points(1.0), draw_order=4.0))
                if gp.truth is not None:
                    rec.log(f"{root}/truth", rr.LineStrips2D([_flip(np.stack([z, gp.truth[order, j]], 1))], colors=TRUTH_COLOR, radii=rr.Radius.ui_points(1.5), draw_order=6.0))
                if len(gp.z_obs):
                    rec.log(f"{root}/obs", rr.Points2D(_flip(np.stack([gp.z_obs[:, 0], gp.w_obs[:, j]], 1)), colors=(0, 0, 0), radii=rr.Radius.ui_points(4.0), draw_order=8.0))
                if gp.bound_boxes_lo is not None and len(gp.bound_boxes_lo):
                    lo_b = np.stack([gp.bound_boxes_lo[:, 0], gp.bound_w_lo[:, j]], 1)
                    hi_b = np.stack([gp.bound_boxes_hi[:, 0], gp.bound_w_hi[:, j]], 1)
                    m, s = _boxes(lo_b, hi_b, [0, 1])
                    rec.log(f"{root}/bounds", rr.Boxes2D(mins=m, sizes=s, colors=(245, 140, 20, 110), radii=rr.Radius.ui_points(0.75), draw_order=7.0))
                else:
                    rec.log(f"{root}/bounds", rr.Clear(recursive=False))
        elif q == 2:
            gx_n, gy_n = gp.grid_shape
            grid = np.asarray(gp.grid, float).reshape(gx_n, gy_n, 2)
            gx, gy = grid[:, 0, 0], grid[0, :, 1]
            dx = (gx[-1] - gx[0]) / max(gx_n - 1, 1)
            dy = (gy[-1] - gy[0]) / max(gy_n - 1, 1)

            def to_pixel(zz: np.ndarray) -> np.ndarray:
                # image column = first input, row 0 = largest second input
                return np.stack([(zz[:, 0] - gx[0]) / dx + 0.5, (gy[-1] - zz[:, 1]) / dy + 0.5], 1)

            fields = {"mean": gp.mean, "sd": gp.sd}
            if gp.truth is not None:
                fields["truth"] = gp.truth
            vlo = float(min(np.min(gp.mean), np.min(gp.truth) if gp.truth is not None else np.inf))
            vhi = float(max(np.max(gp.mean), np.max(gp.truth) if gp.truth is not None else -np.inf))
            for key, vals in fields.items():
                for j, name in enumerate(names):
                    img = np.asarray(vals, float)[:, j].reshape(gx_n, gy_n).T[::-1]
                    rng = (None, None) if key == "sd" else (vlo, vhi)
                    root = f"gp/{key}" if len(names) == 1 else f"gp/{key}/{name}"
                    rec.log(f"{root}/image", rr.Image(colormap(img, *rng)))
                    if len(gp.z_obs):
                        rec.log(f"{root}/obs", rr.Points2D(to_pixel(np.asarray(gp.z_obs, float)), colors=(255, 255, 255), radii=rr.Radius.ui_points(3.0), draw_order=10.0))
                    lo_txt = np.min(vals[:, j]) if rng[0] is None else rng[0]
                    hi_txt = np.max(vals[:, j]) if rng[1] is None else rng[1]
                    rec.log(f"{root}/range", rr.TextDocument(f"{key} {name}: colour scale [{lo_txt:.3g}, {hi_txt:.3g}] over "
                                                       f"{info.state_names[info.gp_inputs[0]]} in [{gx[0]:g}, {gx[-1]:g}], "
                                                       f"{info.state_names[info.gp_inputs[1]]} in [{gy[0]:g}, {gy[-1]:g}]"))
        else:
            raise ValueError(f"GP snapshots with {q} inputs cannot be drawn (only 1 or 2)")


def _info_markdown(info: RunInfo) -> str:
    states = ", ".join(f"{n} ({u})" for n, u in zip(info.state_names, info.state_units))
    inputs = ", ".join(f"{n} ({u})" for n, u in zip(info.input_names, info.input_units))
    return (
        f"# {info.scenario}\n\n- system: {info.system}, plant: {info.plant}\n- state: {states}\n- input: {inputs}\n"
        f"- h = {info.h:g} s, horizon D = {info.horizon}, {info.substeps} sub-steps\n- beta = {info.beta:g}\n\n"
        "2-D views: second coordinate drawn upwards (logged negated). Boxes: plan tube coloured by mode "
        "(goal green, explore blue, fallback orange), certified enclosures lighter, predicted next box black. "
        "Log: band violations are warnings, unsafe entries errors.\n"
    )
