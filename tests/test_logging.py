"""Tests of safemm.logging: codec, rerun logger, MCAP logger, fan-out, CLI helpers,
interruption of a running process."""

from __future__ import annotations

import argparse
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from mcap.reader import make_reader

from safemm.box import Box
from safemm.logging import (
    McapLogger,
    MultiLogger,
    RerunLogger,
    add_logging_args,
    codec,
    default_blueprint,
    default_mcap_path,
    default_rrd_path,
    start_rerun,
)
from safemm.logging.mcap_log import TOPICS, mjcf_files
from safemm.logging.rerun_log import _boxes, colormap

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import (
    assert_gp_equal,
    assert_record_equal,
    fake_run,
    record_fake,
    rrd_entities,
    rrd_verify,
    same,
)

SYSTEMS = ("car", "quadrotor")
FAKE_RUN = Path(__file__).resolve().parent / "_fake_run.py"


pytestmark = pytest.mark.usefixtures("strict_rerun")


def _mjcf(tmp_path: Path) -> Path:
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "body.xml").write_text('<mujoco><worldbody><body name="b"/></worldbody></mujoco>\n')
    scene = tmp_path / "scene.xml"
    scene.write_text('<mujoco model="fake">\n  <include file="parts/body.xml"/>\n</mujoco>\n')
    return scene


# -- codec ---------------------------------------------------------------------------------


@pytest.mark.parametrize("system", SYSTEMS)
def test_codec_round_trip_is_exact_through_json_text(system):
    info, gp0, it = fake_run(system, 6)
    info2 = codec.info_from_json(json.loads(json.dumps(codec.info_to_json(info), allow_nan=False)))
    assert info2.safe == info.safe and info2.goal == info.goal and info2.unsafe == info.unsafe
    assert any(np.isinf(b.lo).any() for b in info2.unsafe)  # free components survive
    assert info2.state_names == info.state_names and info2.plane == info.plane
    assert info2.extra_planes == info.extra_planes and same(info2.x0, info.x0)
    assert_gp_equal(codec.gp_from_json(json.loads(json.dumps(codec.gp_to_json(gp0), allow_nan=False))), gp0)
    for rec, gp in it:
        text = json.dumps(codec.record_to_json(rec), allow_nan=False)
        assert_record_equal(codec.record_from_json(json.loads(text)), rec)
        assert_gp_equal(codec.gp_from_json(json.loads(json.dumps(codec.gp_to_json(gp), allow_nan=False))), gp)


def test_codec_nonfinite_and_errors():
    a = np.array([[1.5, np.inf], [-np.inf, np.nan]])
    assert same(codec.decode_array(json.loads(json.dumps(codec.encode_array(a), allow_nan=False))), a)
    big = np.random.default_rng(1).normal(size=(40, 3)) * 1e5
    big[3, 1] = np.inf
    enc = codec.encode_array(big, binary=True)
    assert isinstance(enc, dict) and same(codec.decode_array(json.loads(json.dumps(enc)), ndim=2), big)
    assert isinstance(codec.encode_array(big[:2], binary=True), list)  # small arrays stay readable
    with pytest.raises(ValueError, match="'<f4'"):
        codec.decode_array({**enc, "dtype": "<f4"})
    with pytest.raises(ValueError, match="expected 1"):
        codec.decode_array([[1.0]], ndim=1)
    with pytest.raises(ValueError, match="'infinity'"):
        codec.decode_array(["infinity"])
    _, _, it = fake_run("car", 1)
    d = codec.record_to_json(next(it)[0])
    d["mode"] = "cruise"
    with pytest.raises(ValueError, match="cruise"):
        codec.record_from_json(d)


# -- rerun ---------------------------------------------------------------------------------


def test_boxes_keep_their_true_signs():
    # no negated data: the box [0,1]x[2,3] is logged as it is; "up" comes from the root's
    # mirror (FLIP), not from the values that hover and the dataframe show
    mins, sizes = _boxes(np.array([[0.0, 2.0, 9.0]]), np.array([[1.0, 3.0, 9.5]]), [0, 1])
    assert np.allclose(mins, [[0.0, 2.0]]) and np.allclose(sizes, [[1.0, 1.0]])
    ext = Box([-5, -5], [5, 5])
    mins, sizes = _boxes(np.array([[-np.inf, 1.0]]), np.array([[np.inf, 2.0]]), [0, 1], ext)
    assert np.allclose(mins, [[-5.0, 1.0]]) and np.allclose(sizes, [[10.0, 1.0]])


def test_boxes_keep_finite_corners_beyond_the_extent():
    ext = Box([-5, -5], [5, 5])
    mins, sizes = _boxes(np.array([[-8.0, 1.0]]), np.array([[np.inf, 7.0]]), [0, 1], ext)
    assert np.allclose(mins, [[-8.0, 1.0]]) and np.allclose(sizes, [[13.0, 6.0]])


def test_diverged_tube_is_logged_in_strict_mode(tmp_path):
    rec = rr.RecordingStream("test-inf")
    rrd = tmp_path / "inf.rrd"
    rec.save(str(rrd))
    info, gp0, it = fake_run("car", 2)
    lg = RerunLogger(rec)
    lg.begin(info, gp0)
    r, g = next(it)
    lo, hi = r.tube_lo.copy(), r.tube_hi.copy()
    lo[-3:], hi[-3:] = -np.inf, np.inf  # the sound rollout blew up at the end of the plan
    lg.log_step(r.__class__(**{**r.__dict__, "tube_lo": lo, "tube_hi": hi}), g)
    lg.end({})
    assert rrd_entities(rrd)["scene/tube"]["rows"] == 1
    buf = io.BytesIO()
    ml = McapLogger(buf)
    ml.begin(info, gp0)
    ml.log_step(r.__class__(**{**r.__dict__, "tube_lo": lo, "tube_hi": hi}), g)
    ml.end({})
    buf.seek(0)
    assert _read_mcap(buf)[1][TOPICS["plan"]] == 1


def test_colormap_is_monotone_in_brightness():
    rgb = colormap(np.linspace(0, 1, 50)).astype(float)
    lum = rgb @ [0.299, 0.587, 0.114]
    assert rgb.shape == (50, 3) and np.all(np.diff(lum) > -1e-9)


@pytest.mark.parametrize("system", SYSTEMS)
def test_rrd_verifies_and_holds_the_scene_gp_and_series(tmp_path, system):
    steps = 6
    rrd = tmp_path / "run.rrd"
    info, _, pairs, _ = record_fake(system, steps, rrd, None, frames=True)
    rc, out = rrd_verify(rrd)
    assert rc == 0, out
    ents = rrd_entities(rrd)
    for part in ("safe", "goal", "unsafe"):
        assert "Boxes2D:half_sizes" in ents[f"scene/{part}"]["columns"], part
    for part in ("tube", "enclosures", "predicted"):
        assert ents[f"scene/{part}"]["rows"] == steps and "Boxes2D:half_sizes" in ents[f"scene/{part}"]["columns"]
    assert "LineStrips2D:strips" in ents["scene/path"]["columns"]
    for a, b in info.extra_planes:
        root = f"planes/{info.state_names[a]}_{info.state_names[b]}"
        assert ents[f"{root}/tube"]["rows"] == steps
    for name in info.state_names:
        assert ents[f"series/state/{name}"]["rows"] >= 2 * steps  # x at k and x_next at k+1
    for name in info.input_names:
        assert "Scalars:scalars" in ents[f"series/input/{name}"]["columns"]
    for name in ("mode", "contained", "gp_size", "cost"):
        assert ents[f"series/telemetry/{name}"]["rows"] >= steps
    for name in ("solve_ms", "step_ms", "h_half_ms", "h_ms"):
        assert ents[f"series/timing/{name}"]["rows"] >= steps
    assert ents["camera"]["rows"] == steps and "EncodedImage:blob" in ents["camera"]["columns"]
    assert "TextLog:text" in ents["log/mode"]["columns"] and "TextLog:text" in ents["log/events"]["columns"]
    if system == "quadrotor":
        for g in info.disturbance_names:
            for part in ("mean", "band", "truth"):
                assert ents[f"gp/{g}/{part}"]["rows"] == steps + 1, (g, part)
            assert "Points2D:positions" in ents[f"gp/{g}/obs"]["columns"]
            assert "Boxes2D:half_sizes" in ents[f"gp/{g}/bounds"]["columns"]
    else:
        for part in ("mean", "sd", "truth"):
            # one image per snapshot, plus the static pixel scale (a grid cell in metres)
            assert ents[f"gp/{part}/image"]["rows"] == steps + 2
            assert "Transform3D:scale" in ents[f"gp/{part}/image"]["columns"]
            assert "Points2D:positions" in ents[f"gp/{part}/obs"]["columns"]


def test_rrd_without_frames_has_no_camera(tmp_path):
    rec = rr.RecordingStream("test-noframes")
    rrd = tmp_path / "nf.rrd"
    rec.save(str(rrd))
    info, gp0, it = fake_run("quadrotor", 3, frames=True)
    lg = RerunLogger(rec, frames=False)
    lg.begin(info, gp0)
    for r, g in it:
        lg.log_step(r, g)
    lg.end({"steps": 3})
    lg.end({"steps": 3})  # idempotent
    assert "camera" not in rrd_entities(rrd)


def test_rerun_logger_rejects_bad_input():
    with pytest.raises(TypeError, match="RecordingStream"):
        RerunLogger("run.rrd")
    rec = rr.RecordingStream("test-bad")
    lg = RerunLogger(rec, disconnect_on_end=False)
    _, _, it = fake_run("car", 1)
    r, g = next(it)
    with pytest.raises(RuntimeError, match="before begin"):
        lg.log_step(r, g)
    with pytest.raises(TypeError, match="RunInfo"):
        lg.begin({"scenario": "x"}, None)
    with pytest.raises(TypeError, match="RunInfo"):
        default_blueprint("car")


# -- MCAP ----------------------------------------------------------------------------------


def _read_mcap(source):
    reader = make_reader(source)
    summary = reader.get_summary()
    counts = {}
    topics = {ch.id: ch.topic for ch in summary.channels.values()}
    for ch_id, n in summary.statistics.channel_message_counts.items():
        counts[topics[ch_id]] = n
    schemas = {summary.channels[c].topic: summary.schemas.get(summary.channels[c].schema_id) for c in summary.channels}
    return reader, counts, schemas


@pytest.mark.parametrize("system", SYSTEMS)
def test_mcap_round_trip_from_bytesio(system, tmp_path):
    steps = 5
    buf = io.BytesIO()
    info, gp0, pairs, summary = record_fake(system, steps, None, buf, frames=True, mjcf_path=str(_mjcf(tmp_path)))
    buf.seek(0)
    reader, counts, schemas = _read_mcap(buf)
    assert counts[TOPICS["record"]] == steps
    assert counts[TOPICS["gp"]] == steps + 1
    assert counts[TOPICS["state"]] == 2 * steps + 1
    assert counts[TOPICS["input"]] == steps and counts[TOPICS["telemetry"]] == steps
    assert counts[TOPICS["info"]] == 1 and counts[TOPICS["static"]] == 1
    assert counts[TOPICS["plan"]] == steps and counts[TOPICS["path"]] == steps
    assert counts[TOPICS["tf"]] == 2 * steps + 1 and counts[TOPICS["camera"]] == steps
    assert counts[TOPICS["log"]] >= 3
    assert schemas[TOPICS["plan"]].name == "foxglove.SceneUpdate" and schemas[TOPICS["plan"]].encoding == "protobuf"
    assert schemas[TOPICS["tf"]].name == "foxglove.FrameTransform"
    assert schemas[TOPICS["log"]].name == "foxglove.Log"
    assert schemas[TOPICS["camera"]].name == "foxglove.CompressedImage"
    for key in ("state", "input", "telemetry", "record", "gp", "info"):
        assert schemas[TOPICS[key]].encoding == "jsonschema", key
    state_schema = json.loads(schemas[TOPICS["state"]].data)
    assert set(info.state_names) <= set(state_schema["properties"])
    # the JSON messages rebuild the records and GP snapshots exactly
    got_recs, got_gps, states, prev = [], {}, [], {}
    for _s, ch, msg in reader.iter_messages(topics=[TOPICS["record"], TOPICS["gp"], TOPICS["state"]]):
        d = json.loads(msg.data)
        if ch.topic == TOPICS["record"]:
            got_recs.append(codec.record_from_json(d))
        elif ch.topic == TOPICS["gp"]:
            for key in ("grid", "truth"):  # written once, then "same as before"
                assert d[f"same_{key}"] == (d["after_step"] >= 0)
                d[key] = prev[key] if d[f"same_{key}"] else d[key]
                prev[key] = d[key]
            got_gps[d["after_step"]] = codec.gp_from_json(d)
        else:
            states.append(d)
    assert len(got_recs) == steps
    for (r, g), r2 in zip(pairs, sorted(got_recs, key=lambda r: r.k)):
        assert_record_equal(r2, r)
        assert_gp_equal(got_gps[r.k], g)
    assert_gp_equal(got_gps[-1], gp0)
    last = max(states, key=lambda d: d["k"])
    assert last["k"] == steps and np.allclose([last[n] for n in info.state_names], pairs[-1][0].x_next)
    meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(meta["scenario"]["config"]) == codec.jsonable(info.config)
    assert set(meta["versions"]) == {"safemm", "numpy", "mujoco", "rerun-sdk", "mcap", "foxglove-sdk"}
    assert meta["versions"]["numpy"] == np.__version__
    assert {k: json.loads(v) for k, v in meta["summary"].items()} == summary
    atts = {a.name: a.data for a in reader.iter_attachments()}
    assert atts["scene.xml"] == (tmp_path / "scene.xml").read_bytes()
    assert atts[os.path.join("parts", "body.xml")] == (tmp_path / "parts" / "body.xml").read_bytes()


def test_mcap_file_and_refuses_overwrite(tmp_path):
    path = tmp_path / "sub" / "run.mcap"
    record_fake("car", 3, None, path)
    with open(path, "rb") as f:
        _, counts, _ = _read_mcap(f)
    assert counts[TOPICS["record"]] == 3 and TOPICS["camera"] not in counts
    with pytest.raises(FileExistsError, match="run.mcap"):
        McapLogger(path)
    with pytest.raises(TypeError, match="int"):
        McapLogger(42)


def test_mcap_end_is_idempotent_and_works_without_begin(tmp_path):
    path = tmp_path / "empty.mcap"
    lg = McapLogger(path)
    lg.end({"interrupted": True, "steps": 0})
    lg.end({"interrupted": False})
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert json.loads(meta["summary"]["interrupted"]) is True


def test_mcap_rejects_bad_mode(tmp_path):
    info, gp0, it = fake_run("car", 1)
    r, g = next(it)
    lg = McapLogger(tmp_path / "m.mcap")
    with pytest.raises(RuntimeError, match="before begin"):
        lg.log_step(r, g)
    lg.begin(info, gp0)
    bad = r.__class__(**{**r.__dict__, "mode": "cruise"})
    with pytest.raises(ValueError, match="cruise"):
        lg.log_step(bad, g)
    lg.end({})


def test_mjcf_files_follows_includes_and_warns_on_missing(tmp_path):
    scene = _mjcf(tmp_path)
    assert [p.name for p in mjcf_files(scene)] == ["scene.xml", "body.xml"]
    broken = tmp_path / "broken.xml"
    broken.write_text('<mujoco><include file="nope.xml"/></mujoco>')
    with pytest.warns(UserWarning, match="nope.xml"):
        assert [p.name for p in mjcf_files(broken)] == ["broken.xml"]
    with pytest.raises(FileNotFoundError, match="absent.xml"):
        mjcf_files(tmp_path / "absent.xml")


# -- fan-out and CLI helpers ----------------------------------------------------------------


class _Sink:
    def __init__(self, fail_end: bool = False) -> None:
        self.calls: list[str] = []
        self.fail_end = fail_end

    def begin(self, info, gp):
        self.calls.append("begin")

    def log_step(self, record, gp):
        self.calls.append("step")

    def end(self, summary):
        self.calls.append("end")
        if self.fail_end:
            raise OSError("disk full")


def test_multilogger_ends_all_even_if_one_fails():
    a, b, c = _Sink(), _Sink(fail_end=True), _Sink()
    ml = MultiLogger([a, b, c])
    info, gp0, it = fake_run("car", 2)
    ml.begin(info, gp0)
    for r, g in it:
        ml.log_step(r, g)
    with pytest.raises(OSError, match="disk full"):
        ml.end({})
    assert a.calls == b.calls == c.calls == ["begin", "step", "step", "end"]
    with pytest.raises(TypeError, match="RunLogger"):
        MultiLogger([object()])


def test_logging_args_and_start_rerun(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    parser = add_logging_args(argparse.ArgumentParser())
    args = parser.parse_args([])
    assert (args.rrd, args.serve, args.connect, args.mcap, args.no_mcap, args.no_rrd, args.frames) == (
        None, False, None, None, False, False, True)
    args = parser.parse_args(["--connect", "--no-frames", "--no-mcap", "--mcap", "a.mcap"])
    assert args.connect == "default" and args.frames is False and args.no_mcap and args.mcap == Path("a.mcap")
    assert parser.parse_args(["--connect", "rerun+http://h:1/proxy"]).connect == "rerun+http://h:1/proxy"
    p = default_mcap_path("car")
    assert p.parent == Path("logs") and p.name.startswith("car-") and p.suffix == ".mcap" and Path("logs").is_dir()
    assert default_rrd_path("app").suffix == ".rrd"
    args = parser.parse_args([])
    info, gp0, it = fake_run("car", 2)
    rec = start_rerun(args, "safemm-test", default_blueprint(info))
    assert args.rrd.parent == Path("logs") and args.rrd.name.startswith("safemm-test-")
    lg = RerunLogger(rec)
    lg.begin(info, gp0)
    for r, g in it:
        lg.log_step(r, g)
    lg.end({"steps": 2})
    rc, out = rrd_verify(args.rrd)
    assert rc == 0, out
    off = start_rerun(parser.parse_args(["--no-rrd"]), "safemm-off", None)
    assert not off.is_enabled()
    with pytest.raises(ValueError, match="app_id"):
        start_rerun(parser.parse_args([]), "", None)


# -- interruption ----------------------------------------------------------------------------


def _start_fake(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen, Path, Path]:
    rrd, mcap = tmp_path / "int.rrd", tmp_path / "int.mcap"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, str(FAKE_RUN), "--system", "quadrotor", "--steps", "200", "--rrd", str(rrd), "--mcap", str(mcap), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
    )
    return proc, rrd, mcap


def _wait_for_step(proc: subprocess.Popen, k: int, timeout: float = 60.0) -> int:
    deadline = time.monotonic() + timeout
    last = -1
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith("STEP "):
            last = int(line.split()[1])
            if last >= k:
                return last
    raise AssertionError(f"fake run did not reach step {k} (last {last}); stderr: {proc.stderr.read()[-2000:]}")


def test_sigint_mid_run_leaves_both_files_readable(tmp_path):
    proc, rrd, mcap = _start_fake(tmp_path, "--delay", "0.05")
    try:
        last = _wait_for_step(proc, 4)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    rc, out = rrd_verify(rrd)
    assert rc == 0, out
    assert "summary" in rrd_entities(rrd)
    with open(mcap, "rb") as f:
        reader, counts, _ = _read_mcap(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    summary = {k: json.loads(v) for k, v in meta["summary"].items()}
    assert summary["interrupted"] is True
    assert last + 1 <= summary["steps"] < 200 and counts[TOPICS["record"]] == summary["steps"]

