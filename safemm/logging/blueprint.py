"""The rerun viewer layout of a run, built in code (:func:`default_blueprint`)."""

from __future__ import annotations

import numpy as np
import rerun.blueprint as rrb

from safemm.logging.rerun_log import plane_extent, plane_path
from safemm.records import GPSnapshot, RunInfo

__all__ = ["default_blueprint"]


def _plane_view(info: RunInfo, plane: tuple[int, int]) -> rrb.Spatial2DView:
    ext = plane_extent(info, plane)
    a, b = (info.state_names[i] for i in plane)
    ua, ub = (info.state_units[i] for i in plane)
    # the second coordinate is logged negated (rerun 2-D views are y-down)
    bounds = rrb.VisualBounds2D(x_range=[ext.lo[0], ext.hi[0]], y_range=[-ext.hi[1], -ext.lo[1]])
    return rrb.Spatial2DView(
        origin=plane_path(info, plane),
        name=f"{b} ({ub}) over {a} ({ua})",
        visual_bounds=bounds,
        background=(255, 255, 255),
    )


def _gp_bounds(gp: GPSnapshot, j: int) -> rrb.VisualBounds2D:
    """Bounds of the 1-D GP plot of output ``j``: the grid by the band, truth and data."""
    z = np.asarray(gp.grid, float)[:, 0]
    vals = [gp.mean[:, j] + gp.beta * gp.sd[:, j], gp.mean[:, j] - gp.beta * gp.sd[:, j]]
    if gp.truth is not None:
        vals.append(gp.truth[:, j])
    if len(gp.w_obs):
        vals.append(gp.w_obs[:, j])
    v = np.concatenate(vals)
    v = v[np.isfinite(v)]
    lo, hi = (float(v.min()), float(v.max())) if v.size else (-1.0, 1.0)
    pad_v = 0.1 * (hi - lo) if hi > lo else 1.0
    pad_z = 0.03 * (z.max() - z.min()) if z.max() > z.min() else 1.0
    # the second coordinate is logged negated (rerun 2-D views are y-down)
    return rrb.VisualBounds2D(x_range=[z.min() - pad_z, z.max() + pad_z], y_range=[-(hi + pad_v), -(lo - pad_v)])


def default_blueprint(info: RunInfo, gp: GPSnapshot | None = None) -> rrb.Blueprint:
    """Viewer layout for ``info``'s run.

    Left: the scene plane (large) with tabs for the extra planes, the info text and the
    text log. Right: the GP views (one plot per output against the input for a 1-D input,
    mean / sd / truth images for a 2-D input), the time series (state, input, telemetry
    tabs) and the camera for MuJoCo plants.

    Parameters
    ----------
    info : RunInfo
    gp : GPSnapshot, optional
        The first GP snapshot; for a 1-D input it sets the GP plots' bounds (grid range by
        the band's range), which otherwise fit the data.
    """
    if not isinstance(info, RunInfo):
        raise TypeError(f"info must be a RunInfo, got {type(info).__name__}")
    planes = [tuple(info.plane)] + [tuple(p) for p in info.extra_planes]
    scene = rrb.Tabs(*[_plane_view(info, p) for p in planes], name="planes")
    zname = ", ".join(info.state_names[i] for i in info.gp_inputs)
    if len(info.gp_inputs) == 1:
        gp_views = [
            rrb.Spatial2DView(origin=f"gp/{name}", name=f"{name} over {zname}: mean, ±beta sd, bounds, truth, obs",
                              background=(255, 255, 255), visual_bounds=None if gp is None else _gp_bounds(gp, j))
            for j, name in enumerate(info.disturbance_names)
        ]
    else:
        def image(key: str, name: str, label: str) -> rrb.Spatial2DView:
            root = f"gp/{key}" if len(info.disturbance_names) == 1 else f"gp/{key}/{name}"
            return rrb.Spatial2DView(origin=root, name=f"GP {label} of {name} over ({zname})")

        # mean beside a tab of sd and truth: two readable images in the column
        gp_views = [
            rrb.Tabs(*[image("mean", n, "mean") for n in info.disturbance_names]) if len(info.disturbance_names) > 1
            else image("mean", info.disturbance_names[0], "mean"),
            rrb.Tabs(*[image(k, n, label) for k, label in (("sd", "sd"), ("truth", "truth")) for n in info.disturbance_names]),
        ]
    gp_view = rrb.Horizontal(*gp_views, name="GP")
    series = rrb.Tabs(
        rrb.TimeSeriesView(origin="series/state", name="state"),
        rrb.TimeSeriesView(origin="series/input", name="input"),
        rrb.TimeSeriesView(origin="series/telemetry", name="telemetry"),
        name="time series",
    )
    bottom_left = rrb.Tabs(
        rrb.TextLogView(origin="log", name="log"),
        rrb.TextDocumentView(origin="info", name="info"),
        rrb.TextDocumentView(origin="summary", name="summary"),
    )
    left = rrb.Vertical(scene, bottom_left, row_shares=[3, 1])
    right_parts = [gp_view, series]
    shares = [1, 1]
    if info.plant == "mujoco":
        right_parts.append(rrb.Spatial2DView(origin="camera", name="camera"))
        shares = [1, 1, 1]
    right = rrb.Vertical(*right_parts, row_shares=shares)
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="step", play_state="following"),
    )
