"""Headless screenshot of a rerun recording once its data has loaded, as a user sees it.

    python benchmarks/screenshot.py RUN.rrd OUT.png [--wait 8] [--step K]

Spawns a headless viewer (needs a Vulkan driver, e.g. ``apt-get install
mesa-vulkan-drivers libvulkan1``), opens the recording, waits for it to load and asks the
viewer for a screenshot (rerun's experimental ``ViewerClient``). ``--step K`` pauses the
time line at step ``K`` first (a run in the middle of exploring) instead of its end. ``rerun --screenshot-to``
(``benchmarks/screenshot.sh``) often captures before the time-indexed data is loaded.
The ``rerun`` executable must be on ``PATH`` (it is in the virtual environment's ``bin``).
"""

import argparse
import os
import time
from pathlib import Path

from rerun.experimental import ViewerClient


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--wait", type=float, default=8.0, help="seconds to let the data load")
    ap.add_argument("--step", type=int, default=None, help="show the recording at this step (default: its end)")
    args = ap.parse_args()
    if not args.rrd.is_file():
        raise SystemExit(f"no such recording: {args.rrd}")
    os.environ.setdefault("WGPU_BACKEND", "vulkan")
    viewer = ViewerClient.spawn(headless=True, hide_welcome_screen=True, port=9877)
    try:
        viewer.open(str(args.rrd.resolve()))
        time.sleep(args.wait)
        if args.step is not None:
            viewer.set_time("step", sequence=args.step, play_state="paused")
            time.sleep(2.0)
        viewer.save_screenshot(str(args.out.resolve()))
    finally:
        viewer.quit()
    print(args.out)


if __name__ == "__main__":
    main()
