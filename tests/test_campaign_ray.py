"""Campaigns on a local Ray instance (2 CPUs): end to end, resume without running an
episode twice, a killed worker's episode retried then recorded as an error, SIGTERM
keeping the finished rows. Tiny episodes: 3 steps of the paper's car, small searches."""

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from safemm.campaign.results import ResultStore
from safemm.campaign.runner import run_campaign
from safemm.campaign.spec import load_spec

TINY = """scenario = "car_paper"
[overrides]
max_steps = 3
planner = {{ candidates = 32, iterations = 2, elite = 8, polish_candidates = 64, polish_iterations = 1 }}
[campaign]
name = "tiny"
episodes = {episodes}
seed = 5
[campaign.start]
dims = [0, 1]
lo = [-1.9, -1.0]
hi = [-1.1, 1.0]
[campaign.truth]
kind = "gp_prior"
[campaign.obstacles]
shift = 0.2
[campaign.observations]
count = 6
[campaign.record]
failures = 1
slowest = 1
unreached = 0
"""


def _spec(tmp_path: Path, episodes: int):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.format(episodes=episodes))
    return load_spec(path)


@pytest.fixture(scope="module")
def local_ray(tmp_path_factory):
    import ray

    from safemm.campaign.episodes import run_episode

    # one episode in this process first: the rollout kernels compile once (a cold cache on
    # a fresh clone) and both workers load them, instead of each compiling its own
    run_episode(_spec(tmp_path_factory.mktemp("warm"), 1), 0)

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


def test_small_campaign_end_to_end_and_resume(tmp_path, local_ray):
    spec = _spec(tmp_path, 8)
    out = tmp_path / "out"
    events = []

    def on_event(kind, **data):
        events.append((kind, data))

    first = run_campaign(spec, out, workers=2, limit=3, progress=False, on_event=on_event)
    assert (first.ran, first.remaining, first.workers) == (3, 5, 2)
    assert ResultStore(out).finished() == {0, 1, 2}
    second = run_campaign(spec, out, workers=2, progress=False, on_event=on_event)
    assert (second.done_before, second.ran, second.remaining) == (3, 5, 0)
    dispatched = Counter(d["episode"] for k, d in events if k == "dispatch")
    assert dispatched == Counter(range(8))  # none run twice, none lost
    rows = ResultStore(out).read().to_pylist()
    assert [r["episode"] for r in rows] == list(range(8))
    assert all(r["status"] == "ok" and r["attempts"] == 1 for r in rows)
    assert all(r["steps"] == 3 and r["containment_checked"] > 0 for r in rows)
    assert len({r["worker"] for r in rows}) >= 2  # both actors worked
    assert all(r["plan_median_s"] > 0 and r["step_wall_max_s"] >= r["step_wall_median_s"] for r in rows)
    assert len({r["truth_seed"] for r in rows}) == 8
    # a third invocation has nothing to do
    third = run_campaign(spec, out, workers=2, progress=False, on_event=on_event)
    assert third.ran == 0 and third.workers == 0
    # the same rows come out of a sequential re-run of an episode (determinism)
    from safemm.campaign.episodes import run_episode

    again = run_episode(spec, 4)
    for key in ("reached", "steps", "mode_explore", "unsafe_entries", "containment_violations", "truth_abs_max"):
        assert again[key] == rows[4][key], key


def test_killed_worker_is_retried_then_recorded_as_error(tmp_path, local_ray):
    spec = _spec(tmp_path, 4)
    out = tmp_path / "out"
    kills = []

    def on_event(kind, **data):
        # kill the worker that was just handed episode 1 (first attempt only) and episode
        # 2 (both attempts)
        if kind == "dispatch" and (data["episode"], data["attempt"]) in {(1, 1), (2, 1), (2, 2)}:
            os.kill(data["pid"], signal.SIGKILL)
            kills.append((data["episode"], data["attempt"]))

    run = run_campaign(spec, out, workers=2, progress=False, on_event=on_event)
    assert sorted(kills) == [(1, 1), (2, 1), (2, 2)]
    assert (run.ran, run.errors, run.retried, run.remaining) == (4, 1, 2, 0)
    rows = {r["episode"]: r for r in ResultStore(out).read().to_pylist()}
    assert rows[1]["status"] == "ok" and rows[1]["attempts"] == 2
    assert rows[2]["status"] == "error" and rows[2]["attempts"] == 2
    assert "worker died 2 times" in rows[2]["error"]
    assert rows[0]["attempts"] == rows[3]["attempts"] == 1
    # the error row keeps the episode's draws
    assert rows[2]["truth_seed"] is not None and len(rows[2]["x0"]) == 4
    # --retry-errors runs it again (no kill now) and the new row replaces the error
    again = run_campaign(spec, out, workers=1, retry_errors=True, progress=False)
    assert again.ran == 1
    assert ResultStore(out).read().to_pylist()[2]["status"] == "ok"


def test_sigterm_keeps_finished_rows_and_the_cli_resumes(tmp_path):
    spec_path = tmp_path / "tiny.toml"
    spec_path.write_text(TINY.format(episodes=14))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "safemm.campaign.cli", "run", str(spec_path), "--out", str(out),
           "--workers", "1", "--flush-every", "0", "--no-progress", "--no-record", "--no-report"]
    env = dict(os.environ, MUJOCO_GL="egl")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    store = ResultStore(out)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if store.parts.is_dir() and len(list(store.parts.glob("part-*.parquet"))) >= 2:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    assert "INTERRUPTED, finished rows kept" in stdout
    kept = store.finished()
    assert 2 <= len(kept) < 14 and store.table_path.is_file()
    assert not (out / ".lock").exists()
    before = {r["episode"]: r["finished_at"] for r in store.read().to_pylist()}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = store.read().to_pylist()
    assert [r["episode"] for r in rows] == list(range(14))
    # the rows finished before the interrupt were kept, not run again
    assert all(r["finished_at"] == before[r["episode"]] for r in rows if r["episode"] in before)
    assert f"{14 - len(kept)} episodes run" in done.stdout
