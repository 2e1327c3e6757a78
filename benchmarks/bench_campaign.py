"""Episodes per hour of a campaign: a plain sequential loop in this process, then local Ray
with 1 and 2 workers, on the same episodes (the overhead Ray adds).

    python benchmarks/bench_campaign.py                       # car_paper, 16 episodes
    python benchmarks/bench_campaign.py --spec campaigns/quad_paper.toml --episodes 8

Ray's times are given twice: the whole invocation (``ray.init``, the actors' warm-up that
loads the kernels, the episodes, the writing of the table) and the steady state (from the
first row to the last, per episode after the first of each worker; for the loop, after its
first episode).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def _sequential(spec, n: int) -> tuple[float, float, list[dict]]:
    from safemm.campaign.episodes import run_episode
    from safemm.campaign.runner import EpisodeWorker
    from safemm.campaign.spec import spec_payload

    EpisodeWorker(spec_payload(spec))  # the same warm-up as a worker's (kernels loaded)
    t0 = time.perf_counter()
    stamps, rows = [], []
    for i in range(n):
        rows.append(run_episode(spec, i))
        stamps.append(time.perf_counter())
    steady = (stamps[-1] - stamps[0]) / (n - 1) if n > 1 else float("nan")
    return time.perf_counter() - t0, steady, rows


def _ray(spec, n: int, workers: int) -> dict:
    from safemm.campaign.results import ResultStore
    from safemm.campaign.runner import run_campaign

    stamps: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run = run_campaign(spec, Path(tmp) / "out", workers=workers, progress=False,
                           on_event=lambda kind, **d: stamps.append(time.perf_counter())
                           if kind == "row" else None)
        total = time.perf_counter() - t0
        rows = ResultStore(Path(tmp) / "out").read().to_pylist()
    steady = (stamps[-1] - stamps[workers - 1]) / max(1, n - workers) if n > workers else float("nan")
    return {"total_s": total, "steady_s_per_episode": steady, "warmup_s": run.warmup_s,
            "rows": rows, "errors": run.errors}


def main(argv=None) -> None:
    from safemm.campaign.spec import load_spec

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--spec", default=str(Path(__file__).resolve().parents[1] / "campaigns" / "car_paper.toml"))
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--max-steps", type=int, default=None, help="override the scenario's step limit")
    args = p.parse_args(argv)
    spec = load_spec(args.spec)
    if args.max_steps is not None:
        spec = dataclasses.replace(spec, base=dataclasses.replace(spec.base, max_steps=args.max_steps))
    spec = dataclasses.replace(spec, episodes=args.episodes)
    n = args.episodes
    print(f"{spec.name}: {n} episodes of {spec.base.name} ({spec.base.plant}), {os.cpu_count()} cores")
    seq_s, seq_steady, seq_rows = _sequential(spec, n)
    steps = sum(r.get("steps") or 0 for r in seq_rows)
    print("| runner | workers | wall (s) | episodes / hour | per episode (s) | steady per episode (s) |")
    print("| --- | --- | --- | --- | --- | --- |")
    print(f"| sequential loop | 1 | {seq_s:.1f} | {3600 * n / seq_s:.0f} | {seq_s / n:.2f} | {seq_steady:.2f} |")
    for w in (1, 2):
        r = _ray(spec, n, w)
        same = all(a.get("steps") == b.get("steps") and a.get("reached") == b.get("reached")
                   for a, b in zip(seq_rows, r["rows"]))
        print(f"| local Ray | {w} | {r['total_s']:.1f} | {3600 * n / r['total_s']:.0f} | "
              f"{r['total_s'] / n:.2f} | {r['steady_s_per_episode']:.2f} |"
              + ("" if same else "  (rows differ from the sequential loop!)")
              + (f" ({r['errors']} errors)" if r["errors"] else ""))
    print(f"{steps} steps in the sequential loop ({steps / n:.1f} per episode)")


if __name__ == "__main__":
    main()
