"""Bounded memory and log sizes over a run (issue 10): stored tubes are copies, not views
of their batch; resident memory and the ``.rrd`` grow linearly at most, the drawn path
by a bounded amount per step. No timing asserts."""

from __future__ import annotations

import collections
import gc
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from safemm.logging import McapLogger, RerunLogger
from safemm.loop import _bound_for, build_episode, run_scenario
from safemm.reach import Tube
from safemm.scenario import load_scenario

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "benchmarks"))
from _fake_run import fake_run  # noqa: E402
from bench_long_run import rss_mb, unreachable  # noqa: E402


def _arrays(tube: Tube):
    return [a for a in (tube.lo, tube.hi, tube.enc_lo, tube.enc_hi, tube.certified) if a is not None]


def test_select_copies_every_array():
    rng = np.random.default_rng(0)
    n, k, d = 7, 5, 3
    lo = rng.normal(size=(n, k + 1, d))
    tube = Tube(lo, lo + 1, lo[:, 1:] - 1, lo[:, 1:] + 2, rng.random(n) < 0.5,
                np.arange(k + 1) * 0.1, 1, "certified")
    for pick in (3, np.int64(3), np.array([1, 4]), tube.certified):
        s = tube.select(pick)
        for a, b in zip(_arrays(s), _arrays(tube)):
            assert not np.shares_memory(a, b), pick
        sl = slice(3, 4) if np.ndim(pick) == 0 else pick
        for a, b in zip(_arrays(s), _arrays(tube)):
            np.testing.assert_array_equal(a, b[sl])


@pytest.mark.parametrize("name", ["car_paper", "quad_paper"])
def test_plan_tube_shares_no_memory_with_any_batch(name, monkeypatch):
    scn = load_scenario(name)
    ep = build_episode(scn)
    batches = []
    rollout = type(ep.planner).rollout

    def spy(self, *a, **kw):
        # every batch the planner rolls out: the candidates of an iteration, or those it
        # keeps, rolled out again (a single kept sequence's rollout is its own tube)
        out = rollout(self, *a, **kw)
        if len(out.certified) > 1:
            batches.append(out)
        return out

    monkeypatch.setattr(type(ep.planner), "rollout", spy)
    x = np.array(scn.x0, float)
    bound = _bound_for(ep)

    def sd(z):
        return ep.gp.predict(z)[1]

    results = [ep.planner.solve(x, bound, mode, sd_fn=sd) for mode in ("goal", "explore")]
    assert any(r.tube is not None for r in results)
    # the car's explore solve rolls its return pool out again in batches; the quadrotor's
    # scored candidates have no tube at all
    assert batches or name == "quad_paper"
    for r in results:
        if r.tube is None:
            continue
        for b in batches:
            for a, big in zip(_arrays(r.tube), _arrays(b)):
                assert not np.shares_memory(a, big), (name, r.mode)


def _path_bytes(steps: int) -> tuple[list[int], list[np.ndarray], dict]:
    """Log a fake car run; bytes of every ``*/path*`` log per step, and the strips."""
    rec = rr.RecordingStream("test-memory-path")
    rec.memory_recording()
    per_step, strips = [], {}
    orig = rec.log
    cur = collections.Counter()

    def log(ent, *args, **kw):
        if ent.startswith("scene/path"):
            for a in args:
                if isinstance(a, rr.LineStrips2D):
                    for b in a.as_component_batches():
                        cur["bytes"] += b.as_arrow_array().nbytes
                    strips[ent] = a
                elif isinstance(a, rr.Clear):
                    strips.pop(ent, None)
        return orig(ent, *args, **kw)

    rec.log = log
    lg = RerunLogger(rec, frames=False)
    info, gp0, it = fake_run("car", steps)
    lg.begin(info, gp0)
    path = [np.asarray(info.x0, float)[list(info.plane)][None]]
    for r, _ in it:
        cur["bytes"] = 0
        lg.log_step(r, None)
        per_step.append(cur["bytes"])
        path.append(np.asarray(r.plant_path, float)[:, list(info.plane)])
    return per_step, path, strips


def test_rerun_path_costs_a_bounded_amount_per_step_and_draws_the_whole_path():
    steps = 4 * RerunLogger.PATH_PIECE_STEPS + 7
    per_step, path, strips = _path_bytes(steps)
    first, second = per_step[: steps // 2], per_step[steps // 2:]
    # re-logging the whole path made this grow linearly in k (the file quadratically)
    assert max(second) <= 1.1 * max(first)
    assert np.mean(second) <= 1.5 * np.mean(first)
    # the pieces in force at the end draw exactly the flown path, in order
    keys = sorted((k for k in strips if k != "scene/path"), key=lambda k: int(k.rsplit("/", 1)[1]))
    assert len(keys) == steps // RerunLogger.PATH_PIECE_STEPS
    drawn = []
    for i, k in enumerate(keys + (["scene/path"] if "scene/path" in strips else [])):
        pts = np.asarray(strips[k].as_component_batches()[0].as_arrow_array().to_pylist()[0], float)
        drawn.append(pts if i == 0 else pts[1:])  # a piece starts at the previous one's end
    want = np.vstack(path) * [1.0, -1.0]  # the second coordinate is logged negated
    np.testing.assert_allclose(np.vstack(drawn), want, rtol=0, atol=1e-5)


def test_short_run_memory_and_rrd_grow_linearly(tmp_path):
    steps, a, b = 60, 20, 60
    scn = unreachable(load_scenario("car_paper"), steps)
    rrd = tmp_path / "run.rrd"
    rec = rr.RecordingStream("test-memory-run")
    rec.save(str(rrd))
    loggers = [RerunLogger(rec, frames=False), McapLogger(tmp_path / "run.mcap", frames=False)]
    rss, size = {}, {}

    def on_step(r):
        k = r.k + 1
        if k in (a, (a + b) // 2, b):
            rec.flush()
            gc.collect()
            rss[k], size[k] = rss_mb(), os.path.getsize(rrd)

    summary = run_scenario(scn, loggers=loggers, progress=False, on_step=on_step)
    assert summary["steps"] == steps and not summary.get("reached")
    # measured: about 2-6 MB between steps 20 and 60; version 1's views added about
    # 0.7 MB a step here (28 MB), so 22 MB still catches them with room for the load
    assert rss[b] - rss[a] < 22.0, rss
    m = (a + b) // 2
    first, second = (size[m] - size[a]) / (m - a), (size[b] - size[m]) / (b - m)
    assert second <= 1.5 * first, size


def test_the_loop_keeps_no_step_record_after_logging_it():
    """The loop keeps only what its summary needs of each step: every record (with its
    plan tube, plant path and camera frame) is garbage once the loggers and ``on_step``
    have seen it, so a long run with frames does not grow by a frame per step."""
    import weakref

    refs, alive = [], []

    def on_step(rec):
        gc.collect()  # during the run: the earlier steps' arrays must already be garbage
        alive.append(sum(r() is not None for r in refs[:-1]))
        refs.append(weakref.ref(rec.plant_path))

    s = run_scenario(load_scenario("car_paper"), steps=8, progress=False, on_step=on_step)
    assert s["steps"] == len(refs) > 2
    assert max(alive) == 0, alive
