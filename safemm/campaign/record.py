"""Re-running chosen episodes with recordings (``.rrd`` and ``.mcap``) beside the table.

An episode is deterministic in the campaign's seed and its index (the planner's search,
the plant and the learner are seeded), so its re-run repeats the decisions of the row;
:func:`record_episodes` checks that (steps, goal, unsafe entries and containment
violations agree) and says so in ``recordings/index.json``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from safemm.campaign.results import ResultStore
from safemm.campaign.spec import CampaignSpec, RecordSpec

__all__ = ["select_worst", "record_episodes", "recording_paths"]


def _bad(row: dict) -> bool:
    return (
        row["status"] != "ok"
        or (row["unsafe_entries"] or 0) > 0
        or (row["containment_violations"] or 0) > 0
        or (row["band_violations"] or 0) > 0
        or row["safe"] is False
    )


def select_worst(rows: list[dict], rec: RecordSpec) -> list[tuple[int, str]]:
    """The episodes worth a recording, with the reason: every unsafe, containment- or
    band-violating or error episode (at most ``rec.failures``, errors last), then the
    ``rec.unreached`` unreached ones with the most steps, then the ``rec.slowest`` with the
    largest planning time. Each episode once."""
    out: dict[int, str] = {}

    def reason(r: dict) -> str:
        if r["status"] != "ok":
            return f"error: {r['error']}"
        parts = []
        if (r["unsafe_entries"] or 0) > 0 or r["safe"] is False:
            parts.append(f"{r['unsafe_entries']} unsafe entries")
        if (r["containment_violations"] or 0) > 0:
            parts.append(f"{r['containment_violations']} containment violations")
        if (r["band_violations"] or 0) > 0:
            parts.append(f"{r['band_violations']} band violations")
        return ", ".join(parts)

    bad = sorted((r for r in rows if _bad(r)), key=lambda r: (r["status"] != "ok", r["episode"]))
    for r in bad[: rec.failures]:
        out[r["episode"]] = reason(r)
    unreached = sorted(
        (r for r in rows if r["status"] == "ok" and not r["reached"] and r["episode"] not in out),
        key=lambda r: (-(r["steps"] or 0), r["episode"]),
    )
    for r in unreached[: rec.unreached]:
        out[r["episode"]] = f"did not reach the goal in {r['steps']} steps"
    timed = [r for r in rows if r["status"] == "ok" and r["episode"] not in out
             and r["plan_max_s"] is not None and math.isfinite(r["plan_max_s"])]
    for r in sorted(timed, key=lambda r: (-r["plan_max_s"], r["episode"]))[: rec.slowest]:
        out[r["episode"]] = f"slowest planning: max {r['plan_max_s'] * 1e3:.1f} ms"
    return list(out.items())


def recording_paths(folder: str | Path, episode: int) -> tuple[Path, Path]:
    """``(rrd, mcap)`` paths of episode ``episode``'s recordings in a results folder."""
    rec = ResultStore(folder).recordings
    return rec / f"episode-{episode:06d}.rrd", rec / f"episode-{episode:06d}.mcap"


def _loggers(rrd: Path, mcap: Path, app_id: str, frames: bool):
    from safemm.logging import McapLogger, RerunLogger, default_blueprint, start_rerun

    def factory(info, gp0):
        sink = argparse.Namespace(serve=False, no_rrd=False, rrd=rrd, connect=None)
        rec = start_rerun(sink, app_id, default_blueprint(info, gp0))
        return [RerunLogger(rec, frames=frames), McapLogger(mcap, frames=frames, overwrite=True)]

    return factory


def record_episodes(spec: CampaignSpec, folder: str | Path, episodes: list[tuple[int, str]],
                    *, frames: bool = True, overwrite: bool = False) -> list[dict]:
    """Re-run ``episodes`` (``(index, reason)`` pairs) in this process with a rerun and an
    MCAP recording each, and update ``recordings/index.json``.

    Parameters
    ----------
    frames : bool
        Camera frames in the recordings (MuJoCo plants only).
    overwrite : bool
        Re-record episodes that already have both files.

    Returns
    -------
    list of dict
        One entry per episode: ``episode``, ``reason``, ``rrd``, ``mcap`` (relative to the
        folder), ``reproduced`` (the re-run agrees with the row) and ``status``.
    """
    from safemm.campaign.episodes import run_episode

    store = ResultStore(folder)
    store.recordings.mkdir(parents=True, exist_ok=True)
    index_path = store.recordings / "index.json"
    index = json.loads(index_path.read_text()) if index_path.is_file() else {}
    rows = {r["episode"]: r for r in store.read().to_pylist()}
    out = []
    for ep, why in episodes:
        rrd, mcap = recording_paths(folder, ep)
        if not overwrite and rrd.is_file() and mcap.is_file() and str(ep) in index:
            out.append(index[str(ep)])
            continue
        use_frames = frames and spec.base.plant == "mujoco"
        new = run_episode(spec, ep, loggers=_loggers(rrd, mcap, f"safemm-{spec.name}-{ep}", use_frames),
                          frames=use_frames)
        old = rows.get(ep)
        keys = ("status", "reached", "steps", "unsafe_entries", "containment_violations")
        reproduced = None if old is None else all(old.get(k) == new.get(k) for k in keys)
        entry = {"episode": ep, "reason": why, "rrd": str(rrd.relative_to(store.folder)),
                 "mcap": str(mcap.relative_to(store.folder)), "reproduced": reproduced,
                 "status": new["status"], "error": new.get("error"), "steps": new.get("steps")}
        index[str(ep)] = entry
        index_path.write_text(json.dumps(index, indent=2) + "\n")
        out.append(entry)
    return out
