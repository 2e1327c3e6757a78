"""Headless screenshot of a rerun recording once its data has loaded, as a user sees it.

    python benchmarks/screenshot.py RUN.rrd OUT.png [--wait 8]

Spawns a headless viewer (needs a Vulkan driver, e.g. ``apt-get install
mesa-vulkan-drivers libvulkan1``), opens the recording, waits for it to load and asks the
viewer for a screenshot (rerun's experimental ``ViewerClient``). ``rerun --screenshot-to``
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
    args = ap.parse_args()
    if not args.rrd.is_file():
        raise SystemExit(f"no such recording: {args.rrd}")
    os.environ.setdefault("WGPU_BACKEND", "vulkan")
    viewer = ViewerClient.spawn(headless=True, hide_welcome_screen=True, port=9877)
    try:
        viewer.open(str(args.rrd.resolve()))
        time.sleep(args.wait)
        viewer.save_screenshot(str(args.out.resolve()))
    finally:
        viewer.quit()
    print(args.out)


if __name__ == "__main__":
    main()
