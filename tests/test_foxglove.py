"""Foxglove views of a run (issue 11): the MuJoCo world as SceneUpdate geoms posed by the
state, the certified boxes in it, labels and heading, the GP as plottable arrays and
grids, a layout per system installed with the package, and the live WebSocket server."""

from __future__ import annotations

import asyncio
import io
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from safemm.logging import McapLogger
from safemm.logging.foxglove_layout import SYSTEMS, foxglove_layout, layout_path
from safemm.logging.mcap_log import TOPICS, gp_plot_message

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import fake_run, record_fake

ROOT = Path(__file__).resolve().parent.parent
SCENES = {"car": ROOT / "models" / "scene_icy_road.xml", "quadrotor": ROOT / "models" / "scene_wind.xml"}

ALL_TYPES = """<mujoco model="every geom type">
  <asset>
    <mesh name="tet" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" rgba="0.5 0.5 0.5 1"/>
    <geom name="tile" type="plane" size="2 3 1" pos="0 0 0.01"/>
    <body name="mover" pos="1 2 3" euler="0.3 0.2 0.1">
      <joint name="X" type="slide" axis="1 0 0"/>
      <geom name="b" type="box" size="0.1 0.2 0.3" pos="0.5 0 0" rgba="1 0 0 1"/>
      <geom name="s" type="sphere" size="0.25"/>
      <geom name="e" type="ellipsoid" size="0.1 0.2 0.3"/>
      <geom name="c" type="cylinder" size="0.15 0.4" euler="1.5708 0 0"/>
      <geom name="k" type="capsule" size="0.05 0.3" pos="0 0.5 0" euler="0 1.5708 0"/>
      <geom name="m" type="mesh" mesh="tet"/>
      <geom name="hidden" type="box" size="1 1 1" group="3"/>
    </body>
  </worldbody>
</mujoco>
"""


# -- reading Foxglove protobuf messages back -----------------------------------------------


def _messages(source, topics):
    """``[(topic, log_time, decoded message)]`` of ``topics`` (protobuf decoded with the
    schema stored in the file, JSON parsed)."""
    reader = make_reader(source)
    classes, out = {}, []
    for schema, channel, msg in reader.iter_messages(topics=topics):
        if schema.encoding == "jsonschema":
            out.append((channel.topic, msg.log_time, json.loads(msg.data)))
            continue
        if schema.id not in classes:
            pool = descriptor_pool.DescriptorPool()
            for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                pool.Add(f)
            classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        out.append((channel.topic, msg.log_time, classes[schema.id].FromString(msg.data)))
    return out


def _record(system, steps, mjcf, **kw):
    buf = io.BytesIO()
    info, gp0, pairs, _ = record_fake(system, steps, None, buf, mjcf_path=str(mjcf), **kw)
    buf.seek(0)
    return info, gp0, pairs, buf


def _quat_apply(q, v):
    """Rotate ``v`` by the protobuf quaternion ``q``."""
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, float), np.array([q.w, q.x, q.y, q.z]))
    return out


def _xyz(v):
    return np.array([v.x, v.y, v.z])


# -- the MuJoCo world ------------------------------------------------------------------------


def _expected_primitives(model, i):
    """Primitive kind -> list of (size, position) that geom ``i`` must become, from the
    MJCF alone (MuJoCo's own numbers)."""
    t, s, p = int(model.geom_type[i]), np.array(model.geom_size[i]), np.array(model.geom_pos[i])
    T = mujoco.mjtGeom
    if t == T.mjGEOM_BOX:
        return {"cubes": [(2 * s, p)]}
    if t == T.mjGEOM_SPHERE:
        return {"spheres": [(np.full(3, 2 * s[0]), p)]}
    if t == T.mjGEOM_ELLIPSOID:
        return {"spheres": [(2 * s, p)]}
    if t == T.mjGEOM_CYLINDER:
        return {"cylinders": [(np.array([2 * s[0], 2 * s[0], 2 * s[1]]), p)]}
    if t == T.mjGEOM_CAPSULE:
        axis = np.zeros(3)
        mujoco.mju_rotVecQuat(axis, np.array([0.0, 0.0, s[1]]), model.geom_quat[i])
        d = np.full(3, 2 * s[0])
        return {"cylinders": [(np.array([2 * s[0], 2 * s[0], 2 * s[1]]), p)], "spheres": [(d, p + axis), (d, p - axis)]}
    if t == T.mjGEOM_PLANE:
        return {"triangles": [(6, p)]}
    if t == T.mjGEOM_MESH:
        return {"triangles": [(3 * int(model.mesh_facenum[model.geom_dataid[i]]), p)]}
    raise AssertionError(f"unexpected geom type {t}")


def _check_scene_matches_model(buf, mjcf):
    model = mujoco.MjModel.from_xml_path(str(mjcf))
    got = {}
    for topic, _, msg in _messages(buf, [TOPICS["mujoco"], TOPICS["mujoco_hidden"]]):
        for ent in msg.entities:
            assert ent.frame_locked, ent.id
            got[ent.id] = (topic, ent)
    names = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i): i for i in range(model.ngeom)}
    seen = []
    for topic, ent in got.values():
        geoms = dict((kv.key, kv.value) for kv in ent.metadata)["geoms"].split(",")
        cursor = {"cubes": 0, "spheres": 0, "cylinders": 0, "triangles": 0}
        for gname in geoms:
            i = names[gname]
            seen.append(i)
            body = int(model.geom_bodyid[i])
            frame = "world" if body == 0 else "mj/" + mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body)
            assert ent.frame_id == frame, gname
            assert (topic == TOPICS["mujoco_hidden"]) == (model.geom_group[i] > 2), gname
            for kind, expected in _expected_primitives(model, i).items():
                for size, pos in expected:
                    prim = getattr(ent, kind)[cursor[kind]]
                    cursor[kind] += 1
                    np.testing.assert_allclose(_xyz(prim.pose.position), pos, atol=1e-9, err_msg=gname)
                    if kind == "triangles":
                        assert len(prim.points) == size, gname
                    else:
                        np.testing.assert_allclose(_xyz(prim.size), size, rtol=1e-12, err_msg=gname)
                    rgba = model.mat_rgba[model.geom_matid[i]] if model.geom_matid[i] >= 0 else model.geom_rgba[i]
                    np.testing.assert_allclose([prim.color.r, prim.color.g, prim.color.b, prim.color.a], rgba, rtol=1e-6)
        assert cursor == {k: len(getattr(ent, k)) for k in cursor}, ent.id  # nothing left over
    assert sorted(seen) == list(range(model.ngeom))  # every geom once
    return model, got


@pytest.mark.parametrize("system", ["car", "quadrotor"])
def test_scene_update_geoms_match_the_mjcf(system):
    _, _, _, buf = _record(system, 2, SCENES[system])
    model, got = _check_scene_matches_model(buf, SCENES[system])
    kinds = {k: sum(len(getattr(e, k)) for _, e in got.values()) for k in ("cubes", "cylinders", "spheres", "triangles")}
    T = mujoco.mjtGeom
    count = {t: int(np.sum(model.geom_type == t)) for t in (T.mjGEOM_BOX, T.mjGEOM_CYLINDER, T.mjGEOM_SPHERE, T.mjGEOM_PLANE)}
    assert kinds == {"cubes": count[T.mjGEOM_BOX], "cylinders": count[T.mjGEOM_CYLINDER],
                     "spheres": count[T.mjGEOM_SPHERE], "triangles": count[T.mjGEOM_PLANE]}
    if system == "car":  # 3,584 road patches, 4 shoulders, 5 blocks, 2 markers, body, cabin; tyres; rims, reference
        assert kinds["cubes"] == 3597 and kinds["spheres"] == 4 and kinds["cylinders"] == 5


def test_every_geom_type_is_drawn(tmp_path):
    mjcf = tmp_path / "all.xml"
    mjcf.write_text(ALL_TYPES)
    _, _, _, buf = _record("car", 1, mjcf)
    model, got = _check_scene_matches_model(buf, mjcf)
    floor = got["mujoco/world"][1].triangles[0]
    assert max(abs(p.x) for p in floor.points) == 50.0  # an infinite plane, drawn 100 m wide
    assert set(got) == {"mujoco/world", "mujoco/mj/mover", "mujoco/hidden/mj/mover"}


def test_bodies_are_posed_from_the_state():
    for system in ("car", "quadrotor"):
        info, _, pairs, buf = _record(system, 3, SCENES[system])
        tfs = [m for _, _, m in _messages(buf, [TOPICS["tf_mujoco"]])]
        assert len(tfs) == 3 + 1  # the start state and every step's end
        x = pairs[-1][0].x_next
        by_child = {t.child_frame_id: t for t in tfs[-1].transforms}
        if system == "car":
            X, Y, psi = x[0], x[1], x[2]
            chassis = by_child["mj/chassis"]
            np.testing.assert_allclose(_xyz(chassis.translation), [X, Y, 0.0], atol=1e-12)
            np.testing.assert_allclose([chassis.rotation.z, chassis.rotation.w], [math.sin(psi / 2), math.cos(psi / 2)], atol=1e-12)
            # the rear-left wheel sits at (-3.3, 0.8, 0.35) in the chassis frame
            wheel = by_child["mj/wheel_rl"]
            np.testing.assert_allclose(_xyz(wheel.translation), [X, Y, 0] + _quat_apply(chassis.rotation, [-3.3, 0.8, 0.35]),
                                       atol=1e-9)
            assert set(by_child) == {"mj/chassis", "mj/wheel_rl", "mj/wheel_rr", "mj/wheel_fl", "mj/wheel_fr"}
        else:
            y, z, theta = x[0], x[2], x[4]
            body = by_child["mj/quadrotor"]
            np.testing.assert_allclose(_xyz(body.translation), [0.0, y, z], atol=1e-12)
            np.testing.assert_allclose([body.rotation.x, body.rotation.w], [math.sin(theta / 2), math.cos(theta / 2)], atol=1e-12)


@pytest.mark.parametrize("system", ["car", "quadrotor"])
def test_certified_boxes_lie_in_the_mujoco_world(system):
    info, _, pairs, buf = _record(system, 3, SCENES[system])
    msgs = _messages(buf, [TOPICS["tf_static"], TOPICS["plan"], TOPICS["static"], TOPICS["mujoco"], TOPICS["tf"]])
    (plane,) = [m.transforms[0] for t, _, m in msgs if t == TOPICS["tf_static"]]
    assert (plane.parent_frame_id, plane.child_frame_id) == ("world", "plane")
    a, b = info.plane
    # the last plan's boxes: the plane frame puts them where the plant's states are in the world
    last_plan = [m for t, _, m in msgs if t == TOPICS["plan"]][-1]
    tube = next(e for e in last_plan.entities if e.id == "tube")
    assert tube.frame_id == "plane"
    rec = pairs[-1][0]
    centre = (rec.tube_lo[-1] + rec.tube_hi[-1]) / 2
    world = _quat_apply(plane.rotation, _xyz(tube.cubes[-1].pose.position))
    axis = {"car": (0, 1), "quadrotor": (1, 2)}[system]  # world axes of the plane's states
    np.testing.assert_allclose(world[list(axis)], centre[[a, b]], atol=1e-9)
    # the first unsafe box drawn coincides with the first MuJoCo obstacle (block, pillar)
    static = next(m for t, _, m in msgs if t == TOPICS["static"])
    ents = {e.id: e for e in static.entities}
    unsafe_world = _quat_apply(plane.rotation, _xyz(ents["unsafe"].cubes[0].pose.position))
    world_geoms = next(m for t, _, m in msgs if t == TOPICS["mujoco"]).entities
    world_ent = next(e for e in world_geoms if e.id == "mujoco/world")
    names = dict((kv.key, kv.value) for kv in world_ent.metadata)["geoms"].split(",")
    model = mujoco.MjModel.from_xml_path(str(SCENES[system]))
    obstacle = "obstacle_0" if system == "car" else "pillar_left"
    cubes_before = sum(1 for n in names[: names.index(obstacle)]
                       if model.geom_type[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)] == mujoco.mjtGeom.mjGEOM_BOX)
    pos = _xyz(world_ent.cubes[cubes_before].pose.position)
    np.testing.assert_allclose(unsafe_world[list(axis)], pos[list(axis)], atol=1e-9)
    # the safe, goal and unsafe sets are labelled, every unsafe box by itself
    assert [t.text for t in ents["safe"].texts] == ["safe"] and [t.text for t in ents["goal"].texts] == ["goal"]
    assert [t.text for t in ents["unsafe"].texts] == ["unsafe"] * len(info.unsafe)
    # the vehicle frame follows the state on the plane, turned by the heading / roll
    last_tf = [m for t, _, m in msgs if t == TOPICS["tf"]][-1]
    x = rec.x_next
    angle = x[info.state_names.index("psi" if system == "car" else "theta")]
    assert (last_tf.parent_frame_id, last_tf.child_frame_id) == ("plane", "plant")
    np.testing.assert_allclose([last_tf.translation.x, last_tf.translation.y], x[[a, b]], atol=1e-12)
    np.testing.assert_allclose([last_tf.rotation.z, last_tf.rotation.w], [math.sin(angle / 2), math.cos(angle / 2)], atol=1e-12)


@pytest.mark.parametrize("system, shows, direction", [("car", "heading", (1, 0, 0)), ("quadrotor", "thrust", (0, 1, 0))])
def test_vehicle_arrow_shows_heading_or_thrust(system, shows, direction):
    _, _, _, buf = _record(system, 1, SCENES[system])
    (msg,) = [m for _, _, m in _messages(buf, [TOPICS["vehicle"]])]
    (ent,) = msg.entities
    assert ent.frame_id == "plant" and ent.frame_locked and dict((kv.key, kv.value) for kv in ent.metadata)["shows"] == shows
    (arrow,) = ent.arrows
    np.testing.assert_allclose(_quat_apply(arrow.pose.orientation, [1, 0, 0]), direction, atol=1e-12)
    assert arrow.shaft_length > 0 and arrow.head_length > 0


def test_without_an_mjcf_the_plane_uses_the_systems_axes():
    for system, expected in (("car", [1, 0, 0]), ("quadrotor", [0, 1, 0])):
        buf = io.BytesIO()
        record_fake(system, 1, None, buf)
        buf.seek(0)
        msgs = _messages(buf, [TOPICS["tf_static"], TOPICS["mujoco"], TOPICS["tf_mujoco"]])
        assert [t for t, _, _ in msgs] == [TOPICS["tf_static"]]
        np.testing.assert_allclose(_quat_apply(msgs[0][2].transforms[0].rotation, [1, 0, 0]), expected, atol=1e-12)


# -- the GP ------------------------------------------------------------------------------------


def _path(msg: dict, path: str):
    """Follow a Foxglove message path such as ``g1.mean[:]`` in a decoded JSON message."""
    node = msg
    for part in path.replace("[:]", "").split("."):
        node = node[part]
    return node


def test_gp_plot_has_plain_arrays_for_the_quadrotor():
    info, gp0, pairs, buf = _record("quadrotor", 4, SCENES["quadrotor"])
    msgs = [m for _, _, m in _messages(buf, [TOPICS["gp_plot"]])]
    assert [m["after_step"] for m in msgs] == [-1, 0, 1, 2, 3]
    gp = pairs[-1][1]
    last = msgs[-1]
    np.testing.assert_allclose(last["grid"], gp.grid[:, 0], rtol=1e-5)
    for j, g in enumerate(info.disturbance_names):
        np.testing.assert_allclose(last[g]["mean"], gp.mean[:, j], rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(last[g]["hi"], gp.mean[:, j] + gp.beta * gp.sd[:, j], rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(last[g]["lo"], gp.mean[:, j] - gp.beta * gp.sd[:, j], rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(last[g]["truth"], gp.truth[:, j], rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(last["obs"][g], gp.w_obs[:, j], rtol=1e-5, atol=1e-9)
        assert len(last["bounds"][f"{g}_lo"]) == len(last["bounds"]["z"]) == len(gp.bound_boxes_lo) > 0
    assert all(isinstance(v, float) for v in last["g1"]["mean"])  # no base64, no nested arrays
    np.testing.assert_allclose(last["obs"]["z"], gp.z_obs[:, 0], rtol=1e-5)


def test_gp_plot_lines_and_grid_for_the_car():
    info, gp0, pairs, buf = _record("car", 3, SCENES["car"])
    msgs = _messages(buf, [TOPICS["gp_plot"], TOPICS["gp_grid"], TOPICS["gp_truth_grid"]])
    plots = [m for t, _, m in msgs if t == TOPICS["gp_plot"]]
    grids = [m for t, _, m in msgs if t == TOPICS["gp_grid"]]
    truths = [m for t, _, m in msgs if t == TOPICS["gp_truth_grid"]]
    assert len(plots) == len(grids) == 4 and len(truths) == 1  # the truth does not change
    rec, gp = pairs[-1]
    gx, gy = gp.grid_shape
    grid = gp.grid.reshape(gx, gy, 2)
    ix = int(np.argmin(np.abs(grid[:, 0, 0] - rec.x_next[0])))
    iy = int(np.argmin(np.abs(grid[0, :, 1] - rec.x_next[1])))
    mean = gp.mean[:, 0].reshape(gx, gy)
    np.testing.assert_allclose(plots[-1]["along_X"]["grid"], grid[:, 0, 0], rtol=1e-5)
    np.testing.assert_allclose(plots[-1]["along_X"]["g"]["mean"], mean[:, iy], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(plots[-1]["along_Y"]["g"]["mean"], mean[ix, :], rtol=1e-5, atol=1e-9)
    assert plots[-1]["along_X"]["at"] == pytest.approx(grid[0, iy, 1])
    g = grids[-1]
    assert g.frame_id == "plane" and g.column_count == gx and [f.name for f in g.fields] == ["mean", "sd"]
    data = np.frombuffer(g.data, dtype="<f4").reshape(gy, gx, 2)
    np.testing.assert_allclose(data[..., 0], mean.T, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(data[..., 1], gp.sd[:, 0].reshape(gx, gy).T, rtol=1e-6, atol=1e-9)
    # cell (row 0, column 0) is centred on the first grid node
    assert g.pose.position.x + g.cell_size.x / 2 == pytest.approx(grid[0, 0, 0])
    assert g.pose.position.y + g.cell_size.y / 2 == pytest.approx(grid[0, 0, 1])


def test_gp_plot_message_rejects_a_3d_grid():
    info, gp0, _ = fake_run("quadrotor", 1)
    bad = type(gp0)(**{**gp0.__dict__, "grid": np.zeros((4, 3)), "grid_shape": (4,)})
    with pytest.raises(ValueError, match=r"\(4, 3\)"):
        gp_plot_message(info, bad, -1, 0.0)


# -- layouts -----------------------------------------------------------------------------------


def _panel_ids(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _panel_ids(node["first"]) + _panel_ids(node["second"])


@pytest.mark.parametrize("system", ["car", "quadrotor"])
def test_layout_is_installed_and_matches_the_recorded_messages(system):
    path = layout_path(system)
    shipped = json.loads(path.read_text())
    assert shipped == foxglove_layout(system)  # regenerate with python -m safemm.logging.foxglove_layout
    assert path.parent.name == "layouts" and path.parent.parent.name == "safemm"
    cfg = shipped["configById"]
    ids = _panel_ids(shipped["layout"]) + [i for tab in cfg["Tab!views"]["tabs"] for i in _panel_ids(tab["layout"])]
    assert set(ids) == set(cfg)  # every panel configured is placed, and the other way round
    other = next(s for s in SYSTEMS if s != system)
    assert not any(k.startswith(f"Plot!{other}_") for k in cfg)  # no tab of the other system
    info, _, _, buf = _record(system, 3, SCENES[system], frames=True)
    msgs = _messages(buf, None)
    latest = {}
    for topic, _, m in msgs:
        latest[topic] = m
    for pid in (i for i in cfg if i.startswith("3D!")):
        for topic in cfg[pid]["topics"]:
            assert topic in latest, (pid, topic)
    assert cfg["Log!log"]["topicToRender"] in latest and cfg["Image!camera"]["imageMode"]["imageTopic"] in latest
    for pid in (i for i in cfg if i.startswith("Plot!")):
        c = cfg[pid]
        series = [(p["value"], p.get("xValuePath")) for p in c["paths"]]
        if c.get("xAxisPath"):
            series.append((c["xAxisPath"]["value"], None))
        for value, xpath in series:
            for p in filter(None, (value, xpath)):
                topic, field = p.split(".", 1)
                node = _path(latest[topic], field)
                if p.endswith("[:]"):
                    assert isinstance(node, list) and node, p
                    if xpath and p == value:  # a series and its own x values pair up
                        assert len(node) == len(_path(latest[topic], xpath.split(".", 1)[1])), p
                else:
                    assert node is None or isinstance(node, (int, float)), p


def test_layout_of_an_unknown_system_is_refused():
    with pytest.raises(ValueError, match="'submarine'.*boat, car, quadrotor"):
        layout_path("submarine")
    assert layout_path("quad") == layout_path("quadrotor")


# -- the live server -----------------------------------------------------------------------------


async def _client(url: str, want: dict[str, int], timeout: float = 20.0):
    """Connect, read the advertised channels, subscribe to the topics of ``want`` and
    collect messages until each topic has sent its number of them; return (channel
    topics, topics of the messages received)."""
    subscribe = list(want)
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=timeout) as ws:
        topics, got, ids = {}, [], {}
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and (any(got.count(t) < n for t, n in want.items())
                                               or TOPICS["plan"] not in topics.values()):
            raw = await asyncio.wait_for(ws.recv(), timeout=deadline - time.monotonic())
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg["op"] == "advertise":
                    for ch in msg["channels"]:
                        topics[ch["id"]] = ch["topic"]
                    subs = [{"id": len(ids) + i + 1, "channelId": cid} for i, (cid, t) in
                            enumerate((c, t) for c, t in topics.items() if t in subscribe and c not in ids)]
                    for s in subs:
                        ids[s["channelId"]] = s["id"]
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif raw[0] == 1:  # message data: opcode, subscription id (u32 LE), ...
                sub = int.from_bytes(raw[1:5], "little")
                got.append(next(topics[c] for c, s in ids.items() if s == sub))
        return set(topics.values()), got


def _refused(url: str, within: float = 5.0) -> bool:
    """Whether connections to ``url`` are refused (polled: the server closes its socket
    shortly after ``stop``)."""
    host, port = url.removeprefix("ws://").rsplit(":", 1)
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            socket.create_connection((host, int(port)), timeout=1.0).close()
        except ConnectionRefusedError:
            return True
        time.sleep(0.05)
    return False


def test_live_server_advertises_and_resends_the_static_scene(tmp_path):
    info, gp0, it = fake_run("quadrotor", 3, mjcf_path=str(SCENES["quadrotor"]))
    lg = McapLogger(tmp_path / "live.mcap", live_port=0)
    try:
        assert lg.live_url.startswith("ws://127.0.0.1:") and lg.server.port > 0
        lg.begin(info, gp0)
        for rec, gp in it:
            lg.log_step(rec, gp)
        # a client that connects after the static scene was logged still gets it
        topics, got = asyncio.run(_client(lg.live_url, {TOPICS["static"]: 1, TOPICS["mujoco"]: 1, TOPICS["tf_static"]: 1}))
    finally:
        lg.end({"steps": 3})
    assert {TOPICS[k] for k in ("static", "plan", "mujoco", "tf_mujoco", "gp_plot", "state", "record")} <= topics
    assert sorted(got) == sorted([TOPICS["static"], TOPICS["mujoco"], TOPICS["tf_static"]])
    assert lg.server is None and _refused(lg.live_url)  # stopped: nothing listens any more
    # the file has each static message once, as without a server
    counts = {}
    with open(tmp_path / "live.mcap", "rb") as f:
        for topic, _, _ in _messages(f, [TOPICS["static"], TOPICS["mujoco"]]):
            counts[topic] = counts.get(topic, 0) + 1
    assert counts == {TOPICS["static"]: 1, TOPICS["mujoco"]: 1}


def test_live_port_is_checked():
    with pytest.raises(ValueError, match="70000"):
        McapLogger(io.BytesIO(), live_port=70000)


SAFEMM = [sys.executable, "-m", "safemm.cli"]


@pytest.mark.parametrize("sig, status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_foxglove_flag_serves_live_and_stops_on_a_signal(tmp_path, sig, status):
    from safemm.scenario import load_scenario, scenario_to_toml

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from bench_long_run import unreachable

    mcap = tmp_path / "run.mcap"
    env = dict(os.environ, NUMBA_NUM_THREADS="1", PYTHONUNBUFFERED="1", MUJOCO_GL="egl")
    # the MuJoCo quadrotor with its goal walled in: still flying when the signal comes,
    # however fast the machine (the shipped seed reaches the goal in 69 steps)
    scn_path = tmp_path / "walled.toml"
    scn_path.write_text(scenario_to_toml(unreachable(load_scenario("quad"), 5000)))
    proc = subprocess.Popen(
        SAFEMM + ["run", "--scenario", str(scn_path), "--steps", "5000", "--no-rrd", "--no-frames",
                  "--mcap", str(mcap), "--foxglove", "0", "--no-progress"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
    )
    try:
        url = None
        deadline = time.monotonic() + 120
        while url is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            if "ws://" in line:
                url = line[line.index("ws://"):].split()[0]
        assert url is not None, proc.stderr.read()
        # connects and sees the run's channels (data delivery: the in-process test above)
        topics, _ = asyncio.run(_client(url, {}, timeout=120))
        assert {TOPICS["info"], TOPICS["static"], TOPICS["plan"]} <= topics
        # the loop begins its loggers outside its try (safemm/loop.py): signal once steps
        # are in the file (begin writes the attachments, about 5 kB, and the scene first)
        while time.monotonic() < deadline and (not mcap.exists() or mcap.stat().st_size < 60_000):
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before the signal"
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == status, err
    assert "Traceback" not in err and _refused(url)
    with open(mcap, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert json.loads(meta["summary"]["interrupted"]) is True
