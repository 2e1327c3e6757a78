"""The ``safemm`` command line: exit codes, one-line errors, summary JSON, replay, and a
real run interrupted by SIGINT or SIGTERM whose logs are still readable."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safemm.cli import main

SAFEMM = [sys.executable, "-m", "safemm.cli"]
KEYS = {"scenario", "plant", "reached_goal", "steps", "unsafe_entries", "modes",
        "containment", "solve_time_s"}


def test_run_writes_summary_json_and_logs(tmp_path, capsys):
    out = tmp_path / "s.json"
    rc = main(["run", "car_paper", "--steps", "3", "--summary-json", str(out),
               "--rrd", str(tmp_path / "r.rrd"), "--mcap", str(tmp_path / "r.mcap"),
               "--no-progress"])
    assert rc == 0
    s = json.loads(out.read_text())
    assert KEYS <= set(s)
    assert set(s["modes"]) == {"goal", "explore", "fallback"}
    assert set(s["containment"]) == {"checked", "violations"}
    assert set(s["solve_time_s"]) == {"median", "p95", "max"}
    assert s["steps"] <= 3 and s["scenario"] == "car_paper" and s["plant"] == "ode"
    assert (tmp_path / "r.rrd").stat().st_size > 0 and (tmp_path / "r.mcap").stat().st_size > 0
    assert "car_paper (ode)" in capsys.readouterr().out
    rc = main(["replay", str(tmp_path / "r.mcap"), "--rrd", str(tmp_path / "replay.rrd")])
    assert rc == 0 and (tmp_path / "replay.rrd").stat().st_size > 0


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["run", "nosuch"], "nosuch"),
        (["run"], "SCENARIO"),
        (["run", "car_paper", "--steps", "0"], "--steps"),
        (["replay", "/nonexistent/run.mcap"], "/nonexistent/run.mcap"),
    ],
)
def test_bad_input_gives_one_line_error(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and needle in err and err.startswith("safemm: error:")


def test_misspelt_key_in_user_scenario_is_named(tmp_path, capsys):
    from safemm.scenario import load_scenario, scenario_to_toml

    text = scenario_to_toml(load_scenario("quad_paper")).replace("max_steps", "max_stpes")
    path = tmp_path / "mine.toml"
    path.write_text(text)
    assert main(["run", "--scenario", str(path), "--no-rrd", "--no-mcap"]) == 2
    err = capsys.readouterr().err
    assert "max_stpes" in err and "max_steps" in err


def test_user_scenario_file_runs(tmp_path, capsys):
    from safemm.scenario import load_scenario, scenario_to_toml

    path = tmp_path / "mine.toml"
    path.write_text(scenario_to_toml(load_scenario("quad_paper")).replace('name = "quad_paper"', 'name = "mine"'))
    out = tmp_path / "s.json"
    assert main(["run", "--scenario", str(path), "--steps", "2", "--no-rrd", "--no-mcap",
                 "--summary-json", str(out), "--no-progress"]) == 0
    assert json.loads(out.read_text())["scenario"] == "mine"


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_mid_run_leaves_readable_logs(tmp_path, sig, status):
    from mcap.reader import make_reader

    from safemm.scenario import load_scenario, scenario_to_toml

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from bench_long_run import unreachable

    # the goal walled in: the run cannot end before the signal, however fast the machine
    scn_path = tmp_path / "walled.toml"
    scn_path.write_text(scenario_to_toml(unreachable(load_scenario("car_paper"), 5000)))
    rrd, mcap, js = tmp_path / "run.rrd", tmp_path / "run.mcap", tmp_path / "s.json"
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    # compiled first, so that the signal meets steps and not a compile (once, in a CI
    # emulation on an empty cache, the run did not end within 60 s of SIGINT; not
    # reproduced in 16 runs since, warm or cold)
    subprocess.run(SAFEMM + ["run", "--scenario", str(scn_path), "--steps", "1", "--no-rrd",
                             "--no-mcap", "--no-progress"], env=env, capture_output=True,
                   timeout=1800, check=True)
    proc = subprocess.Popen(
        SAFEMM + ["run", "--scenario", str(scn_path), "--steps", "5000", "--rrd", str(rrd),
                  "--mcap", str(mcap), "--summary-json", str(js), "--no-progress"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    deadline = time.time() + 120
    while time.time() < deadline and (not mcap.exists() or mcap.stat().st_size < 60_000):
        time.sleep(0.2)
    start = mcap.stat().st_size  # the scene logged at begin (the car's road: ~110 kB)
    while time.time() < deadline and mcap.stat().st_size < start + 20_000:  # then steps
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before the signal"
    proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)  # the run's threads, dumped by faulthandler
        time.sleep(3)
        proc.kill()
        out, err = proc.communicate()
        pytest.fail("the run did not end within 60 s of the signal; its stderr ends:\n"
                    + err.decode(errors="replace")[-6000:])
    assert proc.returncode == status, err.decode()
    assert json.loads(js.read_text())["interrupted"] is True
    assert "INTERRUPTED" in out.decode() and "Traceback" not in err.decode()
    verify = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)],
                            capture_output=True, text=True)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        n = sum(1 for _ in reader.iter_messages())
    assert n > 0
    assert json.loads(meta["summary"]["interrupted"]) is True
    assert json.loads(meta["summary"]["steps"]) == json.loads(js.read_text())["steps"] > 0


def test_sim_scripts_entry_point(capsys):
    from safemm.cli import sim_main

    flags = ["--steps", "1", "--no-rrd", "--no-mcap", "--no-progress"]
    assert sim_main("car_paper", flags) == 0
    assert "car_paper (ode)" in capsys.readouterr().out
    assert sim_main("car", ["--scenario", "quad_paper", *flags]) == 0
    assert "quad_paper (ode)" in capsys.readouterr().out
