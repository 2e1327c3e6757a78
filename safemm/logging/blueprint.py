"""The rerun viewer layout of a run, built in code (:func:`default_blueprint`)."""

from __future__ import annotations

import rerun.blueprint as rrb

from safemm.logging.rerun_log import plane_extent, plane_path
from safemm.records import RunInfo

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


def default_blueprint(info: RunInfo) -> rrb.Blueprint:
    """Viewer layout for ``info``'s run.

    Left: the scene plane (large) with tabs for the extra planes, the info text and the
    text log. Right: the GP views (one plot per output against the input for a 1-D input,
    mean / sd / truth images for a 2-D input), the time series (state, input, telemetry
    tabs) and the camera for MuJoCo plants.

    Parameters
    ----------
    info : RunInfo
    """
    if not isinstance(info, RunInfo):
        raise TypeError(f"info must be a RunInfo, got {type(info).__name__}")
    planes = [tuple(info.plane)] + [tuple(p) for p in info.extra_planes]
    scene = rrb.Tabs(*[_plane_view(info, p) for p in planes], name="planes")
    zname = ", ".join(info.state_names[i] for i in info.gp_inputs)
    if len(info.gp_inputs) == 1:
        gp_views = [
            rrb.Spatial2DView(origin=f"gp/{name}", name=f"{name} over {zname}: mean, ±beta sd, bounds, truth, obs",
                              background=(255, 255, 255))
            for name in info.disturbance_names
        ]
    else:
        keys = ("mean", "sd", "truth")
        if len(info.disturbance_names) == 1:
            roots = [(f"gp/{k}", f"GP {k} of {info.disturbance_names[0]} over ({zname})") for k in keys]
        else:
            roots = [(f"gp/{k}/{n}", f"GP {k} of {n} over ({zname})") for k in keys for n in info.disturbance_names]
        gp_views = [rrb.Spatial2DView(origin=r, name=label) for r, label in roots]
    gp = rrb.Vertical(*gp_views, name="GP") if len(info.gp_inputs) == 1 else rrb.Horizontal(*gp_views, name="GP")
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
    right_parts = [gp, series]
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
