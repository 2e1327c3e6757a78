"""Tests of the rerun views (issue 11): the blueprint per system, the 3-D MuJoCo world
against the MJCF, true signs under the view-level mirror, telemetry split by unit, the
Markdown summary at the last step."""

from __future__ import annotations

import collections
import dataclasses
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import rerun as rr
import rerun.blueprint as rrb

from safemm.logging import RerunLogger, default_blueprint
from safemm.logging.colors import (
    MODE_COLORS,
    PALETTE,
    SIGNAL_COLORS,
    rgba,
    rgba_float,
    signal_color,
)
from safemm.logging.rerun_log import format_value, nice_ticks, summary_markdown
from safemm.logging.rerun_world import GEOM_KINDS, HIDDEN_GROUP, MujocoWorld

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import fake_run, record_fake, rrd_entities, rrd_rows, rrd_verify

MODELS = Path(__file__).resolve().parent.parent / "models"
SCENES = {"car": MODELS / "scene_icy_road.xml", "quadrotor": MODELS / "scene_wind.xml"}
SYSTEMS = tuple(SCENES)

pytestmark = pytest.mark.usefixtures("strict_rerun")

# rerun archetype of each MuJoCo geom type, and the component that holds one row per geom
_ARCHETYPE = {"boxes": "Boxes3D:half_sizes", "planes": "Boxes3D:half_sizes", "ellipsoids": "Ellipsoids3D:half_sizes",
              "capsules": "Capsules3D:lengths", "cylinders": "Cylinders3D:lengths"}


def _views(node) -> list:
    """Every view of a blueprint (containers walked depth first)."""
    if isinstance(node, rrb.Blueprint):
        return [v for part in node.root_container.contents for v in _views(part)] if node.root_container else []
    if isinstance(node, rrb.Container):
        return [v for part in node.contents for v in _views(part)]
    return [node]


def _contents(view) -> list[str]:
    c = view.contents
    return [c] if isinstance(c, str) else list(c)


@pytest.fixture(scope="module", params=SYSTEMS)
def recorded(request, tmp_path_factory):
    system = request.param
    rrd = tmp_path_factory.mktemp(system) / "run.rrd"
    info, gp0, pairs, summary = record_fake(system, 5, rrd, None, frames=True, mjcf_path=str(SCENES[system]))
    return system, info, gp0, pairs, summary, rrd, rrd_entities(rrd)


def test_recording_with_the_world_verifies(recorded):
    *_, rrd, _ = recorded
    rc, out = rrd_verify(rrd)
    assert rc == 0, out


def test_blueprint_holds_the_views_and_their_entities_per_system(recorded):
    system, info, gp0, *_, ents = recorded
    views = _views(default_blueprint(info, gp0))
    by_name = {v.name: v for v in views}
    spatial2d = [v for v in views if isinstance(v, rrb.Spatial2DView) and v.origin == "/"]
    roots = sorted(c[3:-3] for v in spatial2d for c in _contents(v))
    expected = ["scene"] + [f"planes/{info.state_names[a]}_{info.state_names[b]}" for a, b in info.extra_planes]
    expected += [f"gp/{g}" for g in info.disturbance_names] if system == "quadrotor" else ["gp/mean", "gp/sd", "gp/truth"]
    assert roots == sorted(expected)
    for root in roots:  # each 2-D root is mirrored at the view level and has drawn axes
        assert "Transform3D:scale" in ents[root]["columns"], root
        assert "LineStrips2D:strips" in ents[f"{root}/axes/lines"]["columns"], root
        assert "Points2D:labels" in ents[f"{root}/axes/ticks"]["columns"], root
    world = [v for v in views if isinstance(v, rrb.Spatial3DView)]
    assert len(world) == 1 and world[0].origin == "world" and "- /world/hidden/**" in _contents(world[0])
    assert any(e.startswith("world/bodies/") for e in ents) and "world/sets/labels" in ents
    series = {v.name: v for v in views if isinstance(v, rrb.TimeSeriesView)}
    assert set(series) == {"state", "input", "planning time (ms)", "cost", "GP size", "mode", "checks (0/1)", "band excess"}
    for v in series.values():
        for c in _contents(v):
            if c.startswith("+ /series/telemetry/"):
                assert c[3:] in ents, c
    assert series["planning time (ms)"].origin == "series/timing"
    assert "camera" in by_name and "camera" in ents


def test_blueprint_without_mjcf_or_gp_has_no_world_view():
    info, _, _ = fake_run("car", 1)
    views = _views(default_blueprint(info))
    # an ODE run draws its main plane in 3-D (safemm.logging.rerun_world.PlaneWorld)
    assert any(isinstance(v, rrb.Spatial3DView) for v in views)
    assert not any(v.name == "camera" for v in views)
    views = _views(default_blueprint(dataclasses.replace(info, plant="mujoco")))
    assert not any(isinstance(v, rrb.Spatial3DView) for v in views)
    with pytest.raises(TypeError, match="RunInfo"):
        default_blueprint("car")


def _mjcf_geoms(path: Path) -> collections.Counter:
    """(drawn entity kind, hidden) of every geom of the MJCF, read by MuJoCo itself."""
    m = mujoco.MjModel.from_xml_path(str(path))
    return collections.Counter((GEOM_KINDS[int(t)], int(g) >= HIDDEN_GROUP) for t, g in zip(m.geom_type, m.geom_group))


@pytest.mark.parametrize("system", SYSTEMS)
def test_3d_geoms_match_the_mjcf(system, tmp_path):
    rrd = tmp_path / "w.rrd"
    rec = rr.RecordingStream(f"test-world-{system}")
    rec.save(str(rrd))
    world = MujocoWorld(SCENES[system], fake_run(system, 1)[0].state_names)
    world.log_geoms(rec)
    rec.flush()
    rec.disconnect()
    drawn = collections.Counter()
    for ent in rrd_entities(rrd):
        parts = ent.split("/")
        if len(parts) >= 3 and parts[0] == "world" and parts[-1] in _ARCHETYPE:
            (row,) = [r for r in rrd_rows(rrd, ent) if _ARCHETYPE[parts[-1]] in r]
            drawn[(parts[-1], parts[1] == "hidden")] += len(row[_ARCHETYPE[parts[-1]]])
    expected = _mjcf_geoms(SCENES[system])
    assert drawn == expected and sum(drawn.values()) == mujoco.MjModel.from_xml_path(str(SCENES[system])).ngeom


def test_every_geom_type_and_the_body_poses(tmp_path):
    scene = tmp_path / "all.xml"
    scene.write_text(
        '<mujoco><asset><mesh name="tet" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset><worldbody>'
        '<geom type="plane" size="0 0 0.1"/>'
        '<body name="b" pos="0 0 1"><joint name="p" type="slide" axis="1 0 0"/><joint name="q" type="slide" axis="0 1 0"/>'
        '<joint name="r" type="hinge" axis="0 0 1"/>'
        '<geom type="box" size="0.1 0.2 0.3"/><geom type="sphere" size="0.1" pos="0.5 0 0"/>'
        '<geom type="capsule" size="0.1 0.4" euler="90 0 0"/><geom type="ellipsoid" size="0.1 0.2 0.3"/>'
        '<geom type="cylinder" size="0.1 0.2" group="3"/><geom type="mesh" mesh="tet"/></body>'
        '</worldbody></mujoco>\n')
    world = MujocoWorld(scene, ("p", "q", "r", "pdot"))
    ents = world.geom_entities()
    kinds = collections.Counter(e.rsplit("/", 1)[1].split("_")[0] for e in ents for _ in ents[e])
    assert kinds == {"planes": 1, "boxes": 1, "ellipsoids": 2, "capsules": 1, "cylinders": 1, "mesh": 1}
    assert "world/hidden/b/cylinders" in ents and "world/bodies/planes" in ents
    (pos, quat), = world.body_poses(np.array([2.0, -1.0, np.pi / 2, 0.0])).values()
    assert np.allclose(pos, [2.0, -1.0, 1.0]) and np.allclose(np.abs(quat), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    o, a, b = world.plane_axes((0, 1))
    assert np.allclose(o, [0, 0, 1]) and np.allclose(a, [1, 0, 0]) and np.allclose(b, [0, 1, 0])
    assert world.plane_axes((0, 2)) is None  # a hinge is no plane axis
    rrd = tmp_path / "all.rrd"
    rec = rr.RecordingStream("test-all-geoms")
    rec.save(str(rrd))
    world.log_geoms(rec)
    world.log_poses(rec, np.zeros(4))
    rec.flush()
    rec.disconnect()
    rc, out = rrd_verify(rrd)
    assert rc == 0, out
    with pytest.raises(ValueError, match="no MJCF file"):
        MujocoWorld(tmp_path / "missing.xml", ("x",))


def test_bodies_follow_the_state_and_values_keep_their_signs(recorded):
    system, info, _, pairs, _, rrd, _ = recorded
    body = "quadrotor" if system == "quadrotor" else "chassis"
    rows = [r for r in rrd_rows(rrd, f"world/bodies/{body}") if r["step"] is not None and "Transform3D:translation" in r]
    last = pairs[-1][0]
    final = np.asarray([r for r in rows if r["step"] == last.k][-1]["Transform3D:translation"]).reshape(-1)
    a, b = info.plane
    if system == "quadrotor":
        assert np.allclose(final[[1, 2]], last.x_next[[a, b]], atol=1e-5)
    else:
        assert np.allclose(final[[0, 1]], last.x_next[[a, b]], atol=1e-5)
    assert len({r["step"] for r in rows}) == len(pairs)  # posed every step, several times per step
    state = [r for r in rrd_rows(rrd, "scene/state") if r["step"] == last.k][-1]["Points2D:positions"]
    assert np.allclose(state, [last.x_next[[a, b]]], atol=1e-5)  # not negated
    flip = [r for r in rrd_rows(rrd, "scene") if "Transform3D:scale" in r][0]["Transform3D:scale"]
    assert np.allclose(flip, [1.0, -1.0, 1.0])


def test_telemetry_is_split_by_unit(recorded):
    _, info, _, pairs, _, rrd, ents = recorded
    solve = {r["step"]: r["Scalars:scalars"][0] for r in rrd_rows(rrd, "series/timing/solve_ms") if r["step"] is not None}
    assert solve == pytest.approx({rec.k: 1e3 * rec.solve_time_s for rec, _ in pairs})
    for name, v in (("h_ms", 1e3 * info.h), ("h_half_ms", 500 * info.h)):
        vals = [r["Scalars:scalars"][0] for r in rrd_rows(rrd, f"series/timing/{name}") if r["step"] is not None]
        assert len(vals) == len(pairs) and vals == pytest.approx([v] * len(pairs))
    assert "series/telemetry/solve_time_s" not in ents
    colors = {r.get("SeriesLines:colors", [None])[0] for name in info.state_names for r in rrd_rows(rrd, f"series/state/{name}") if r["step"] is None}
    assert len(colors) == len(info.state_names)  # one colour per signal, no clash


def test_summary_is_markdown_at_the_last_step(recorded):
    _, _, _, pairs, summary, rrd, _ = recorded
    rows = [r for r in rrd_rows(rrd, "summary") if "TextDocument:text" in r]
    assert rows[0]["step"] == 0 and "in progress" in rows[0]["TextDocument:text"][0]
    text = rows[-1]["TextDocument:text"][0]
    assert rows[-1]["step"] == pairs[-1][0].k + 1 and text.startswith("# Run summary") and "| steps |" in text
    ended = [r for r in rrd_rows(rrd, "log/events") if "run ended" in r.get("TextLog:text", [""])[0]]
    assert len(ended) == 1 and ended[0]["step"] == pairs[-1][0].k + 1 and "{" not in ended[0]["TextLog:text"][0]
    assert summary_markdown({"x": 0.123456789, "safe": False}).count("0.1235") == 1
    assert format_value({"a": 1.0 / 3, "b": [2.0, float("nan")]}) == "a 0.3333, b (2, nan)"


def test_nice_ticks_are_round_and_inside():
    for lo, hi in ((-6.6, 6.6), (0.0, 0.17), (-2.5, 11.5), (3.0, 3.001)):
        t = nice_ticks(lo, hi)
        assert lo - 1e-12 <= t.min() and t.max() <= hi + 1e-12 and 3 <= len(t) <= 12
        step = np.diff(t)
        assert np.allclose(step, step[0])
        mantissa = step[0] / 10 ** np.floor(np.log10(step[0]))
        assert any(np.isclose(mantissa, m) for m in (1, 2, 2.5, 5))
    with pytest.raises(ValueError, match="finite range"):
        nice_ticks(1.0, 1.0)


def test_one_colour_scheme():
    assert MODE_COLORS["explore"] == PALETTE["plan_explore"] and len(set(MODE_COLORS.values())) == 3
    for names in (("X", "Y", "psi", "v", "a", "delta"), ("y", "vy", "z", "vz", "theta", "omega", "u1", "u2")):
        assert len({SIGNAL_COLORS[n] for n in names}) == len(names)
    assert signal_color("w", 11) == signal_color("w", 1) != signal_color("w", 2)
    assert rgba((1, 2, 3), 4) == (1, 2, 3, 4) and rgba_float((255, 0, 0)) == (1.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="alpha"):
        rgba((1, 2, 3), 300)


def test_bad_mjcf_warns_and_draws_no_world(tmp_path):
    info, gp0, it = fake_run("quadrotor", 1, mjcf_path=str(tmp_path / "gone.xml"))
    rec = rr.RecordingStream("test-bad-mjcf")
    rec.save(str(tmp_path / "b.rrd"))
    lg = RerunLogger(rec)
    with pytest.warns(RuntimeWarning, match="no 3-D view"):
        lg.begin(info, gp0)
    assert lg.world is None
    for r, g in it:
        lg.log_step(r, g)
    lg.end({})
    assert not any(e.startswith("world") for e in rrd_entities(tmp_path / "b.rrd"))
