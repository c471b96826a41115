"""End to end in a real headless Chromium (Debian ``chromium`` driven by Playwright): the page
loads, the viser canvas renders the world, pressing Play advances time, and a screenshot is
written to ``test-output/`` (with ``MEPFRNN_DOCS_SCREENSHOT=1`` also to ``docs/app.png``).

The browser is installed by ``scripts/install-browser.sh`` (idempotent); the test skips only
when Chromium still cannot be found afterwards.
"""

from __future__ import annotations

import io
import os
import re
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from lab_client import wait_for
from PIL import Image

from mepfrnn.lab.server import Lab, LabConfig

pytestmark = pytest.mark.browser


def _drawn_fraction(png: bytes) -> tuple[float, int]:
    """The share of pixels that differ from the most common colour (the background), and the
    number of distinct colours, of a PNG screenshot."""
    image = Image.open(io.BytesIO(png)).convert("RGB")
    counts = image.getcolors(maxcolors=image.width * image.height) or []
    background = max(count for count, _ in counts)
    return 1.0 - background / (image.width * image.height), len(counts)


REPO = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
OUTPUT = REPO / "test-output"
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


@pytest.fixture(scope="module")
def chromium() -> Path:
    if not CHROMIUM.exists():
        subprocess.run(
            ["bash", str(REPO / "scripts" / "install-browser.sh")], check=False, timeout=900
        )
    if not CHROMIUM.exists():
        pytest.skip(
            f"Chromium not found at {CHROMIUM} (scripts/install-browser.sh could not "
            "install it: needs root and apt)"
        )
    return CHROMIUM


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    root = tmp_path_factory.mktemp("browser-lab")
    lab = Lab(
        LabConfig(
            port=0,
            checkpoints_dir=root / "checkpoints",
            logs_dir=root / "logs",
            default_world="world27",
        )
    )
    yield lab
    lab.stop()


def test_page_renders_and_play_advances_time(chromium: Path, lab: Lab, tmp_path: Path) -> None:
    sync_api = pytest.importorskip("playwright.sync_api")
    OUTPUT.mkdir(exist_ok=True)
    with sync_api.sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(tmp_path / "profile"),
            executable_path=str(chromium),
            headless=True,
            args=ARGS,
            viewport={"width": 1400, "height": 860},
        )
        try:
            page = context.new_page()
            page.goto(f"http://127.0.0.1:{lab.port}/", timeout=60_000)
            page.wait_for_selector("canvas", timeout=60_000)
            assert wait_for(lambda: lab.tabs, timeout=60), "the page never connected"
            tab = next(iter(lab.tabs.values()))
            assert wait_for(lambda: tab.frames_drawn > 0, timeout=30)
            page.get_by_text("Live numbers").first.wait_for(timeout=30_000)

            # The canvas renders the world: many colours, and much of it not background.
            time.sleep(2.0)
            canvas = page.locator("canvas").first
            box = canvas.bounding_box()
            assert box is not None and box["width"] > 300 and box["height"] > 300
            drawn, colours = _drawn_fraction(canvas.screenshot())
            assert colours > 50 and drawn > 0.05, f"the canvas looks blank ({drawn:.1%} drawn)"

            # Press Play in the browser: time advances on the server and in the page.
            assert tab.session.time == 1
            page.get_by_role("button", name="Play").first.click()
            assert wait_for(lambda: tab.session.time >= 6, timeout=30), tab.session.time
            page.wait_for_function(
                "() => /step\\s*\\d+\\s*\\/ 100/.test(document.body.innerText)", timeout=10_000
            )
            shown = _step_in_page(page.inner_text("body"))
            assert shown is not None and shown > 1
            page.get_by_role("button", name="Pause").first.click()
            assert wait_for(lambda: not tab.player.playing, timeout=10)

            _close_notifications(page)
            time.sleep(1.0)
            page.screenshot(path=str(OUTPUT / "app.png"))
            drawn, _ = _drawn_fraction((OUTPUT / "app.png").read_bytes())
            assert drawn > 0.05, f"the page screenshot looks blank ({drawn:.1%} drawn)"
            if os.environ.get("MEPFRNN_DOCS_SCREENSHOT"):
                shutil.copy(OUTPUT / "app.png", REPO / "docs" / "app.png")
        finally:
            context.close()


def _step_in_page(text: str) -> int | None:
    match = re.search(r"step\s*(\d+)\s*/\s*100", text)
    return int(match.group(1)) if match else None


def _close_notifications(page) -> None:  # type: ignore[no-untyped-def]
    """Dismiss the browser's own notices (e.g. software WebGL) so the screenshot is clean."""
    for button in page.locator(".mantine-Notification-closeButton").all():
        try:
            button.click(timeout=1000)
        except Exception:
            pass
