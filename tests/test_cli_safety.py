"""``safemm run`` on an unsafe run: status 3, "UNSAFE" in the one-line summary before
anything about the goal, band violations printed, the logs flag it too."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from safemm.cli import EXIT_UNSAFE, main, summary_line

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import mcap_messages, rrd_text_log, rrd_verify

FLAGS = ["--no-progress"]


def _always_unsafe(monkeypatch):
    """Make the loop's unsafe-box test report a hit on every plant path: a real run
    that, as far as everything downstream can tell, entered an unsafe box every step."""
    import safemm.loop as loop

    def hit(lo, hi, boxes):
        return np.ones(np.asarray(lo).shape[0], dtype=bool)

    monkeypatch.setattr(loop, "intersects_any", hit)


def test_a_run_that_entered_an_unsafe_box_exits_3_and_says_unsafe(tmp_path, monkeypatch, capsys):
    _always_unsafe(monkeypatch)
    rrd, mcap, js = tmp_path / "u.rrd", tmp_path / "u.mcap", tmp_path / "u.json"
    rc = main(["run", "car_paper", "--steps", "2", "--rrd", str(rrd), "--mcap", str(mcap),
               "--summary-json", str(js), *FLAGS])
    out = capsys.readouterr().out
    assert rc == EXIT_UNSAFE == 3
    s = json.loads(js.read_text())
    assert s["unsafe_entries"] == s["steps"] == 2
    assert s.get("safe", s["unsafe_entries"] == 0) is False
    line = out.strip().splitlines()[-1]
    assert line.startswith("car_paper (ode): UNSAFE")
    assert "band violations" in line
    # both logs say it as errors
    rc_v, text = rrd_verify(rrd)
    assert rc_v == 0, text
    errors = [(k, t) for k, lvl, t in rrd_text_log(rrd) if lvl == "ERROR"]
    assert [k for k, t in errors if t.startswith("k=")] == [0, 1]
    assert errors[-1][1].startswith("UNSAFE: run ended")
    logs = [m for _, m in mcap_messages(mcap, "/log")]
    assert sum(m.level == 4 and m.message.startswith("k=") and "UNSAFE:" in m.message for m in logs) == 2


def test_the_same_run_without_the_patch_is_safe_and_exits_0(tmp_path, capsys):
    js = tmp_path / "s.json"
    rc = main(["run", "car_paper", "--steps", "2", "--no-rrd", "--no-mcap", "--summary-json", str(js), *FLAGS])
    assert rc == 0
    assert json.loads(js.read_text())["unsafe_entries"] == 0
    assert "UNSAFE" not in capsys.readouterr().out


def test_unsafe_wins_over_an_interrupt(tmp_path, monkeypatch, capsys):
    """A run that entered an unsafe box and was then stopped exits 3, not 130; the names
    reserved for its logs, never written, are removed."""
    import safemm.loop as loop

    class Rec:
        mode, unsafe_hit, band_violation = "fallback", True, True

    def run_scenario(scn, *, on_step=None, **kw):
        on_step(Rec())
        raise KeyboardInterrupt

    monkeypatch.setattr(loop, "run_scenario", run_scenario)
    monkeypatch.chdir(tmp_path)
    js = tmp_path / "s.json"
    rc = main(["run", "car_paper", "--summary-json", str(js), *FLAGS])
    captured = capsys.readouterr()
    assert rc == EXIT_UNSAFE
    s = json.loads(js.read_text())
    assert s["interrupted"] is True and s["safe"] is False and s["unsafe_entries"] == 1 and s["band_violations"] == 1
    assert "UNSAFE" in captured.out and "INTERRUPTED" in captured.out
    assert list((tmp_path / "logs").iterdir()) == []


@pytest.mark.parametrize("summary", [
    {"scenario": "s", "plant": "ode", "reached_goal": True, "safe": False, "unsafe_entries": 2, "steps": 9,
     "band_violations": 4, "modes": {"goal": 3, "explore": 5, "fallback": 1}},
    # before the loop reported `safe`: unsafe_entries decides
    {"scenario": "s", "plant": "ode", "reached_goal": True, "unsafe_entries": 1, "steps": 9},
    {"scenario": "s", "plant": "ode", "reached_goal": False, "interrupted": True, "safe": False, "unsafe_entries": 1, "steps": 3},
])
def test_an_unsafe_summary_line_never_reads_as_success(summary):
    line = summary_line(summary)
    assert line.startswith("s (ode): UNSAFE")
    for word in ("reached", "success"):
        if word in line:
            assert line.index("UNSAFE") < line.index(word)
    if "band_violations" in summary:
        assert "band violations 4" in line


def test_a_safe_summary_line_prints_band_violations_and_fallback_steps():
    line = summary_line({"scenario": "q", "plant": "mujoco", "reached_goal": True, "safe": True, "steps": 27,
                         "unsafe_entries": 0, "band_violations": 3, "fallback_steps": 2,
                         "return_certified_steps": 20, "modes": {"goal": 5, "explore": 20, "fallback": 2},
                         "containment": {"checked": 27, "violations": 0},
                         "solve_time_s": {"median": 0.05, "p95": 0.18, "max": 0.2}})
    assert "UNSAFE" not in line and "reached the goal in 27 steps" in line
    assert "band violations 3" in line and "fallback steps 2" in line and "return certified on 20 steps" in line
    assert "planning median 50.0 ms" in line
    # keys the loop does not report yet are shown as such, not invented
    assert "band violations n/a" in summary_line({"scenario": "q", "plant": "ode", "steps": 1, "unsafe_entries": 0})


def test_the_summary_line_says_when_the_fallback_ran_on_trust():
    base = {"scenario": "q", "plant": "ode", "reached_goal": False, "safe": True, "steps": 100,
            "unsafe_entries": 0, "fallback_steps": 73}
    line = summary_line({**base, "uncertified_fallback_steps": 73, "outside_safe_steps": 70})
    assert "73 of them with no certified return" in line
    assert "ended outside the safe box on 70 steps" in line
    certified = summary_line({**base, "uncertified_fallback_steps": 0, "outside_safe_steps": 12})
    assert "no certified return" not in certified and "outside the safe box" not in certified


def test_list_shows_system_plant_and_description_and_json():
    import json
    import subprocess
    import sys

    from safemm.scenario import builtin_scenarios

    cmd = [sys.executable, "-m", "safemm.cli", "list"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.splitlines()
    assert [line.split()[0] for line in out] == builtin_scenarios()
    assert any("quadrotor" in line and "mujoco" in line and "MuJoCo" in line for line in out)
    rows = json.loads(subprocess.run(cmd + ["--json"], capture_output=True, text=True,
                                     check=True).stdout)
    assert [r["name"] for r in rows] == builtin_scenarios()
    assert all(r["description"] and r["h"] > 0 and r["plant"] in ("ode", "mujoco") for r in rows)
    # a reader that leaves early is not an error
    p = subprocess.run(f"{sys.executable} -m safemm.cli list --json | head -c 10", shell=True,
                       capture_output=True, text=True)
    assert "Traceback" not in p.stderr


def test_summary_table_is_readable_and_honest():
    from safemm.cli import summary_table

    table = summary_table({"scenario": "q", "plant": "ode", "reached_goal": True, "safe": False,
                           "steps": 40, "unsafe_entries": 2, "modes": {"goal": 3, "explore": 30,
                                                                       "fallback": 7},
                           "return_certified_steps": 0, "uncertified_fallback_steps": 7,
                           "containment": {"checked": 40, "violations": 0},
                           "band_violations": 1,
                           "solve_time_s": {"median": 0.0123, "p95": 0.05, "max": 0.1}})
    import re

    lines = table.splitlines()
    starts = {re.match(r"  (\S+(?: \S+)*)\s{2,}(\S)", line).start(2) for line in lines}
    assert len(lines) == 9 and len(starts) == 1  # one aligned value column
    assert "NO (2 unsafe entries)" in table and "3 / 30 / 7" in table
    assert "12.3 / 50.0 / 100.0 ms" in table and "7 steps" in table


def test_the_summary_line_says_why_a_run_only_held():
    base = {"scenario": "q", "plant": "ode", "safe": True, "steps": 100, "unsafe_entries": 0,
            "held_steps": 96, "held_reasons": {"the climb nearest the goal was refused: x": 90,
                                               "the climb nearest the goal holds": 6}}
    line = summary_line({**base, "reached_goal": False})
    assert "held its station on 96 steps, why: the climb nearest the goal was refused: x (90 steps)" in line
    assert "held its station" not in summary_line({**base, "reached_goal": True})
