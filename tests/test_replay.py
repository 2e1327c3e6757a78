"""Tests of safemm.logging.replay: an MCAP run re-logged into rerun, whole or cut."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import foxglove
import pytest
import rerun as rr

from safemm.logging import mcap_log, replay
from safemm.logging.replay import CorruptMcapError, read_run

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import assert_gp_equal, assert_record_equal, record_fake, rrd_entities, rrd_verify

FAKE_RUN = Path(__file__).resolve().parent / "_fake_run.py"


pytestmark = pytest.mark.usefixtures("strict_rerun")


def _replay_to(mcap, rrd: Path) -> dict:
    rec = rr.RecordingStream("test-replay")
    rec.save(str(rrd))
    return replay(mcap, rec)


@pytest.mark.parametrize("system", ["car", "quadrotor"])
def test_replay_draws_what_the_live_run_drew(tmp_path, system):
    steps = 6
    live, mcap = tmp_path / "live.rrd", tmp_path / "run.mcap"
    info, gp0, pairs, summary = record_fake(system, steps, live, mcap, frames=True)
    out = tmp_path / "replay.rrd"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = _replay_to(mcap, out)
    assert got == {**summary, "rebuilt": False, "truncated": False}
    rc, text = rrd_verify(out)
    assert rc == 0, text
    a, b = rrd_entities(live), rrd_entities(out)
    assert set(a) == set(b)
    for ent in a:
        assert a[ent]["rows"] == b[ent]["rows"], ent
        assert a[ent]["columns"] == b[ent]["columns"], ent
    assert b["scene/tube"]["rows"] == steps and "Boxes2D:half_sizes" in b["scene/unsafe"]["columns"]
    band = f"gp/{info.disturbance_names[0]}/band" if system == "quadrotor" else "gp/sd/image"
    # one row per snapshot (the car's field images also have their static pixel scale)
    assert b[band]["rows"] == steps + 1 + (system == "car")
    assert b["camera"]["rows"] == steps


def test_read_run_rebuilds_records_and_gp(tmp_path):
    mcap = tmp_path / "run.mcap"
    _, gp0, pairs, _ = record_fake("quadrotor", 4, None, mcap, frames=True)
    run = read_run(mcap)
    assert not run.truncated and len(run.steps) == 4 and sorted(run.frames) == [0, 1, 2, 3]
    assert all(data[:2] == b"\xff\xd8" for data in run.frames.values())  # JPEG
    assert_gp_equal(run.gp0, gp0)
    for (r, g), (r2, g2) in zip(pairs, run.steps):
        assert_record_equal(r2, r)
        assert_gp_equal(g2, g)


def test_cut_file_replays_as_far_as_it_goes(tmp_path, monkeypatch):
    monkeypatch.setattr(mcap_log, "FLUSH_PERIOD_S", 0.0)  # one chunk per step
    steps = 10
    mcap = tmp_path / "run.mcap"
    _, _, pairs, _ = record_fake("car", steps, None, mcap)
    data = mcap.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.warns(UserWarning, match="truncated"):
        summary = _replay_to(cut, tmp_path / "cut.rrd")
    assert summary["truncated"] is True and summary["rebuilt"] is True and summary["interrupted"] is True
    assert 0 < summary["steps"] < steps
    run = read_run(cut)
    assert [r.k for r, _ in run.steps] == list(range(summary["steps"]))
    for (r, _), (r2, _) in zip(pairs, run.steps):
        assert_record_equal(r2, r)
    rc, text = rrd_verify(tmp_path / "cut.rrd")
    assert rc == 0, text
    assert rrd_entities(tmp_path / "cut.rrd")["scene/tube"]["rows"] == summary["steps"]


def test_file_missing_only_its_footer_keeps_every_step_and_the_summary(tmp_path):
    mcap = tmp_path / "run.mcap"
    _, _, pairs, summary = record_fake("quadrotor", 5, None, mcap)
    data = mcap.read_bytes()
    (tmp_path / "nofooter.mcap").write_bytes(data[:-40])
    with pytest.warns(UserWarning, match="truncated"):
        got = _replay_to(tmp_path / "nofooter.mcap", tmp_path / "nf.rrd")
    assert got == {**summary, "rebuilt": False, "truncated": True}
    assert len(read_run(tmp_path / "nofooter.mcap").steps) == 5


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    delay = 0.25
    _rrd, mcap = tmp_path / "k.rrd", tmp_path / "k.mcap"
    proc = subprocess.Popen(
        [sys.executable, str(FAKE_RUN), "--system", "car", "--steps", "500", "--delay", str(delay),
         "--no-rrd", "--mcap", str(mcap)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"}, cwd=tmp_path,
    )
    last = -1
    try:
        deadline = time.monotonic() + 60
        while last < 9 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            if line.startswith("STEP "):
                last = int(line.split()[1])
        assert last >= 9, proc.stderr.read()[-2000:]
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    with pytest.warns(UserWarning, match="truncated"):
        summary = _replay_to(mcap, tmp_path / "k.rrd")
    lost_at_most = math.ceil(mcap_log.FLUSH_PERIOD_S / delay) + 1
    assert summary["truncated"] and summary["rebuilt"] and summary["steps"] >= last + 1 - lost_at_most


def test_replay_rejects_what_is_not_a_run(tmp_path):
    other = tmp_path / "other.mcap"
    ctx = foxglove.Context()
    with foxglove.open_mcap(str(other), context=ctx):
        foxglove.Channel("/x", schema={"type": "object"}, context=ctx).log({"a": 1})
    rec = rr.RecordingStream("test-bad-replay")
    with pytest.raises(ValueError, match="/run/info"):
        replay(other, rec)
    with pytest.raises(FileNotFoundError, match="absent.mcap"):
        replay(tmp_path / "absent.mcap", rec)
    with pytest.raises(TypeError, match="RecordingStream"):
        replay(other, "out.rrd")


def _flipped(data: bytes, at: float, n: int = 8) -> bytes:
    d = bytearray(data)
    i = int(len(d) * at)
    for j in range(i, i + n):
        d[j] ^= 0xFF
    return bytes(d)


@pytest.mark.parametrize("at", [0.3, 0.5, 0.8])
def test_corrupted_file_is_refused_not_replayed_as_cut(tmp_path, monkeypatch, at):
    monkeypatch.setattr(mcap_log, "FLUSH_PERIOD_S", 0.0)  # one chunk per step
    mcap = tmp_path / "run.mcap"
    record_fake("car", 10, None, mcap)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(_flipped(mcap.read_bytes(), at))
    with pytest.raises(CorruptMcapError, match=r"bad\.mcap is a corrupted MCAP file \(CRCValidationError"):
        read_run(bad)
    rec = rr.RecordingStream("test-corrupt")
    with pytest.raises(CorruptMcapError, match="corrupted"):
        replay(bad, rec)
    # damaged and then cut: still corrupted (the damage comes first)
    (tmp_path / "badcut.mcap").write_bytes(bad.read_bytes()[: int(len(bad.read_bytes()) * 0.9)])
    if at < 0.8:
        with pytest.raises(CorruptMcapError):
            read_run(tmp_path / "badcut.mcap")


def test_cli_replay_tells_corrupted_from_cut(tmp_path, monkeypatch, capsys):
    from safemm.cli import EXIT_CORRUPT, main

    monkeypatch.setattr(mcap_log, "FLUSH_PERIOD_S", 0.0)
    mcap = tmp_path / "run.mcap"
    record_fake("quadrotor", 6, None, mcap)
    data = mcap.read_bytes()
    (tmp_path / "bad.mcap").write_bytes(_flipped(data, 0.5))
    (tmp_path / "cut.mcap").write_bytes(data[: int(len(data) * 0.7)])
    assert main(["replay", str(tmp_path / "bad.mcap"), "--rrd", str(tmp_path / "bad.rrd")]) == EXIT_CORRUPT == 4
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad.mcap is a corrupted MCAP file" in err and "writer killed" not in err
    assert not (tmp_path / "bad.rrd").exists()  # nothing written from a damaged file
    with warnings.catch_warnings():  # the command says it in one line, not in a warning too
        warnings.simplefilter("error")
        assert main(["replay", str(tmp_path / "cut.mcap"), "--rrd", str(tmp_path / "cut.rrd")]) == 0
    err = capsys.readouterr().err
    assert "cut short (no footer: the writer was killed)" in err and "corrupted" not in err
    rc, text = rrd_verify(tmp_path / "cut.rrd")
    assert rc == 0, text
