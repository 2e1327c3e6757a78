"""Nothing a user has is ever lost (issue 22): outputs that never overwrite a file the
command did not create, never an input or another output; contradictory flags refused;
writes that fail mid-run (``/dev/full``, a file-size limit standing in for a full disk, a
removed folder) end in one line and status 5 with the other outputs finalised; replay
tells "not an MCAP", "cut short" and "damaged" apart; and the first five minutes (the
README's commands exist, the glossary, how to open each file)."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import resource
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from safemm.cli import EXIT_CORRUPT, EXIT_CUT_SHORT, EXIT_INCOMPLETE, build_parser, main

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _fake_run import record_fake, rrd_verify

ROOT = Path(__file__).resolve().parent.parent
QUICK = ["run", "car_paper", "--steps", "1", "--no-progress", "--no-frames"]
FULL = Path("/dev/full")
needs_dev_full = pytest.mark.skipif(not FULL.exists(), reason="no /dev/full on this system")


def _hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _one_line_error(text: str, *needles: str) -> str:
    err = text.strip()
    assert err.count("\n") == 0 and err.startswith("safemm"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, (n, err)
    return err


@pytest.fixture
def no_run(monkeypatch):
    """Replace the run by a recorder: a check "before the run" must not reach it."""
    import safemm.loop as loop

    calls = []
    monkeypatch.setattr(loop, "run_scenario", lambda *a, **kw: calls.append(a) or {})
    return calls


@pytest.fixture
def precious(tmp_path) -> Path:
    p = tmp_path / "precious.bin"
    p.write_bytes(b"the only copy of a week of work\n" * 10)
    return p


@pytest.fixture(scope="module")
def good_mcap(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    record_fake("car", 2, None, path)
    return path


def _run_sub(argv: list[str], cwd: Path, timeout: float = 240, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run([sys.executable, "-m", "safemm.cli", *argv], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=timeout, **kw)


# -- 1. no output overwrites what the command did not create --------------------------------


@pytest.mark.parametrize("flags", [
    ["--no-mcap", "--rrd", "{p}"],  # version 1 overwrote it in silence
    ["--no-rrd", "--mcap", "{p}"],
    ["--no-rrd", "--no-mcap", "--summary-json", "{p}"],
])
def test_an_existing_file_is_never_an_output_without_force(precious, capsys, no_run, flags):
    before = _hash(precious)
    assert main([*QUICK, *(f.format(p=precious) for f in flags)]) == 2
    _one_line_error(capsys.readouterr().err, str(precious), "already exists", "--force")
    assert _hash(precious) == before and no_run == []


def test_force_replaces_an_existing_rrd(tmp_path, capsys):
    old = tmp_path / "old.rrd"
    old.write_bytes(b"an old recording")
    assert main([*QUICK, "--no-mcap", "--rrd", str(old), "--force"]) == 0
    assert old.read_bytes() != b"an old recording"
    rc, text = rrd_verify(old)
    assert rc == 0, text


def test_two_outputs_may_not_share_a_path(tmp_path, capsys, no_run):
    same = tmp_path / "same.out"
    assert main([*QUICK, "--rrd", str(same), "--mcap", str(same)]) == 2
    _one_line_error(capsys.readouterr().err, "--rrd", "--mcap", "same file")
    assert not same.exists() and no_run == []
    # also through a hard link of an existing (empty) file, and with --force
    a, b = tmp_path / "a.out", tmp_path / "b.out"
    a.write_bytes(b"")
    os.link(a, b)
    assert main([*QUICK, "--rrd", str(a), "--mcap", str(b), "--force"]) == 2
    _one_line_error(capsys.readouterr().err, "same file")
    assert no_run == []


def test_the_scenario_file_is_never_an_output_even_with_force(tmp_path, capsys, no_run):
    scn = tmp_path / "my.toml"
    shutil.copy(ROOT / "safemm" / "scenarios" / "car_paper.toml", scn)
    before = _hash(scn)
    for flag in ("--rrd", "--mcap", "--summary-json"):
        argv = ["run", "--scenario", str(scn), "--steps", "1", flag, str(scn), "--force"]
        argv += [] if flag == "--rrd" else ["--no-rrd"]
        argv += [] if flag == "--mcap" else ["--no-mcap"]
        assert main(argv) == 2
        _one_line_error(capsys.readouterr().err, flag, "the scenario file", str(scn))
    assert _hash(scn) == before and no_run == []


def test_replay_never_writes_over_its_input(good_mcap, capsys):
    before = _hash(good_mcap)
    for extra in ([], ["--force"]):  # version 1 replaced the MCAP by the .rrd, status 0
        assert main(["replay", str(good_mcap), "--rrd", str(good_mcap), *extra]) == 2
        _one_line_error(capsys.readouterr().err, "--rrd", "the MCAP", str(good_mcap))
    assert _hash(good_mcap) == before


def test_replay_keeps_an_existing_default_rrd_unless_force(good_mcap, tmp_path, capsys):
    mcap = tmp_path / "r.mcap"
    shutil.copy(good_mcap, mcap)
    default = mcap.with_suffix(".replay.rrd")
    default.write_bytes(b"made by hand")
    assert main(["replay", str(mcap)]) == 2
    _one_line_error(capsys.readouterr().err, str(default), "already exists")
    assert default.read_bytes() == b"made by hand"
    assert main(["replay", str(mcap), "--force"]) == 0
    rc, text = rrd_verify(default)
    assert rc == 0, text


def test_campaign_out_an_existing_file_is_one_line(precious, capsys):
    before = _hash(precious)
    code = main(["campaign", "run", str(ROOT / "campaigns" / "car_paper.toml"), "--out", str(precious),
                 "--episodes", "1", "--no-progress"])
    assert code == 2
    _one_line_error(capsys.readouterr().err, "--out", str(precious), "existing file")
    assert _hash(precious) == before


def test_campaign_report_out_keeps_an_existing_file_unless_force(precious, tmp_path, capsys):
    """``campaign report --out FILE``: an existing file is kept (one line, status 2) unless
    ``--force``; the campaign's own files are never an output, even with ``--force``."""
    folder = tmp_path / "car_paper"
    shutil.copytree(ROOT / "docs" / "campaigns" / "car_paper", folder)
    before = _hash(precious)
    assert main(["campaign", "report", str(folder), "--out", str(precious)]) == 2
    _one_line_error(capsys.readouterr().err, "--out", str(precious), "--force")
    assert _hash(precious) == before
    for own in ("episodes.parquet", "campaign.json"):
        kept = _hash(folder / own)
        assert main(["campaign", "report", str(folder), "--out", str(folder / own),
                     "--force"]) == 2
        _one_line_error(capsys.readouterr().err, "--out", "own files")
        assert _hash(folder / own) == kept
    assert main(["campaign", "report", str(folder), "--out", str(precious), "--force"]) == 0
    assert _hash(precious) != before


# -- 3. contradictory flags, --connect without a viewer ---------------------------------------


@pytest.mark.parametrize("argv, needles", [
    ([*QUICK, "--connect", "--serve"], ("--serve", "--connect")),
    ([*QUICK, "--rrd", "x.rrd", "--no-rrd"], ("--rrd", "--no-rrd")),
    ([*QUICK, "--rrd", "x.rrd", "--serve"], ("--rrd", "--serve")),
    ([*QUICK, "--mcap", "x.mcap", "--no-mcap"], ("--mcap", "--no-mcap")),
    ([*QUICK, "--foxglove", "0", "--no-mcap"], ("--foxglove", "--no-mcap")),
    ([*QUICK, "--steps", str(2**63)], ("--steps", str(2**63))),
    ([*QUICK, "--seed", str(2**64)], ("seed", str(2**64))),
    ([*QUICK, "--threads", "100000"], ("--threads", "100000")),
])
def test_contradictory_or_out_of_range_flags_are_refused(tmp_path, monkeypatch, capsys, no_run, argv, needles):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    _one_line_error(capsys.readouterr().err, *needles)
    assert no_run == [] and not list(tmp_path.iterdir())


def test_replay_rrd_and_serve_contradict(good_mcap, tmp_path, capsys):
    out = tmp_path / "x.rrd"
    assert main(["replay", str(good_mcap), "--rrd", str(out), "--serve"]) == 2
    _one_line_error(capsys.readouterr().err, "--rrd", "--serve")
    assert not out.exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_connect_without_a_viewer_fails_fast_in_one_line(capsys, no_run):
    port = _free_port()
    t0 = time.monotonic()
    assert main([*QUICK, "--no-rrd", "--no-mcap", "--connect", f"rerun+http://127.0.0.1:{port}/proxy"]) == 2
    assert time.monotonic() - t0 < 5.0  # version 1: 15 s, six lines of rerun's errors, status 0
    _one_line_error(capsys.readouterr().err, "--connect", f"127.0.0.1:{port}", "no rerun viewer")
    assert no_run == []


def test_connect_to_a_listening_address_passes_the_probe(capsys, no_run):
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        port = srv.getsockname()[1]
        assert main([*QUICK, "--no-rrd", "--no-mcap", "--connect", f"rerun+http://127.0.0.1:{port}/proxy"]) == 0
    assert len(no_run) == 1


# -- 2. writes that fail mid-run ---------------------------------------------------------------


@needs_dev_full
def test_rrd_on_a_full_disk_is_reported_and_the_mcap_finalised(tmp_path):
    mcap = tmp_path / "ok.mcap"
    p = _run_sub([*QUICK, "--rrd", str(FULL), "--mcap", str(mcap)], tmp_path)
    assert p.returncode == EXIT_INCOMPLETE == 5, p.stderr
    assert "Traceback" not in p.stderr and "ERROR" not in p.stderr, p.stderr
    err = [line for line in p.stderr.splitlines() if line.startswith("safemm: error:")]
    assert len(err) == 1 and "--rrd /dev/full is INCOMPLETE" in err[0], p.stderr
    assert "INCOMPLETE: --rrd /dev/full" in p.stdout.splitlines()[-1]
    wrote = [line for line in p.stderr.splitlines() if line.startswith("wrote")]
    assert wrote == [f"wrote {mcap}"], p.stderr  # the failed file is never reported as written
    from safemm.logging import read_run

    run = read_run(mcap)
    assert not run.truncated and len(run.steps) == 1


@needs_dev_full
def test_mcap_on_a_full_disk_is_reported_and_the_rrd_finalised(tmp_path):
    rrd = tmp_path / "ok.rrd"
    p = _run_sub([*QUICK, "--rrd", str(rrd), "--mcap", str(FULL)], tmp_path)
    assert p.returncode == EXIT_INCOMPLETE, p.stderr
    assert "Traceback" not in p.stderr and "error logging message" not in p.stderr, p.stderr
    err = [line for line in p.stderr.splitlines() if line.startswith("safemm: error:")]
    assert len(err) == 1 and "--mcap /dev/full is INCOMPLETE" in err[0], p.stderr
    assert f"wrote {rrd}" in p.stderr and "Foxglove: open" not in p.stderr
    rc, text = rrd_verify(rrd)
    assert rc == 0, text


@needs_dev_full
def test_summary_json_on_a_full_disk_prints_the_summary(tmp_path):
    p = _run_sub([*QUICK, "--no-rrd", "--no-mcap", "--summary-json", str(FULL)], tmp_path)
    assert p.returncode == EXIT_INCOMPLETE, p.stderr
    assert "Traceback" not in p.stderr
    _one_line_error(p.stderr.splitlines()[-1], "--summary-json /dev/full", "standard output")
    out = p.stdout
    summary = json.loads(out[out.index("\n{") + 1:])  # the summary is not lost
    assert summary["scenario"] == "car_paper" and summary["steps"] == 1


@needs_dev_full
def test_replay_to_a_full_disk_is_one_line(good_mcap, tmp_path):
    p = _run_sub(["replay", str(good_mcap), "--rrd", str(FULL)], tmp_path)
    assert p.returncode == EXIT_INCOMPLETE, p.stderr
    assert "Traceback" not in p.stderr
    err = [line for line in p.stderr.splitlines() if line.startswith("safemm: error:")]
    assert len(err) == 1 and "/dev/full" in err[0], p.stderr
    assert "wrote" not in p.stderr


def _limit_file_size(limit: int):
    def apply():  # Python ignores SIGXFSZ: a write past the limit fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


@pytest.fixture(scope="module")
def warm_car_paper():
    """car_paper's kernels compiled and cached before a run under a file-size limit, which
    would stop the run's own process from writing the compile caches (a cold compile then
    runs on every start: minutes on a loaded machine)."""
    from safemm.loop import _bound_for, build_episode
    from safemm.scenario import load_scenario

    ep = build_episode(load_scenario("car_paper"))
    ep.planner.warm_up(np.array(ep.scenario.x0, float), _bound_for(ep),
                       lambda z: ep.gp.predict(z)[1])


def test_a_disk_that_fills_mid_run_leaves_the_rrd_unreported(tmp_path, warm_car_paper):
    """A file-size limit stands in for a disk that fills while the run writes: the .rrd's
    first writes succeed, a later one fails (version 1: status 0, "wrote x.rrd", and a
    file that fails `rerun rrd verify`)."""
    rrd, js = tmp_path / "big.rrd", tmp_path / "s.json"
    p = _run_sub(["run", "car_paper", "--steps", "3", "--no-progress", "--no-mcap", "--rrd", str(rrd),
                  "--summary-json", str(js)], tmp_path, preexec_fn=_limit_file_size(200_000))
    assert p.returncode == EXIT_INCOMPLETE, p.stderr
    assert "Traceback" not in p.stderr and "ERROR" not in p.stderr, p.stderr
    err = [line for line in p.stderr.splitlines() if line.startswith("safemm: error:")]
    assert len(err) == 1 and f"--rrd {rrd} is INCOMPLETE" in err[0], p.stderr
    assert 0 < rrd.stat().st_size <= 200_000  # it did start: the failure came mid-run
    assert f"wrote {js}" in p.stderr and f"wrote {rrd}" not in p.stderr
    summary = json.loads(js.read_text())  # the other output is complete, and names the file
    assert summary["incomplete_outputs"] == {"--rrd": str(rrd)}


def test_a_folder_removed_mid_run_is_reported(tmp_path, monkeypatch, capsys):
    import safemm.loop as loop

    folder = tmp_path / "out"
    folder.mkdir()
    real = loop.run_scenario

    def run_and_remove(scn, **kw):
        step = kw["on_step"]

        def on_step(rec):
            step(rec)
            shutil.rmtree(folder, ignore_errors=True)

        return real(scn, **{**kw, "on_step": on_step})

    monkeypatch.setattr(loop, "run_scenario", run_and_remove)
    rrd, mcap = folder / "a.rrd", folder / "a.mcap"
    assert main([*QUICK, "--rrd", str(rrd), "--mcap", str(mcap)]) == EXIT_INCOMPLETE
    err = capsys.readouterr().err
    assert "removed during the run" in err and "wrote" not in err and "Traceback" not in err


# -- 4. input files ------------------------------------------------------------------------------


def test_replay_tells_not_an_mcap_cut_short_and_damaged_apart(good_mcap, tmp_path, capsys):
    rrd = tmp_path / "a.rrd"
    assert main(["replay", str(good_mcap), "--rrd", str(rrd)]) == 0
    capsys.readouterr()
    cases = {
        "rrd.mcap": (rrd.read_bytes(), 2, "not an MCAP file but a rerun recording"),
        "random.mcap": (bytes(range(256)) * 8, 2, "not an MCAP file"),
        "magic.mcap": (good_mcap.read_bytes()[:8], EXIT_CUT_SHORT, "cut short"),
        "half-magic.mcap": (good_mcap.read_bytes()[:5], EXIT_CUT_SHORT, "cut short"),
        "empty.mcap": (b"", EXIT_CUT_SHORT, "cut short"),
        "header.mcap": (good_mcap.read_bytes()[:40], EXIT_CUT_SHORT, "cut short"),
    }
    data = bytearray(good_mcap.read_bytes())
    data[len(data) // 2] ^= 0xFF
    cases["damaged.mcap"] = (bytes(data), EXIT_CORRUPT, "corrupted")
    for name, (content, code, says) in cases.items():
        path = tmp_path / name
        path.write_bytes(content)
        out = tmp_path / (name + ".rrd")
        assert main(["replay", str(path), "--rrd", str(out)]) == code, name
        _one_line_error(capsys.readouterr().err, str(path), says)
        assert not out.exists(), name


def _scenario_text() -> str:
    return (ROOT / "safemm" / "scenarios" / "car_paper.toml").read_text()


def test_a_byte_order_mark_is_accepted(tmp_path):
    from safemm.scenario import load_scenario

    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + _scenario_text().encode())
    assert load_scenario(path) == load_scenario("car_paper")


@pytest.mark.parametrize("content, says", [
    (bytes(range(128, 256)) * 4, "not a text (UTF-8) file"),
    (b"name = \"x\"\x00\x00", "NUL bytes"),
])
def test_a_binary_scenario_is_one_line_naming_the_file(tmp_path, capsys, no_run, content, says):
    path = tmp_path / "binary.toml"
    path.write_bytes(content)
    assert main(["run", "--scenario", str(path), "--steps", "1"]) == 2
    _one_line_error(capsys.readouterr().err, str(path), says)


def _edited(tmp_path: Path, table: str, lo: str, hi: str) -> Path:
    lines = _scenario_text().splitlines()
    i = next(j for j, line in enumerate(lines) if line.startswith(f"[{table}]"))
    lines[i + 1], lines[i + 2] = f"lo = {lo}", f"hi = {hi}"
    path = tmp_path / f"{table}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("table, lo, hi, says", [
    ("goal", "[5, -5, 0, -15]", "[7, 5, 0, 15]", "goal.lo[2] (psi) = goal.hi = 0.0"),
    ("safe", "[-2, -5, -6, 0]", "[0, 5, 6, 0]", "safe.lo[3] (v) = safe.hi = 0.0"),
])
def test_a_zero_width_goal_or_safe_box_is_refused(tmp_path, capsys, no_run, table, lo, hi, says):
    path = _edited(tmp_path, table, lo, hi)
    assert main(["run", "--scenario", str(path), "--steps", "1", "--no-rrd", "--no-mcap"]) == 2
    _one_line_error(capsys.readouterr().err, str(path), "zero width", says)
    assert no_run == []


def test_a_free_component_is_not_a_zero_width_one(tmp_path):
    from safemm.scenario import load_scenario

    path = _edited(tmp_path, "goal", '[5, -5, "-inf", -15]', '[7, 5, "inf", 15]')
    assert load_scenario(path).goal.hi[2] == float("inf")


@pytest.mark.parametrize("key, value, ok", [
    ("max_steps", 2**63 - 1, True), ("max_steps", 2**63, False), ("seed", 10**30, False),
])
def test_integer_keys_have_the_int64_range(tmp_path, key, value, ok):
    from safemm.scenario import ScenarioError, load_scenario

    text = re.sub(rf"(?m)^{key} = .*$", f"{key} = {value}", _scenario_text())
    path = tmp_path / "int.toml"
    path.write_text(text)
    if ok:
        assert getattr(load_scenario(path), key) == value
    else:
        with pytest.raises(ScenarioError, match=rf"{key} = {value} is out of range.*int64"):
            load_scenario(path)


# -- 5. the first five minutes ---------------------------------------------------------------------


def test_the_end_of_a_run_says_how_to_open_each_file(tmp_path, capsys):
    rrd, mcap = tmp_path / "a.rrd", tmp_path / "a.mcap"
    assert main([*QUICK, "--rrd", str(rrd), "--mcap", str(mcap)]) == 0
    err = capsys.readouterr().err
    assert f"rerun {rrd}" in err and f"Foxglove: open {mcap}" in err and "safemm layout car" in err
    assert str(ROOT / "docs" / "glossary.md") in err


def test_the_glossary_explains_every_term_of_the_summary_table():
    from safemm.cli import summary_table

    text = (ROOT / "docs" / "glossary.md").read_text().lower()
    table = summary_table({"steps": 1, "modes": {}, "solve_time_s": {}})
    for line in table.splitlines():
        term = re.split(r"\s{2,}", line.strip())[0].split(" / ")[0]
        assert term.lower() in text, term
    for term in ("containment", "band violation", "certified return", "uncertified", "goal", "explore",
                 "fallback", "INCOMPLETE"):
        assert term.lower() in text, term
    readme = (ROOT / "README.md").read_text()
    assert "docs/glossary.md" in readme


def test_help_lists_campaign_and_the_new_exit_status(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "campaign" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    assert f"{EXIT_INCOMPLETE}    an output could not be completely written" in out and "--force" in out
    with pytest.raises(SystemExit) as exc:
        main(["run", "--version"])
    assert exc.value.code == 0
    with pytest.raises(SystemExit) as exc:
        main(["campaign", "--help"])
    assert exc.value.code == 0 and "record" in capsys.readouterr().out


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return next(a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings}


def test_every_command_and_flag_the_readme_names_exists():
    """The `safemm ...` invocations (code blocks and inline code) of the README and of
    every document under docs/, and the flags of the README's "Running, watching,
    replaying" section, exist in the parsers."""
    from safemm.campaign.cli import build_parser as campaign_parser

    readme = (ROOT / "README.md").read_text()
    docs = "\n".join(p.read_text() for p in sorted((ROOT / "docs").rglob("*.md"))
                     if "wip" not in p.parts)
    subs = _subparsers(build_parser())
    camp = _subparsers(campaign_parser())
    text = readme + "\n" + docs
    snippets = re.findall(r"(?m)^ {4}(safemm [^\n#]*)", text) + re.findall(r"`(safemm [^`]*)`", text)
    assert len(snippets) > 30
    checked = 0
    for snip in snippets:
        words = snip.split()
        if len(words) < 2 or not re.fullmatch(r"[a-z]+", words[1]):
            continue
        assert words[1] in subs, snip
        parser = subs[words[1]]
        if words[1] == "campaign" and len(words) > 2 and words[2] in camp:
            parser = camp[words[2]]
        for flag in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", snip):
            assert flag in _options(parser), (flag, snip)
            checked += 1
    assert checked > 10
    section = readme.split("## Running, watching, replaying")[1].split("\n## ")[0]
    known = _options(subs["run"]) | _options(subs["replay"]) | _options(subs["list"])
    for flag in set(re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", section)):
        assert flag in known, flag


def test_stale_references_are_gone():
    from safemm.scenario import builtin_scenarios

    schema = (ROOT / "docs" / "scenario_schema.md").read_text()
    assert f"builtin_scenarios()                 # {builtin_scenarios()}" in schema
    assert (ROOT / "docs" / "case_studies.md").is_file()  # what every "case_studies.md" cites
    assert "`case_studies.md`" not in schema


def test_the_compile_notice_states_the_measured_time_and_counts(monkeypatch):
    """Without a terminal version 1 said nothing for minutes; now a line every
    ``every_s`` seconds, and what the compile took once the kernels are loaded."""
    import io

    from safemm.cli import COLD_COMPILE_NOTE, _CompileNotice

    assert re.search(r"measured \d", COLD_COMPILE_NOTE)
    stream = io.StringIO()
    notice = _CompileNotice("quad", stream=stream, every_s=0.05).start()
    time.sleep(0.3)
    notice.done()
    notice.done()  # idempotent
    lines = stream.getvalue().splitlines()
    assert COLD_COMPILE_NOTE in lines[0] and "compiles the rollout kernels" in lines[0]
    assert sum("still compiling" in line for line in lines) >= 2
    assert re.fullmatch(r"  kernels compiled and loaded in \d+ s", lines[-1])


def test_a_campaign_file_with_a_bom_loads_and_a_binary_one_is_named(tmp_path, capsys):
    from safemm.campaign.spec import load_spec

    src = ROOT / "campaigns" / "car_paper.toml"
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + src.read_bytes())
    assert load_spec(bom).key == load_spec(src).key
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(128, 256)))
    assert main(["campaign", "run", str(binary), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    _one_line_error(capsys.readouterr().err, str(binary), "not a text (UTF-8) file")


def test_every_relative_link_of_the_readme_and_docs_resolves():
    """A newcomer follows the README's links one click into docs/: every relative link
    (and image) of README.md and docs/*.md names a file that exists."""
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    checked = 0
    for page in pages:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            path = (page.parent / target.split("#")[0]).resolve()
            assert path.exists(), f"{page.relative_to(ROOT)}: {target}"
            checked += 1
    assert checked > 40
