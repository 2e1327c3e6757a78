"""Logging overhead per step on a fake run: rerun file, MCAP, both; with and without frames.

    /work/venv/bin/python benchmarks/bench_logging.py [--system car] [--steps 100] [--repeats 5]

The records are made before timing (tests/_fake_run.py); each configuration logs the same
run ``--repeats`` times into fresh files. Prints the median wall time per step (ms), the
ratio to the baseline measured in the same run (MCAP without frames), and the file sizes
per step (kB). Frames are ``--frame-size`` RGB images (default 360x480, smooth with noise,
roughly what a MuJoCo offscreen camera gives).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import rerun as rr

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from _fake_run import fake_run

from safemm.logging import McapLogger, MultiLogger, RerunLogger, default_blueprint


def _frames(k: int, h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([(xx + 3 * k) % 256, (yy + k) % 256, (xx + yy) % 256], axis=-1).astype(float)
    return np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)


def _run(kind: str, frames: bool, info, gp0, pairs, tmp: Path, tag: str) -> tuple[float, dict[str, int]]:
    loggers, files = [], {}
    if kind in ("rerun", "both"):
        rec = rr.RecordingStream(f"bench-{tag}")
        files["rrd"] = tmp / f"{tag}.rrd"
        rec.save(str(files["rrd"]), default_blueprint=default_blueprint(info, gp0))
        loggers.append(RerunLogger(rec, frames=frames))
    if kind in ("mcap", "both"):
        files["mcap"] = tmp / f"{tag}.mcap"
        loggers.append(McapLogger(files["mcap"], frames=frames))
    lg = MultiLogger(loggers)
    lg.begin(info, gp0)
    t0 = time.perf_counter()
    for rec_, gp in pairs:
        lg.log_step(rec_, gp)
    lg.end({"steps": len(pairs)})
    per_step = (time.perf_counter() - t0) / len(pairs)
    return per_step, {k: p.stat().st_size for k, p in files.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--system", default="car", choices=["car", "quadrotor"])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--frame-size", default="360x480", help="HxW of the camera frames (the MuJoCo plants render 360x480)")
    args = ap.parse_args()
    fh, fw = (int(v) for v in args.frame_size.split("x"))
    rng = np.random.default_rng(0)
    info, gp0, it = fake_run(args.system, args.steps, frames=True)
    pairs = [(dataclasses.replace(r, frame=_frames(r.k, fh, fw, rng)), g) for r, g in it]
    configs = [(kind, fr) for fr in (False, True) for kind in ("mcap", "rerun", "both")]
    times: dict[tuple[str, bool], list[float]] = {c: [] for c in configs}
    sizes: dict[tuple[str, bool], dict[str, int]] = {}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for rep in range(args.repeats):
            for kind, fr in configs:  # interleaved so drifts hit every configuration
                tag = f"{kind}-{int(fr)}-{rep}"
                t, s = _run(kind, fr, info, gp0, pairs, tmp, tag)
                times[(kind, fr)].append(t)
                sizes[(kind, fr)] = s
                for p in tmp.glob(f"{tag}.*"):
                    p.unlink()
    base = statistics.median(times[("mcap", False)])
    print(f"{args.system}: {args.steps} steps, {args.repeats} repeats, frames {fh}x{fw}; baseline = mcap without frames "
          f"({base * 1e3:.2f} ms/step)")
    print(f"{'sink':<6} {'frames':<6} {'median ms/step':>15} {'ratio':>7} {'rrd kB/step':>12} {'mcap kB/step':>13}")
    for kind, fr in configs:
        med = statistics.median(times[(kind, fr)])
        s = sizes[(kind, fr)]
        rrd = f"{s['rrd'] / args.steps / 1e3:.1f}" if "rrd" in s else "-"
        mc = f"{s['mcap'] / args.steps / 1e3:.1f}" if "mcap" in s else "-"
        print(f"{kind:<6} {str(fr):<6} {med * 1e3:>15.2f} {med / base:>7.2f} {rrd:>12} {mc:>13}")


if __name__ == "__main__":
    main()
