"""The rerun viewer layout of a run, built in code (:func:`default_blueprint`).

One layout per system, from the run's :class:`~safemm.records.RunInfo`: the car gets the
road seen from above and behind in 3-D, the (X, Y) plane and the (psi, v) tab, and its
ice field as mean / sd / truth maps; the quadrotor gets its vertical plane seen from the
side in 3-D, the (y, z) plane with the (vy, vz) and (theta, omega) tabs, and one plot of
each wind component against its input. The 2-D views look at ``/`` restricted to their
root, so that the root's mirror (:data:`~safemm.logging.rerun_log.FLIP`) applies and the
second axis points up.
"""

from __future__ import annotations

import warnings

import numpy as np
import rerun.blueprint as rrb

from safemm.logging.rerun_log import (
    GP_LEGEND_MARGIN,
    field_frame,
    field_plot_xlim,
    gp_plot_range,
    plane_extent,
    plane_path,
    plot_frame,
)
from safemm.records import GPSnapshot, RunInfo

__all__ = ["default_blueprint", "world_eye", "VIEW_NAMES"]

VIEW_NAMES = {
    "world": "3-D MuJoCo world",
    "world_ode": "3-D world (ODE plant)",
    "timing": "planning time (ms)",
    "cost": "cost",
    "gp_size": "GP size",
    "mode": "mode",
    "checks": "checks (0/1)",
    "band_excess": "band excess",
    "state": "state",
    "input": "input",
}
"""Names of the views that do not depend on the run's state names."""


def _bounds(x_range, y_range) -> rrb.VisualBounds2D:
    # the root's mirror turns data y into -y on screen
    return rrb.VisualBounds2D(x_range=list(x_range), y_range=[-y_range[1], -y_range[0]])


def _only(root: str) -> list[str]:
    return [f"+ /{root}/**"]


def _plane_view(info: RunInfo, plane: tuple[int, int]) -> rrb.Spatial2DView:
    ext = plane_extent(info, plane)
    a, b = (info.state_names[i] for i in plane)
    ua, ub = (info.state_units[i] for i in plane)
    xr, yr = plot_frame((ext.lo[0], ext.hi[0]), (ext.lo[1], ext.hi[1]))
    root = plane_path(info, plane)
    return rrb.Spatial2DView(origin="/", contents=_only(root), name=f"{b} ({ub}) over {a} ({ua})",
                             visual_bounds=_bounds(xr, yr), background=(255, 255, 255))


def world_eye(info: RunInfo) -> rrb.EyeControls3D | None:
    """Camera of the 3-D view: the main plane seen from above and behind (a horizontal
    plane, the car's road) or from its side (a vertical one, the quadrotor's); None when
    the run has no MJCF or its main plane is not two slide joints."""
    from safemm.logging.rerun_world import MujocoWorld

    if not info.mjcf_path:
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            axes = MujocoWorld(info.mjcf_path, info.state_names).plane_axes(tuple(info.plane))
    except (ImportError, ValueError):
        return None
    if axes is None:
        return None
    o, a, b = axes
    ext = plane_extent(info, info.plane)
    c = o + (ext.lo[0] + ext.hi[0]) / 2 * a + (ext.lo[1] + ext.hi[1]) / 2 * b
    d = 0.95 * float(max(ext.hi - ext.lo))
    n = np.cross(a, b)
    up = np.array([0.0, 0.0, 1.0])
    if abs(float(n @ up)) > 0.5:  # horizontal plane: from behind the second axis, above
        eye = c + d * (0.8 * n - 0.6 * b)
    else:  # vertical plane: from its side, a little above
        eye = c + d * (1.0 * n + 0.1 * up)
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=eye.tolist(), look_target=c.tolist(), eye_up=up.tolist())


def _gp_views(info: RunInfo, gp: GPSnapshot | None) -> rrb.Container:
    zname = ", ".join(info.state_names[i] for i in info.gp_inputs)
    if len(info.gp_inputs) == 1:
        views = []
        for j, name in enumerate(info.disturbance_names):
            bounds = None
            if gp is not None:
                zlim, wlim = gp_plot_range(gp, j)
                last = j == len(info.disturbance_names) - 1
                bounds = _bounds(*plot_frame(zlim, wlim, GP_LEGEND_MARGIN if last else 0.0))
            views.append(rrb.Spatial2DView(origin="/", contents=_only(f"gp/{name}"), name=f"GP of {name} over {zname}",
                                           background=(255, 255, 255), visual_bounds=bounds))
        return rrb.Horizontal(*views, name="GP")

    def image(key: str, name: str, label: str) -> rrb.Spatial2DView:
        root = f"gp/{key}" if len(info.disturbance_names) == 1 else f"gp/{key}/{name}"
        bounds = None
        if gp is not None:
            xlim, ylim, _ = field_frame(gp)
            xr, yr = plot_frame(xlim, ylim)
            bounds = _bounds([xr[0], field_plot_xlim(gp)[1]], yr)
        return rrb.Spatial2DView(origin="/", contents=_only(root), name=f"GP {label} of {name} over ({zname})",
                                 background=(255, 255, 255), visual_bounds=bounds)

    # mean beside a tab of sd and truth: two readable maps in the column
    return rrb.Horizontal(
        rrb.Tabs(*[image("mean", n, "mean") for n in info.disturbance_names]) if len(info.disturbance_names) > 1
        else image("mean", info.disturbance_names[0], "mean"),
        rrb.Tabs(*[image(k, n, label) for k, label in (("sd", "sd"), ("truth", "truth")) for n in info.disturbance_names]),
        name="GP",
    )


def _series(info: RunInfo) -> tuple[rrb.Container, rrb.Container]:
    """State / input tabs, and the telemetry split by unit."""
    legend = rrb.PlotLegend(corner=rrb.Corner2D.LeftTop)
    states = rrb.Tabs(
        rrb.TimeSeriesView(origin="series/state", name=VIEW_NAMES["state"], plot_legend=legend),
        rrb.TimeSeriesView(origin="series/input", name=VIEW_NAMES["input"], plot_legend=legend),
        name="time series",
    )
    h_ms = 1e3 * info.h

    def tele(key: str, names: list[str], y_range=None) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin="/", contents=[f"+ /series/telemetry/{n}" for n in names], name=VIEW_NAMES[key],
                                  plot_legend=legend, axis_y=None if y_range is None else rrb.ScalarAxis(range=y_range))

    timing = rrb.TimeSeriesView(origin="series/timing", name=VIEW_NAMES["timing"], plot_legend=legend,
                                axis_y=rrb.ScalarAxis(range=[0.0, 1.25 * h_ms]))
    telemetry = rrb.Horizontal(
        rrb.Tabs(timing, tele("cost", ["cost"]), tele("gp_size", ["gp_size"])),
        rrb.Tabs(tele("checks", ["contained", "band_violation", "return_certified"], [-0.1, 1.25]),
                 tele("mode", ["mode"], [-0.2, 2.4]), tele("band_excess", ["band_excess"])),
        name="telemetry",
    )
    return states, telemetry


def default_blueprint(info: RunInfo, gp: GPSnapshot | None = None) -> rrb.Blueprint:
    """Viewer layout for ``info``'s run.

    Left: the scene plane (tabs for the extra planes) above the 3-D MuJoCo world (when the
    run names its MJCF). Middle: the GP views (one plot per output against the input for a
    1-D input, mean / sd / truth maps for a 2-D input), the state and input series, and the
    telemetry split by unit (planning time in ms with h/2 and h, cost, GP size; the 0/1
    checks, mode, band excess). Right: the camera for MuJoCo plants, and the summary, info
    and log.

    Parameters
    ----------
    info : RunInfo
    gp : GPSnapshot, optional
        The first GP snapshot; it sets the GP plots' bounds (the logger draws their axes
        from the same snapshot), which otherwise fit the data.
    """
    if not isinstance(info, RunInfo):
        raise TypeError(f"info must be a RunInfo, got {type(info).__name__}")
    planes = [tuple(info.plane)] + [tuple(p) for p in info.extra_planes]
    scene = rrb.Tabs(*[_plane_view(info, p) for p in planes], name="planes")
    eye = world_eye(info)
    if info.mjcf_path or info.plant == "ode":  # an ODE plant: safemm.logging.rerun_world.PlaneWorld
        world = rrb.Spatial3DView(origin="world", contents=["+ /world/**", "- /world/hidden/**"], name=VIEW_NAMES["world" if info.mjcf_path else "world_ode"],
                                  background=(255, 255, 255), eye_controls=eye, line_grid=rrb.LineGrid3D(visible=False))
        left = rrb.Vertical(scene, world, row_shares=[1, 1])
    else:
        left = scene
    states, telemetry = _series(info)
    middle = rrb.Vertical(_gp_views(info, gp), states, telemetry, row_shares=[5, 3, 3])
    text = rrb.Tabs(
        rrb.TextDocumentView(origin="summary", name="summary"),
        rrb.TextDocumentView(origin="info", name="info"),
        rrb.TextLogView(origin="log", name="log"),
    )
    if info.plant == "mujoco":
        right = rrb.Vertical(rrb.Spatial2DView(origin="camera", name="camera"), text, row_shares=[1, 1])
    else:
        right = text
    return rrb.Blueprint(
        rrb.Horizontal(left, middle, right, column_shares=[5, 5, 3]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="step", play_state="following"),
    )
