"""Why did campaign episodes not reach the goal, or enter an unsafe box? Re-run them and
say where they went.

Run::

    python benchmarks/explain_unreached.py docs/campaigns/quad_paper
    python benchmarks/explain_unreached.py docs/campaigns/quad_paper --episodes 2 43 --json out.json

For each episode that did not reach the goal or was unsafe (from the folder's
``episodes.parquet``, or the ``--episodes`` given), the episode is re-run exactly as the
campaign ran it (:func:`safemm.campaign.episodes.run_episode`: same seeds, truth, start
and obstacles) and the script prints one Markdown row: the modes, the step of the first
fallback, the fallback steps with no certified return in force, the steps that entered
an unsafe box, the steps that ended outside the safe box ``X_s``, how far outside it the
vehicle went (per state, in state units) and where it ended. An episode whose vehicle
ends far outside ``X_s`` after fallback steps lost its way under a safety controller
whose return was not certified.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from safemm.campaign.episodes import run_episode
from safemm.campaign.spec import load_spec


class _Track:
    """A logger that keeps the modes and states of a run (small: no plans, no frames)."""

    def begin(self, info, gp) -> None:
        self.info = info
        self.modes: list[str] = []
        self.x: list[np.ndarray] = []
        self.certified: list[bool] = []
        self.unsafe: list[int] = []

    def log_step(self, record, gp) -> None:
        self.modes.append(record.mode)
        self.x.append(np.asarray(record.x_next, float))
        self.certified.append(bool(record.return_certified))
        if record.unsafe_hit:
            self.unsafe.append(int(record.k))

    def end(self, summary) -> None:
        self.summary = summary


def explain(spec, index: int) -> dict:
    track = _Track()
    row = run_episode(spec, index, loggers=[track])
    x = np.array(track.x)
    safe = track.info.safe
    beyond = np.maximum(safe.lo - x, 0.0) + np.maximum(x - safe.hi, 0.0)
    fallback = [k for k, m in enumerate(track.modes) if m == "fallback"]
    return {
        "episode": index,
        "reached": bool(row["reached"]),
        "unsafe_entries": int(row["unsafe_entries"]),
        "modes": {m: track.modes.count(m) for m in ("goal", "explore", "fallback")},
        "first_fallback": fallback[0] if fallback else None,
        "unsafe_steps": track.unsafe,
        "uncertified_fallback": sum(not track.certified[k] for k in fallback),
        "outside_safe_steps": int(np.sum(np.any(beyond > 0, axis=1))),
        "max_beyond_safe": {n: float(v) for n, v in zip(track.info.state_names, beyond.max(0))},
        "final_state": [float(v) for v in x[-1]],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", help="campaign results folder (with spec.toml, episodes.parquet)")
    ap.add_argument("--episodes", type=int, nargs="*",
                    help="episode indices (default: the unreached and the unsafe ones)")
    ap.add_argument("--json", help="write the rows as JSON")
    args = ap.parse_args()
    folder = Path(args.folder)
    spec = load_spec(folder / "spec.toml")
    if args.episodes:
        todo = list(args.episodes)
    else:
        rows = pq.read_table(folder / "episodes.parquet").to_pylist()
        todo = [r["episode"] for r in rows
                if r["status"] == "ok" and (not r["reached"] or not r["safe"])]
    print("| episode | modes (goal / explore / fallback) | first fallback | uncertified fallback "
          "| unsafe at steps | steps outside X_s | furthest beyond X_s | final state |")
    print("|---|---|---|---|---|---|---|---|")
    out = []
    for i in todo:
        r = explain(spec, i)
        out.append(r)
        far = max(r["max_beyond_safe"].items(), key=lambda kv: kv[1])
        m = r["modes"]
        print(f"| {i} | {m['goal']} / {m['explore']} / {m['fallback']} | {r['first_fallback']} "
              f"| {r['uncertified_fallback']} | {r['unsafe_steps'] or '-'} | {r['outside_safe_steps']} "
              f"| {far[0]} {far[1]:.1f} | {np.round(r['final_state'], 2).tolist()} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
