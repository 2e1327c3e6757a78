"""``safemm campaign``: run, record and report campaigns.

    safemm campaign run campaigns/car_paper.toml --out docs/campaigns/car_paper
    safemm campaign run SPEC --limit 200           # a chunk; run again to resume
    safemm campaign run SPEC --address auto        # on an existing Ray cluster
    safemm campaign record DIR --episode 12        # re-run one with .rrd / .mcap
    safemm campaign report DIR                     # DIR/report.html, DIR/summary.json

Campaigns need the ``campaign`` extra (Ray, PyArrow, Matplotlib):
``pip install -e '.[campaign]'`` in a checkout, ``pip install 'safemm[campaign]'``
otherwise; without it every action stops with one line saying so.

Exit status: 0 done, 2 bad input (or the extra missing), 130 interrupted (the finished
rows are kept).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import sys
from pathlib import Path

__all__ = ["main", "build_parser", "missing_extra"]

EXTRA = ("ray", "pyarrow", "matplotlib")
"""The modules of the ``campaign`` extra (pyproject.toml)."""


def missing_extra() -> list[str]:
    """The modules of the ``campaign`` extra that are not installed."""
    return [name for name in EXTRA if importlib.util.find_spec(name) is None]


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``safemm campaign``."""
    p = argparse.ArgumentParser(prog="safemm campaign", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="action", required=True)
    r = sub.add_parser("run", help="run (or resume) a campaign on Ray")
    r.add_argument("spec", metavar="SPEC.toml", help="campaign file (or NAME for campaigns/NAME.toml)")
    r.add_argument("--out", type=Path, help="results folder (default logs/campaigns/<name>)")
    r.add_argument("--address", help="Ray cluster address (auto, HOST:PORT); default: a local instance")
    r.add_argument("--workers", type=int, help="worker actors (default: all CPUs of the instance)")
    r.add_argument("--limit", type=int, help="run at most this many new episodes (a chunk)")
    r.add_argument("--episodes", type=int, help="override the spec's number of episodes")
    r.add_argument("--retry-errors", action="store_true", help="re-run episodes whose row is an error")
    r.add_argument("--no-record", action="store_true", help="do not re-run the worst episodes with recordings")
    r.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    r.add_argument("--no-progress", action="store_true", help="no progress line")
    r.add_argument("--flush-every", type=float, default=5.0, metavar="S",
                   help="write finished rows at least every S seconds (default 5)")
    rec = sub.add_parser("record", help="re-run episodes with .rrd and .mcap recordings")
    rec.add_argument("folder", type=Path, metavar="DIR")
    rec.add_argument("--episode", type=int, nargs="+", help="episode numbers (default: the worst)")
    rec.add_argument("--no-frames", action="store_true", help="no camera frames (MuJoCo)")
    rec.add_argument("--overwrite", action="store_true", help="record again episodes that have files")
    rep = sub.add_parser("report", help="write DIR/report.html and DIR/summary.json")
    rep.add_argument("folder", type=Path, metavar="DIR")
    rep.add_argument("--out", type=Path, help="HTML file (default DIR/report.html, rewritten)")
    rep.add_argument("--force", action="store_true",
                     help="let --out replace an existing file")
    rep.add_argument("--json", action="store_true", help="also print the summary as JSON")
    return p


def _spec_of_folder(folder: Path):
    """The campaign of a results folder, rebuilt from the payload in its campaign.json."""
    from safemm.campaign.results import ResultStore
    from safemm.campaign.spec import spec_from_payload

    meta = ResultStore(folder).meta()
    if "payload" not in meta:
        raise FileNotFoundError(f"{folder} is not a campaign results folder (no campaign.json)")
    spec = dataclasses.replace(spec_from_payload(meta["payload"]), episodes=int(meta["episodes"]))
    if spec.key != meta.get("key"):
        raise ValueError(f"{folder}: the campaign rebuilt with this code has key {spec.key}, "
                         f"not the folder's {meta.get('key')} (the scenario format changed)")
    return spec


def _check_folder(folder: Path) -> None:
    """Raise ValueError (naming ``--out``) unless ``folder`` can hold a campaign's
    results: a folder (a new one, or one to resume), never an existing file."""
    anc = Path(folder)
    if anc.exists() and not anc.is_dir():
        raise ValueError(f"--out {folder} is an existing file, not a results folder: choose a folder "
                         "(a new one, or one to resume)")
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise ValueError(f"--out {folder}: {anc} is a file, not a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise ValueError(f"--out {folder}: the folder {anc} is not writable")


def _run(args) -> int:
    from safemm.campaign.record import record_episodes, select_worst
    from safemm.campaign.report import terminal_lines, write_report
    from safemm.campaign.results import ResultStore
    from safemm.campaign.runner import run_campaign
    from safemm.campaign.spec import load_spec

    spec = load_spec(args.spec)
    if args.episodes is not None:
        if args.episodes < 1:
            raise ValueError(f"--episodes must be positive, got {args.episodes}")
        spec = dataclasses.replace(spec, episodes=args.episodes)
    for name in ("workers", "limit"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise ValueError(f"--{name} must be positive, got {v}")
    folder = args.out or Path("logs") / "campaigns" / spec.name
    _check_folder(folder)
    if not args.no_progress:
        print(f"campaign {spec.name}: {spec.episodes} episodes of {spec.base.name} -> {folder}",
              file=sys.stderr)
    run = run_campaign(spec, folder, address=args.address, workers=args.workers,
                       limit=args.limit, retry_errors=args.retry_errors,
                       progress=not args.no_progress, flush_every_s=args.flush_every)
    print(f"campaign {spec.name}: {run.ran} episodes run ({run.errors} errors, {run.retried} "
          f"retried) in {run.wall_s:.0f} s on {run.workers} workers; {run.remaining} remaining"
          + ("; INTERRUPTED, finished rows kept" if run.interrupted else ""))
    if run.interrupted:
        return 130
    if run.remaining == 0 and not args.no_record:
        rows = ResultStore(folder).read().to_pylist()
        worst = select_worst(rows, spec.record)
        if worst:
            print(f"recording {len(worst)} episodes in {folder / 'recordings'}", file=sys.stderr)
            for e in record_episodes(spec, folder, worst):
                flag = "" if e["reproduced"] in (True, None) else "  (re-run DIFFERS from its row)"
                print(f"  episode {e['episode']}: {e['reason']} -> {e['mcap']}{flag}")
    if not args.no_report:
        path, summary = write_report(folder)
        print("\n".join(terminal_lines(summary)))
        print(f"report: {path}")
    return 0


def _record(args) -> int:
    from safemm.campaign.record import record_episodes, select_worst
    from safemm.campaign.results import ResultStore

    spec = _spec_of_folder(args.folder)
    rows = {r["episode"]: r for r in ResultStore(args.folder).read().to_pylist()}
    if args.episode:
        bad = [e for e in args.episode if not 0 <= e < spec.episodes]
        if bad:
            raise ValueError(f"episode(s) {bad} outside the campaign's 0..{spec.episodes - 1}")
        chosen = [(e, "requested") for e in args.episode]
    else:
        chosen = select_worst(list(rows.values()), spec.record)
    for e in record_episodes(spec, args.folder, chosen, frames=not args.no_frames,
                             overwrite=args.overwrite or bool(args.episode)):
        print(f"episode {e['episode']} ({e['reason']}): {args.folder / e['rrd']}, "
              f"{args.folder / e['mcap']}; reproduces its row: {e['reproduced']}")
    return 0


def _report(args) -> int:
    from safemm.campaign.report import terminal_lines, write_report

    if args.out is not None:
        out = args.out.resolve()
        own = {(args.folder / n).resolve() for n in ("episodes.parquet", "campaign.json",
                                                     "summary.json")}
        if out in own or out == args.folder.resolve():
            raise ValueError(f"--out {args.out} is one of the campaign's own files: choose "
                             "another path")
        if out.exists() and (not out.is_file() or out.stat().st_size > 0) and not args.force:
            raise FileExistsError(f"--out {args.out} exists: choose another path, or pass "
                                  "--force to replace it")
    path, summary = write_report(args.folder, args.out)
    print("\n".join(terminal_lines(summary)))
    if args.json:
        print(json.dumps({k: v for k, v in summary.items() if k not in ("conditions",)},
                         indent=2, default=float))
    print(f"report: {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``safemm campaign``; returns the exit status."""
    args = build_parser().parse_args(argv)
    missing = missing_extra()
    if missing:
        print(f"safemm campaign: error: campaigns need {', '.join(missing)} (the campaign "
              "extra): pip install -e '.[campaign]' (or pip install 'safemm[campaign]')",
              file=sys.stderr)
        return 2
    from safemm.campaign.results import FolderMismatchError
    from safemm.campaign.spec import CampaignSpecError

    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        if args.action == "run":
            return _run(args)
        if args.action == "record":
            return _record(args)
        return _report(args)
    except (CampaignSpecError, FolderMismatchError, ValueError, TypeError, FileNotFoundError,
            FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError, RuntimeError) as exc:
        msg = " ".join(str(exc).split())
        print(f"safemm campaign: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
