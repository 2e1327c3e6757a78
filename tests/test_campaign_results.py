"""The results folder (Parquet parts, compaction, latest row wins, folder claims) and the
report built from it (its figures match the table)."""

import json
import math
import re

import pytest

from safemm.campaign.report import conditions, figures, write_report
from safemm.campaign.results import SCHEMA, FolderMismatchError, ResultStore
from safemm.campaign.spec import spec_from_dict


def _row(ep, **kw):
    row = {f.name: None for f in SCHEMA}
    row.update(episode=ep, campaign="t", key="k", scenario="car_paper", plant="ode", system="car",
               status="ok", attempts=1, h=0.05, max_steps=10, seed=ep, truth_kind="gp_prior",
               truth_seed=100 + ep, truth_abs_max=0.1 + 0.01 * ep, x0=[-1.5 + 0.01 * ep, 0.0, 0.0, 0.0],
               unsafe_shift=[0.0] * 20, n_observations=9, observations=[], reached=True, safe=True,
               steps=10 + ep % 3, mode_goal=4, mode_explore=6, mode_fallback=0, unsafe_entries=0,
               containment_checked=10, containment_violations=0, band_violations=None,
               fallback_steps=0, plan_median_s=0.02, plan_p95_s=0.024, plan_max_s=0.03 + 0.001 * ep,
               step_wall_median_s=0.03, step_wall_max_s=0.04, episode_wall_s=1.0,
               finished_at="2026-01-01T00:00:00+00:00")
    row.update(kw)
    return row


def test_parts_compaction_and_latest_row_wins(tmp_path):
    store = ResultStore(tmp_path)
    assert store.read().num_rows == 0 and store.finished() == set()
    store.append([_row(0), _row(2, status="error", error="boom", reached=None, safe=None)])
    store.append([_row(1)])
    assert store.finished() == {0, 1, 2}
    assert store.finished(include_errors=False) == {0, 1}
    assert store.compact() == 3
    assert not list(store.parts.glob("*.parquet")) and store.table_path.is_file()
    store.append([_row(2, steps=77)])  # the error row re-run
    t = store.read().to_pylist()
    assert [r["episode"] for r in t] == [0, 1, 2]
    assert t[2]["status"] == "ok" and t[2]["steps"] == 77
    assert store.compact() == 3 and store.read().to_pylist()[2]["steps"] == 77
    assert store.read().schema.field("plan_max_s").metadata[b"unit"] == b"s"


def test_a_folder_belongs_to_one_campaign(tmp_path):
    a = spec_from_dict({"scenario": "car_paper", "campaign": {"name": "a", "episodes": 3}})
    b = spec_from_dict({"scenario": "car_paper", "campaign": {"name": "a", "episodes": 3, "seed": 1}})
    longer = spec_from_dict({"scenario": "car_paper", "campaign": {"name": "a", "episodes": 30}})
    ResultStore(tmp_path).bind(a)
    ResultStore(tmp_path).bind(longer)  # more episodes of the same campaign: fine
    with pytest.raises(FolderMismatchError, match=f"key {a.key}"):
        ResultStore(tmp_path).bind(b)
    assert json.loads((tmp_path / "campaign.json").read_text())["episodes"] == 30


def test_report_holds_the_figures_of_the_table(tmp_path):
    rows = [_row(i) for i in range(40)]
    rows[3].update(reached=False, steps=10)
    rows[5].update(unsafe_entries=2, safe=False)
    rows[7].update(status="error", error="RuntimeError: solver", reached=None, safe=None)
    rows[9].update(containment_violations=1)
    ResultStore(tmp_path).append(rows)
    (tmp_path / "campaign.json").write_text(json.dumps({"name": "t", "key": "k", "episodes": 50,
                                                        "h": 0.05, "system": "car"}))
    path, s = write_report(tmp_path)
    assert s["episodes"] == 40 and s["completed"] == 39 and s["errors"] == 1
    assert (s["success"]["k"], s["success"]["n"]) == (38, 39)
    assert (s["safety"]["k"], s["safety"]["n"]) == (38, 39)
    assert s["containment_violations"] == 1 and s["unsafe_entries"] == 2
    assert s["band_violations"] is None and s["band_clean"]["n"] == 0
    assert s["unreached_episodes"] == [3]
    assert s["error_episodes"] == [{"episode": 7, "error": "RuntimeError: solver"}]
    worst = {w["episode"]: w for w in s["worst"]}
    assert {5, 7, 9, 3} <= set(worst) and "unsafe" in worst[5]["reason"]
    assert worst[5]["command"] == f"safemm campaign record {tmp_path} --episode 5"
    page = path.read_text()
    assert page.count('<img alt="') == 4 and "data:image/png;base64," in page
    lo, hi = s["success"]["lo"], s["success"]["hi"]
    assert f"{100 * lo:.2f}, {100 * hi:.2f}" in page and "38/39" in page
    assert re.search(r"40 of 50 planned", page)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["success"]["hi"] == pytest.approx(hi)
    assert s["real_time"]["p95_below_h"]["k"] == 39  # every p95 (24 ms) < h = 50 ms


def test_conditions_split_by_terciles_of_what_varies():
    rows = [_row(i, reached=i % 4 != 0) for i in range(30)]
    c = conditions(rows, "car")
    params = {x["parameter"] for x in c}
    assert params == {"start X", "truth max |w|"}  # Y, psi, v and the shifts do not vary
    x_bins = [x for x in c if x["parameter"] == "start X"]
    assert sum(x["n"] for x in x_bins) == 30 and len(x_bins) == 3
    f = figures(rows, 0.05)
    assert f["success"]["k"] == 22 and math.isclose(f["success"]["rate"], 22 / 30)


def test_report_of_an_empty_folder_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="holds no campaign results"):
        write_report(tmp_path)


TINY = {"scenario": "car_paper",
        "overrides": {"max_steps": 3, "planner": {"candidates": 32, "iterations": 2, "elite": 8,
                                                  "polish_candidates": 64, "polish_iterations": 1}},
        "campaign": {"name": "tiny", "episodes": 3, "seed": 2, "truth": {"kind": "gp_prior"},
                     "obstacles": {"shift": 0.2}}}


def test_worst_episode_is_re_run_with_recordings_that_reproduce_its_row(tmp_path):
    from safemm.campaign.episodes import run_episode
    from safemm.campaign.record import record_episodes
    from safemm.logging import read_run

    spec = spec_from_dict(TINY)
    store = ResultStore(tmp_path)
    store.bind(spec)
    row = run_episode(spec, 1)
    store.append([row])
    [entry] = record_episodes(spec, tmp_path, [(1, "requested")], frames=False)
    assert entry["reproduced"] is True and entry["status"] == "ok"
    rrd, mcap = tmp_path / entry["rrd"], tmp_path / entry["mcap"]
    assert rrd.stat().st_size > 0 and mcap.stat().st_size > 0
    run = read_run(mcap)
    assert len(run.steps) == row["steps"] == 3 and not run.truncated
    # the shifted blocks are what the recording shows
    shift = row["unsafe_shift"][:4]
    assert list(run.info.unsafe[0].lo[:2]) == pytest.approx([0.5 + shift[0], 2.0 + shift[1]])
    index = json.loads((store.recordings / "index.json").read_text())
    assert index["1"]["reason"] == "requested"
    # recorded already: not run again
    stamp = mcap.stat().st_mtime_ns
    again = record_episodes(spec, tmp_path, [(1, "requested")], frames=False)
    assert again[0] == index["1"] and mcap.stat().st_mtime_ns == stamp
