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
sys.path.insert(0, str(ROOT / "tests"))  # the browser-less client lives with the tests

from lab_client import wait_for  # noqa: E402

from mepfrnn.lab.server import Lab, LabConfig  # noqa: E402

ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-quic",
    "--no-first-run",
    "--disable-component-update",
    "--disable-sync",
]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="world27")
    parser.add_argument("--step", type=int, default=40)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--checkpoints", type=Path, default=ROOT / "checkpoints")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "app.png")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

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
            with sync_playwright() as playwright:
                context = playwright.chromium.launch_persistent_context(
                    str(Path(tmp) / "profile"),
                    executable_path="/usr/bin/chromium",
                    headless=True,
                    args=ARGS,
                    viewport={"width": 1440, "height": 860},
                )
                page = context.new_page()
                page.goto(f"http://127.0.0.1:{lab.port}/")
                page.wait_for_selector("canvas", timeout=60_000)
                assert wait_for(lambda: lab.tabs, timeout=60)
                tab = next(iter(lab.tabs.values()))
                assert wait_for(lambda: tab.frames_drawn > 0, timeout=60)
                tab.session.new_trajectory(args.seed)
                tab.session.seek(args.step)
                tab.controls.sync()
                time.sleep(3.0)
                for button in page.locator(".mantine-Notification-closeButton").all():
                    button.click(timeout=1000)
                time.sleep(1.0)
                args.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.out))
                context.close()
        finally:
            lab.stop(end_jobs=False)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
