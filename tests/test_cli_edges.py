"""The command line's rough edges (issue 11): --version, the paths written, the served
URL, outputs checked before the run (exit 2, one line), unique log names, --summary-json
to standard output, scenario names that would leave logs/, the sims' --help, and the
compile notice only on a cold kernel cache."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import safemm.logging as slog
from safemm.cli import kernel_cache_cold, main

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import rrd_verify

ROOT = Path(__file__).resolve().parent.parent
QUICK = ["run", "car_paper", "--steps", "1", "--no-progress"]


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    from safemm import __version__

    assert capsys.readouterr().out.strip() == f"safemm {__version__}"


def test_the_paths_written_are_printed(tmp_path, capsys):
    rrd, mcap, js = tmp_path / "a.rrd", tmp_path / "a.mcap", tmp_path / "a.json"
    assert main([*QUICK, "--rrd", str(rrd), "--mcap", str(mcap), "--summary-json", str(js)]) == 0
    err = capsys.readouterr().err
    assert f"wrote {rrd}, {mcap}, {js}" in err


@pytest.fixture
def no_run(monkeypatch):
    """Replace the run by a recorder: a check "before the run" must not reach it."""
    import safemm.loop as loop

    calls = []
    monkeypatch.setattr(loop, "run_scenario", lambda *a, **kw: calls.append(a) or {})
    return calls


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("safemm: error:"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, (n, err)
    return err


def test_an_existing_mcap_fails_up_front_and_is_left_intact(tmp_path, capsys, no_run):
    mcap = tmp_path / "old.mcap"
    mcap.write_bytes(b"precious")
    assert main([*QUICK, "--mcap", str(mcap), "--no-rrd"]) == 2
    _one_line_error(capsys, str(mcap), "exists")
    assert mcap.read_bytes() == b"precious" and no_run == []


@pytest.mark.parametrize("flag", ["--rrd", "--mcap", "--summary-json"])
def test_an_unwritable_output_fails_up_front(tmp_path, capsys, no_run, flag):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    bad = blocker / "sub" / "out.bin"  # its "folder" is a regular file
    argv = [*QUICK, flag, str(bad)]
    argv += [] if flag == "--rrd" else ["--no-rrd"]
    argv += [] if flag == "--mcap" else ["--no-mcap"]
    assert main(argv) == 2
    _one_line_error(capsys, flag, str(bad), "not a directory")
    assert no_run == [] and blocker.read_text() == "x"


def test_an_output_that_is_a_directory_fails_up_front(tmp_path, capsys, no_run):
    assert main([*QUICK, "--no-rrd", "--no-mcap", "--summary-json", str(tmp_path)]) == 2
    _one_line_error(capsys, "--summary-json", "is a directory")
    assert no_run == []


def test_an_unwritable_log_folder_fails_up_front(tmp_path, capsys, monkeypatch, no_run):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    monkeypatch.setattr(slog, "LOG_DIR", blocker / "logs")
    assert main(QUICK) == 2
    _one_line_error(capsys, str(blocker / "logs"))
    assert no_run == []


def test_a_bad_connect_url_fails_up_front(capsys, no_run):
    assert main([*QUICK, "--no-rrd", "--no-mcap", "--connect", "not a url"]) == 2
    _one_line_error(capsys, "--connect", "'not a url'")
    assert no_run == []


def test_default_log_names_are_unique_within_the_same_second(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(slog, "_stamp", lambda: "20260101-000000")
    a, b = slog.default_rrd_path("app"), slog.default_rrd_path("app")
    assert a != b and a.is_file() and b.is_file()
    a.unlink()
    b.unlink()
    for _ in range(2):
        assert main(QUICK) == 0
    rrds = sorted((tmp_path / "logs").glob("*.rrd"))
    mcaps = sorted((tmp_path / "logs").glob("*.mcap"))
    assert [p.name for p in rrds] == ["safemm-car_paper-20260101-000000-2.rrd", "safemm-car_paper-20260101-000000.rrd"]
    assert len(mcaps) == 2 and len({p.name for p in mcaps}) == 2
    for p in rrds:
        rc, out = rrd_verify(p)
        assert rc == 0, out
    for p in mcaps:
        assert slog.read_run(p).steps and not slog.read_run(p).truncated


def test_summary_json_dash_writes_json_to_stdout(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main([*QUICK, "--no-rrd", "--no-mcap", "--summary-json", "-"]) == 0
    out, err = capsys.readouterr()
    s = json.loads(out)  # standard output holds the JSON and nothing else
    assert s["scenario"] == "car_paper" and s["steps"] == 1
    assert "car_paper (ode)" in err and not (tmp_path / "-").exists()


def test_a_scenario_name_with_dotdot_stays_in_logs(tmp_path, monkeypatch, capsys):
    from safemm.scenario import load_scenario, scenario_to_toml

    work = tmp_path / "a" / "work"
    work.mkdir(parents=True)
    toml = work / "evil.toml"
    toml.write_text(scenario_to_toml(load_scenario("car_paper")).replace('name = "car_paper"', 'name = "../../escape"'))
    monkeypatch.chdir(work)
    assert main(["run", "--scenario", str(toml), "--steps", "1", "--no-progress"]) == 0
    written = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    assert len(written) == 3, written  # the scenario and the two logs
    for p in written:
        assert p.parts[:2] == ("a", "work"), written
    assert {p.suffix for p in (work / "logs").iterdir()} == {".rrd", ".mcap"}


def test_sims_help_shows_only_what_the_script_accepts():
    script = ROOT / "sims" / "quadrotor_wind.py"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    out = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    usage = out.stdout.split("\n\n")[0]
    assert "SCENARIO" not in usage and "--scenario NAME|FILE.toml" in out.stdout and "default quad" in out.stdout
    assert "exit status" in out.stdout
    bad = subprocess.run([sys.executable, str(script), "quad"], capture_output=True, text=True, env=env, timeout=60)
    assert bad.returncode == 2 and "unrecognized arguments: quad" in bad.stderr


def test_compile_notice_only_on_a_cold_kernel_cache(tmp_path, capsys, monkeypatch):
    assert main(["run", "car_paper", "--steps", "1", "--no-rrd", "--no-mcap"]) == 0  # loads or fills the cache
    capsys.readouterr()
    assert kernel_cache_cold() is False
    assert main(["run", "car_paper", "--steps", "1", "--no-rrd", "--no-mcap"]) == 0
    assert "compiles" not in capsys.readouterr().err
    # an empty cache folder is cold (numba looks in NUMBA_CACHE_DIR first)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty-cache")}
    probe = subprocess.run([sys.executable, "-c", "from safemm.cli import kernel_cache_cold; print(kernel_cache_cold())"],
                           capture_output=True, text=True, env=env, timeout=120, cwd=ROOT)
    assert probe.stdout.strip() == "True", probe.stderr
    # and then the notice is printed (the run itself is replaced: compiling takes ~25 s)
    import safemm.cli as cli
    import safemm.loop as loop

    monkeypatch.setattr(cli, "kernel_cache_cold", lambda: True)
    monkeypatch.setattr(loop, "run_scenario", lambda *a, **kw: {"scenario": "car_paper", "plant": "ode", "steps": 0,
                                                                  "unsafe_entries": 0})
    assert main(["run", "car_paper", "--no-rrd", "--no-mcap"]) == 0
    assert "compiles the rollout kernels" in capsys.readouterr().err


def test_serve_prints_the_viewer_url(tmp_path):
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "safemm.cli", *QUICK, "--serve", "--no-mcap"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    lines = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            if "press Ctrl-C" in line:
                break
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = "".join(lines)
    assert "serving the recording: open http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F" in text, text
    assert "rerun --connect rerun+http://" in text
    assert proc.returncode == 0


def test_replay_to_an_unwritable_rrd_fails_in_one_line(tmp_path, capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _fake_run import record_fake

    mcap = tmp_path / "r.mcap"
    record_fake("car", 2, None, mcap)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert main(["replay", str(mcap), "--rrd", str(blocker / "out.rrd")]) == 2
    _one_line_error(capsys, "--rrd", str(blocker / "out.rrd"))


def test_file_stems_and_connect_urls():
    assert slog.safe_file_stem("../../x") == "_.._x" and "/" not in slog.safe_file_stem("a/b\\c d")
    assert slog.safe_file_stem("...") == "run" and slog.safe_file_stem("quad_paper-2") == "quad_paper-2"
    with pytest.raises(TypeError, match="string"):
        slog.safe_file_stem(None)
    slog.check_connect(None)
    slog.check_connect("default")
    slog.check_connect("rerun+http://127.0.0.1:9876/proxy")
    for bad in ("not a url", "localhost:9876", "http://x", ""):
        with pytest.raises(ValueError, match="--connect"):
            slog.check_connect(bad)


@pytest.mark.parametrize("key, value, says", [
    ("horizon", "100000", "GiB of tubes per search"),
    ("substeps", "60000", "GiB of tubes per search"),
    ("h", "1e300", "longer than 3600 s"),
])
def test_sizes_a_run_cannot_hold_exit_2_in_one_line(tmp_path, capsys, key, value, says):
    """Version 1 ran out of memory (huge horizon / substeps) or produced NaN boxes
    (h = 1e300) mid-run; now the run does not start: exit 2, one line naming the value,
    no log written."""
    from safemm.scenario import load_scenario, scenario_to_toml

    text = scenario_to_toml(load_scenario("quad_paper"))
    lines = [f"{key} = {value}" if line.split("=")[0].strip() == key else line
             for line in text.splitlines()]
    path = tmp_path / "big.toml"
    path.write_text("\n".join(lines) + "\n")
    mcap = tmp_path / "never.mcap"
    assert main(["run", "--scenario", str(path), "--no-rrd", "--mcap", str(mcap)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0] and value.replace("1e300", "1e+300") in err[0]
    assert not mcap.exists()
