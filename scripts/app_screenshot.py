"""Take the README/docs screenshot of the lab: docs/app.png.

Starts the lab in-process on the project's ``checkpoints/`` (every neural filter with a checkpoint
for the world is shown), opens it in headless Chromium, plays to a step and saves the page.

    .venv/bin/python scripts/app_screenshot.py [--world world27] [--step 40] [--seed 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # Chromium's launch and the page opener live with the tests

from browser_support import CHROMIUM, close_notifications, open_page  # noqa: E402

from mepfrnn.lab.server import Lab, LabConfig  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="world27")
    parser.add_argument("--step", type=int, default=40)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--checkpoints", type=Path, default=ROOT / "checkpoints")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "app.png")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        lab = Lab(
            LabConfig(
                port=0,
                checkpoints_dir=args.checkpoints,
                default_world=args.world,
                logs_dir=Path(tmp) / "logs",
            )
        )
        try:
            with open_page(CHROMIUM, lab, Path(tmp) / "profile", 1440, 860) as (page, tab, _):
                tab.session.new_trajectory(args.seed)
                tab.session.seek(args.step)
                tab.controls.sync()
                time.sleep(3.0)
                close_notifications(page)
                time.sleep(1.0)
                args.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.out))
        finally:
            lab.stop(end_jobs=False)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
