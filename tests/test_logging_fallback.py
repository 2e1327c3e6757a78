"""Both loggers and the replay on every kind of record a run can produce when the safety
net engages: no new plan (no tube, a shortened tube, one box), no prediction (NaN), band
violations, unsafe entries, return certificates; rerun in strict mode, the .rrd verified
and read back, the MCAP read back and decoded."""

from __future__ import annotations

import dataclasses
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from safemm.box import Box
from safemm.logging import McapLogger, MultiLogger, RerunLogger, default_blueprint, replay
from safemm.logging.events import (
    ERROR,
    INFO,
    MODE_LABELS,
    WARNING,
    event_level,
    step_log_lines,
    summary_level,
)
from safemm.logging.replay import read_run
from safemm.logging.rerun_log import MODE_COLORS, _boxes, drawable_corners

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import (
    assert_record_equal,
    fake_run,
    mcap_messages,
    rrd_entities,
    rrd_rows,
    rrd_text_log,
    rrd_verify,
)

pytestmark = pytest.mark.usefixtures("strict_rerun")

SYSTEMS = ("car", "quadrotor")


def _variants(info, r) -> list[tuple[str, dict]]:
    """Record changes a fallback step can bring (applied to a full-plan record ``r``)."""
    n, S = len(info.state_names), info.substeps
    a, b = info.plane
    other = next(i for i in range(n) if i not in info.plane)
    nan = np.full(n, np.nan)
    part_lo, part_hi = r.predicted_lo.copy(), r.predicted_hi.copy()
    part_lo[other], part_hi[other] = np.nan, np.nan  # unknown off the plane: still drawn
    part_lo[a] = -np.inf
    fb = dict(mode="fallback", feasible=False, solver_status="infeasible")
    return [
        ("no_tube", dict(fb, tube_lo=None, tube_hi=None, enc_lo=None, enc_hi=None)),
        ("one_row", dict(fb, tube_lo=r.tube_lo[:1], tube_hi=r.tube_hi[:1], enc_lo=None, enc_hi=None)),
        ("one_action", dict(fb, tube_lo=r.tube_lo[: S + 1], tube_hi=r.tube_hi[: S + 1],
                            enc_lo=r.enc_lo[:S], enc_hi=r.enc_hi[:S])),
        ("zero_rows", dict(fb, tube_lo=np.zeros((0, n)), tube_hi=np.zeros((0, n)),
                           enc_lo=np.zeros((0, n)), enc_hi=np.zeros((0, n)))),
        ("no_prediction", dict(fb, tube_lo=None, tube_hi=None, enc_lo=None, enc_hi=None,
                               predicted_lo=nan, predicted_hi=nan, containment_checked=False,
                               contained=True, cost=float("nan"), solver_status="committed")),
        ("partial_prediction", dict(fb, predicted_lo=part_lo, predicted_hi=part_hi)),
        ("band_event", dict(fb, band_violation=True, band_excess=np.array([0.31] + [0.0] * (len(r.observation_w) - 1)),
                            events=("BAND: observation 0.31 outside the band the planner used",))),
        ("band_flag", dict(fb, band_violation=True, band_excess=np.full(len(r.observation_w), 0.02))),
        ("unsafe_event", dict(fb, unsafe_hit=True, return_certified=False,
                              events=(f"UNSAFE: the plant entered an unsafe box during step {r.k}",))),
        ("unsafe_flag", dict(fb, unsafe_hit=True, tube_lo=None, tube_hi=None, enc_lo=None, enc_hi=None)),
        ("missed", dict(fb, contained=False, events=(f"containment violated at step {r.k}: state left the predicted box",))),
        ("no_observation", dict(fb, observation_z=np.full(len(r.observation_z), np.nan),
                                observation_w=np.full(len(r.observation_w), np.nan), band_excess=None)),
        ("certified", dict(mode="explore", return_certified=True, band_excess=np.zeros(len(r.observation_w)))),
    ]


def _records(system: str):
    """A fake run whose middle is every fallback variant: ``(info, gp0, pairs, names)``."""
    info, gp0, it = fake_run(system, 3 + 13 + 1)
    pairs = list(it)
    variants = _variants(info, pairs[3][0])
    out, names = [], []
    for i, (rec, gp) in enumerate(pairs):
        name = "plain"
        if 3 <= i < 3 + len(variants):
            name, change = variants[i - 3]
            rec = dataclasses.replace(rec, **change)
        out.append((rec, gp))
        names.append(name)
    assert len(out) == 3 + len(variants) + 1 and out[-1][0].mode == "goal"
    return info, gp0, out, names


def _log(system: str, tmp_path: Path, summary: dict | None = None):
    info, gp0, pairs, names = _records(system)
    rrd, mcap = tmp_path / f"{system}.rrd", tmp_path / f"{system}.mcap"
    rec = rr.RecordingStream(f"test-fallback-{system}")
    rec.save(str(rrd), default_blueprint=default_blueprint(info, gp0))
    logger = MultiLogger([RerunLogger(rec), McapLogger(mcap)])
    logger.begin(info, gp0)
    for r, g in pairs:
        logger.log_step(r, g)
    summary = summary or {"steps": len(pairs), "interrupted": False, "safe": False, "unsafe_entries": 2}
    logger.end(summary)
    return info, pairs, names, rrd, mcap, summary


def _rgb(packed: int) -> tuple[int, int, int]:
    return ((packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255)


@pytest.mark.parametrize("system", SYSTEMS)
def test_every_fallback_record_is_drawn_by_both_loggers(tmp_path, system):
    info, pairs, names, rrd, mcap, _ = _log(system, tmp_path)
    steps = len(pairs)
    step_of = {name: k for k, name in enumerate(names)}
    S = info.substeps
    rc, out = rrd_verify(rrd)
    assert rc == 0, out

    # rerun: one row per step on every plan entity; what is missing is cleared
    for part in ("tube", "enclosures", "predicted"):
        rows = [r for r in rrd_rows(rrd, f"scene/{part}") if r["step"] is not None]
        assert [r["step"] for r in rows] == list(range(steps)), part
    tube = {r["step"]: r for r in rrd_rows(rrd, "scene/tube")}
    for name in ("no_tube", "zero_rows", "no_prediction", "unsafe_flag"):
        assert "Clear:is_recursive" in tube[step_of[name]] and "Boxes2D:half_sizes" not in tube[step_of[name]], name
    assert len(tube[step_of["one_row"]]["Boxes2D:half_sizes"]) == 1
    assert len(tube[step_of["one_action"]]["Boxes2D:half_sizes"]) == S + 1
    assert len(tube[0]["Boxes2D:half_sizes"]) == info.horizon * S + 1
    for k, name in enumerate(names):
        if "Boxes2D:colors" in tube[k]:
            mode = pairs[k][0].mode
            assert _rgb(tube[k]["Boxes2D:colors"][0]) == MODE_COLORS[mode], name
            assert tube[k]["Boxes2D:labels"] == [MODE_LABELS[mode]], name
    enc = {r["step"]: r for r in rrd_rows(rrd, "scene/enclosures")}
    assert "Clear:is_recursive" in enc[step_of["one_row"]]
    assert len(enc[step_of["one_action"]]["Boxes2D:half_sizes"]) == S
    pred = {r["step"]: r for r in rrd_rows(rrd, "scene/predicted")}
    assert "Clear:is_recursive" in pred[step_of["no_prediction"]]
    assert len(pred[step_of["partial_prediction"]]["Boxes2D:half_sizes"]) == 1
    assert np.all(np.isfinite(pred[step_of["partial_prediction"]]["Boxes2D:half_sizes"]))
    # with no tube the predicted box carries the fallback label
    assert pred[step_of["no_tube"]]["Boxes2D:labels"] == [MODE_LABELS["fallback"]]
    assert "Boxes2D:labels" not in pred[step_of["one_row"]]
    for a, b in info.extra_planes:
        root = f"planes/{info.state_names[a]}_{info.state_names[b]}"
        assert rrd_entities(rrd)[f"{root}/tube"]["rows"] == steps

    # the text log: warnings for band violations, errors for unsafe entries, once each
    events = rrd_text_log(rrd)
    band = [(k, lvl) for k, lvl, text in events if "BAND:" in text]
    assert band == [(step_of["band_event"], "WARN"), (step_of["band_flag"], "WARN")]
    unsafe = [(k, lvl) for k, lvl, text in events if "UNSAFE:" in text and "run ended" not in text]
    assert unsafe == [(step_of["unsafe_event"], "ERROR"), (step_of["unsafe_flag"], "ERROR")]
    missed = [(k, lvl) for k, lvl, text in events if "containment violated" in text]
    assert missed == [(step_of["missed"], "WARN")]
    assert events[-1][1] == "ERROR" and events[-1][2].startswith("UNSAFE: run ended")
    mode_log = rrd_text_log(rrd, "log/mode")
    assert (step_of["no_tube"], "WARN") in [(k, lvl) for k, lvl, _ in mode_log]
    assert any(MODE_LABELS["fallback"] in text for _, _, text in mode_log)

    # telemetry: return_certified only where it was checked, band_violation every step
    cert = [(r["step"], r["Scalars:scalars"][0]) for r in rrd_rows(rrd, "series/telemetry/return_certified") if r["step"] is not None]
    assert cert == [(step_of["unsafe_event"], 0.0), (step_of["certified"], 1.0)]
    bv = {r["step"]: r["Scalars:scalars"][0] for r in rrd_rows(rrd, "series/telemetry/band_violation") if r["step"] is not None}
    assert sorted(k for k, v in bv.items() if v == 1.0) == [step_of["band_event"], step_of["band_flag"]] and len(bv) == steps
    excess = {r["step"]: r["Scalars:scalars"][0] for r in rrd_rows(rrd, "series/telemetry/band_excess") if r["step"] is not None}
    assert excess[step_of["band_event"]] == pytest.approx(0.31) and step_of["no_observation"] not in excess

    # MCAP: the same records come back, the same boxes, labels, colours and log lines
    run = read_run(mcap)
    assert not run.truncated and len(run.steps) == steps
    for (r, _), (r2, _) in zip(pairs, run.steps):
        assert_record_equal(r2, r)
    plan = [m for _, m in mcap_messages(mcap, "/scene/plan")]
    assert len(plan) == steps
    for k, (r, _) in enumerate(pairs):
        ents = {e.id: e for e in plan[k].entities}
        deleted = {d.id for d in plan[k].deletions}
        assert set(ents) | deleted == {"tube", "enclosures", "predicted"} and not set(ents) & deleted, names[k]
        assert ("tube" in ents) == ("Boxes2D:half_sizes" in tube[k]), names[k]
        assert ("enclosures" in ents) == ("Boxes2D:half_sizes" in enc[k]), names[k]
        assert ("predicted" in ents) == ("Boxes2D:half_sizes" in pred[k]), names[k]
        if "tube" in ents:
            assert len(ents["tube"].cubes) == len(tube[k]["Boxes2D:half_sizes"]), names[k]
            c = ents["tube"].cubes[0].color
            assert tuple(round(v * 255) for v in (c.r, c.g, c.b)) == MODE_COLORS[r.mode]
            assert [t.text for t in ents["tube"].texts] == [MODE_LABELS[r.mode]]
            assert {kv.key: kv.value for kv in ents["tube"].metadata} == {"mode": r.mode}
        if "predicted" in ents and "tube" not in ents:
            assert [t.text for t in ents["predicted"].texts] == [MODE_LABELS[r.mode]]
    logs = [(m.level, m.message) for _, m in mcap_messages(mcap, "/log")]
    level_names = {2: "INFO", 3: "WARN", 4: "ERROR"}
    step_lines = [(level_names[lvl], text) for lvl, text in logs if text.startswith("k=")]
    rerun_lines = sorted(
        [(lvl, text) for _, lvl, text in events if text.startswith("k=")]
        + [(lvl, text) for _, lvl, text in mode_log],
        key=lambda x: (int(x[1][2:].split(":")[0]), x[1]),
    )
    assert sorted(step_lines, key=lambda x: (int(x[1][2:].split(":")[0]), x[1])) == rerun_lines
    assert logs[-1][0] == 4 and logs[-1][1].startswith("UNSAFE: run ended")
    tele = [m for _, m in mcap_messages(mcap, "/telemetry")]
    assert [(d["k"], float(d["return_certified"])) for d in tele if d["return_certified"] is not None] == cert
    assert [d["k"] for d in tele if d["band_violation"] == 1] == [step_of["band_event"], step_of["band_flag"]]
    assert [d["band_excess"] for d in tele][step_of["no_observation"]] is None


@pytest.mark.parametrize("system", SYSTEMS)
def test_replay_of_fallback_records_matches_the_live_recording(tmp_path, system):
    _, pairs, _, live, mcap, summary = _log(system, tmp_path)
    out = tmp_path / "replay.rrd"
    rec = rr.RecordingStream("test-fallback-replay")
    rec.save(str(out))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = replay(mcap, rec)
    assert got == {**summary, "rebuilt": False, "truncated": False}
    rc, text = rrd_verify(out)
    assert rc == 0, text
    a, b = rrd_entities(live), rrd_entities(out)
    assert set(a) == set(b)
    for ent in a:
        assert (a[ent]["rows"], a[ent]["columns"]) == (b[ent]["rows"], b[ent]["columns"]), ent
    la, lb = rrd_text_log(live), rrd_text_log(out)
    assert la[:-1] == lb[:-1]
    # "run ended" after the last step in both (the replay's summary says rebuilt, truncated)
    assert la[-1][:2] == lb[-1][:2] == (len(pairs), "ERROR") and lb[-1][2].startswith("UNSAFE: run ended")


def test_cut_file_with_fallback_steps_rebuilds_an_unsafe_summary(tmp_path, monkeypatch):
    from safemm.logging import mcap_log

    monkeypatch.setattr(mcap_log, "FLUSH_PERIOD_S", 0.0)  # one chunk per step
    _, pairs, names, _, mcap, _ = _log("quadrotor", tmp_path)
    data = mcap.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])  # the summary and the last steps are gone
    run = read_run(cut)
    assert run.truncated and "summary" not in run.metadata
    # the cut keeps the unsafe steps (the middle of the run)
    assert names.index("unsafe_flag") < len(run.steps) < len(pairs)
    rec = rr.RecordingStream("test-fallback-cut")
    rec.save(str(tmp_path / "cut.rrd"))
    with pytest.warns(UserWarning, match="truncated"):
        summary = replay(cut, rec)
    recs = [r for r, _ in run.steps]
    assert summary["rebuilt"] is True and summary["steps"] == len(recs) > 0
    assert summary["unsafe_entries"] == 2 and summary["safe"] is False
    assert summary["fallback_steps"] == sum(r.mode == "fallback" for r in recs)
    assert summary["band_violations"] == 2 and summary["return_certified_steps"] == sum(r.return_certified is True for r in recs)
    assert set(summary["solve_time_s"]) == {"median", "p95", "max"}
    rc, text = rrd_verify(tmp_path / "cut.rrd")
    assert rc == 0, text


# -- the pieces ------------------------------------------------------------------------------


def test_drawable_corners_accepts_what_a_fallback_step_holds():
    dims = [0, 2]
    none = drawable_corners(None, None, dims)
    assert none[0].shape == (0, 2) and none[1].shape == (0, 2)
    lo, hi = drawable_corners(np.array([0.0, 9.0, 1.0]), np.array([1.0, 9.0, 2.0]), dims)  # one box, 1-D
    assert lo.tolist() == [[0.0, 1.0]] and hi.tolist() == [[1.0, 2.0]]
    assert drawable_corners(np.zeros((0, 3)), np.zeros((0, 3)), dims)[0].shape == (0, 2)
    rows_lo = np.array([[0.0, 0, 0], [np.nan, 0, 0], [0, 5, -np.inf], [2, 0, 2]])
    rows_hi = np.array([[1.0, 0, 1], [1.0, 0, 1], [1, 5, 1], [1, 0, 3]])  # last: hi < lo
    lo, hi = drawable_corners(rows_lo, rows_hi, dims, extent=_box([-4, -4], [4, 4]))
    assert lo.tolist() == [[0, 0], [0, -4]] and hi.tolist() == [[1, 1], [1, 1]]
    with pytest.raises(ValueError, match=r"lo \(2, 3\), hi \(3, 3\)"):
        drawable_corners(np.zeros((2, 3)), np.zeros((3, 3)), dims)
    with pytest.raises(ValueError, match=r"\(1, 2\) have no components \[0, 2\]"):
        drawable_corners(np.zeros((1, 2)), np.ones((1, 2)), dims)
    mins, sizes = _boxes(None, None, dims)
    assert mins.shape == (0, 2) and sizes.shape == (0, 2)


def _box(lo, hi):
    from safemm.box import Box

    return Box(lo, hi)


def test_log_lines_classify_band_and_unsafe_events_and_fill_in_flags():
    _, _, it = fake_run("car", 1)
    r, _ = next(it)
    assert event_level("UNSAFE: x") == ERROR and event_level("BAND: y") == WARNING
    assert event_level("containment violated at step 3: ...") == WARNING and event_level("goal plan certified") == INFO
    with pytest.raises(TypeError, match="string"):
        event_level(3)
    rec = dataclasses.replace(r, mode="fallback", band_violation=True, band_excess=np.array([0.5]), unsafe_hit=True,
                              contained=False, events=("mode explore -> fallback", "shifting the saved plan"))
    lines = step_log_lines(rec, "explore")
    assert [(ln.level, ln.kind) for ln in lines] == [
        (WARNING, "mode"), (INFO, "event"), (WARNING, "event"), (WARNING, "event"), (ERROR, "event")]
    assert "by 0.5" in lines[2].text and lines[2].text.startswith("k=0: BAND:")
    assert lines[4].text.startswith("k=0: UNSAFE:")
    # the loop's own BAND / UNSAFE / containment events are not doubled
    rec2 = dataclasses.replace(rec, events=("BAND: 0.5 outside", "UNSAFE: entered", "containment violated at step 0"))
    lines2 = step_log_lines(rec2, "fallback")
    assert [ln.level for ln in lines2] == [WARNING, ERROR, WARNING] and all(ln.kind == "event" for ln in lines2)
    assert summary_level({"safe": False}) == ERROR and summary_level({"unsafe_entries": 1}) == ERROR
    assert summary_level({"unsafe_hits": 0, "interrupted": True}) == WARNING
    assert summary_level({"safe": True, "band_violations": 2}) == WARNING and summary_level({"safe": True}) == INFO


@pytest.mark.parametrize("name", ["car_paper", "quad_paper"])
def test_a_real_forced_fallback_run_is_logged_to_the_end(tmp_path, monkeypatch, name):
    """The loop itself, every plan refused after the first step: the saved plan is shifted
    until only safety actions remain (the car's brake is rolled out as a one-action tube,
    the quadrotor's continuous feedback has none), and both loggers draw it all."""
    from safemm.loop import run_scenario
    from safemm.planner import Planner
    from safemm.scenario import load_scenario

    scn = load_scenario(name)
    if name == "car_paper":
        # a goal the shifted plan cannot stumble into (facing back): the run must last
        # until only the brake is left
        lo, hi = scn.goal.lo.copy(), scn.goal.hi.copy()
        lo[2], hi[2] = 2.0, 3.0
        scn = dataclasses.replace(scn, goal=Box(lo, hi))
    real_solve = Planner.solve
    refuse = {"on": False}

    def solve(self, *a, **kw):
        res = real_solve(self, *a, **kw)
        if refuse["on"]:
            return dataclasses.replace(res, feasible=False, status="infeasible", violation=max(res.violation, 1.0))
        return res

    monkeypatch.setattr(Planner, "solve", solve)
    rrd, mcap = tmp_path / "real.rrd", tmp_path / "real.mcap"
    got: list = []

    def on_step(rec):
        got.append(rec)
        refuse["on"] = True

    def loggers(info, gp0):
        rec = rr.RecordingStream("test-real-fallback")
        rec.save(str(rrd), default_blueprint=default_blueprint(info, gp0))
        return [RerunLogger(rec), McapLogger(mcap)]

    steps = scn.horizon + 2
    summary = run_scenario(scn, loggers=loggers, steps=steps, progress=False, on_step=on_step)
    assert summary["steps"] == steps and summary["modes"]["fallback"] == steps - 1
    assert [r.mode for r in got[1:]] == ["fallback"] * (steps - 1)
    S, D = scn.substeps, scn.horizon
    rows = [None if r.tube_lo is None else len(r.tube_lo) for r in got]
    assert rows[0] == D * S + 1 and (D - 1) * S + 1 in rows  # full, then shifted
    if name == "quad_paper":
        assert rows[-1] is None, rows  # only safety actions left
    else:
        assert rows[-1] == S + 1, rows  # the brake's own one-step tube
    rc, out = rrd_verify(rrd)
    assert rc == 0, out
    tube = [r for r in rrd_rows(rrd, "scene/tube") if r["step"] is not None]
    assert len(tube) == steps
    for r, row in zip(got, tube):
        assert ("Clear:is_recursive" in row) == (r.tube_lo is None)
        if r.tube_lo is not None:
            assert row["Boxes2D:labels"] == [MODE_LABELS[r.mode]]
    run = read_run(mcap)
    assert not run.truncated and [r.mode for r, _ in run.steps] == [r.mode for r in got]
    for r, (r2, _) in zip(got, run.steps):
        assert_record_equal(r2, dataclasses.replace(r, frame=None))
    assert any(m.level == 3 and "fallback" in m.message for _, m in mcap_messages(mcap, "/log"))
