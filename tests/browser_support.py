"""Headless Chromium for the end-to-end tests and ``scripts/app_screenshot.py``: where it is,
how it is launched, a page opened on a lab, and the page and screenshot helpers the tests share.

Chromium is Debian's, installed by ``scripts/install-browser.sh`` (the ``chromium`` fixture in
``tests/conftest.py`` runs it once, and skips when it still cannot be found); Playwright drives
it.
"""

from __future__ import annotations

import io
import math
import subprocess
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from lab_client import wait_for
from PIL import Image

from mepfrnn.lab.server import Lab
from mepfrnn.lab.tab import Tab

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
OUTPUT = REPO / "test-output"  # screenshots the tests write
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


def install_chromium() -> bool:
    """Run ``scripts/install-browser.sh`` when Chromium is missing (it needs root and apt);
    whether Chromium is there now."""
    if not CHROMIUM.exists():
        subprocess.run(
            ["bash", str(REPO / "scripts" / "install-browser.sh")], check=False, timeout=900
        )
    return CHROMIUM.exists()


@contextmanager
def open_page(
    chromium: Path, lab: Lab, profile: Path, width: int = 1400, height: int = 860
) -> Iterator[tuple[Any, Tab, list[tuple[str, str]]]]:
    """A fresh headless Chromium page on ``lab`` (a ``width`` x ``height`` viewport, its
    profile in ``profile``), the lab's tab for it and the page's console messages (type, text),
    once the tab has drawn its first step and the page shows the Lab tab."""
    from playwright.sync_api import sync_playwright

    before = set(lab.tabs)
    with sync_playwright() as playwright:
        context = playwright.chromium.launch_persistent_context(
            str(profile),
            executable_path=str(chromium),
            headless=True,
            args=ARGS,
            viewport={"width": width, "height": height},
        )
        try:
            page = context.new_page()
            console: list[tuple[str, str]] = []
            page.on("console", lambda message: console.append((message.type, message.text)))
            page.goto(f"http://127.0.0.1:{lab.port}/", timeout=60_000)
            page.wait_for_selector("canvas", timeout=60_000)
            assert wait_for(lambda: set(lab.tabs) - before, timeout=60), "never connected"
            tab = lab.tabs[(set(lab.tabs) - before).pop()]
            assert wait_for(lambda: tab.frames_drawn > 0, timeout=60)
            page.get_by_text("Live numbers").first.wait_for(timeout=30_000)
            yield page, tab, console
        finally:
            context.close()


# --- in the page --------------------------------------------------------------------------


def close_notifications(page) -> None:  # type: ignore[no-untyped-def]
    """Dismiss the browser's own notices (e.g. software WebGL) so a screenshot is clean."""
    for button in page.locator(".mantine-Notification-closeButton").all():
        try:
            button.click(timeout=1000)
        except Exception:
            pass


def text_box(page, label: str):  # type: ignore[no-untyped-def]
    """The input in the same GUI row as a viser label."""
    return page.locator(f"xpath=//label[normalize-space()='{label}']/../../..//input").first


def type_text(  # type: ignore[no-untyped-def]
    page, label: str, value: str, reached: Callable[[], object], box=None, tries: int = 3
) -> None:
    """Type ``value`` into the field ``label`` (or ``box``) and press Enter as a user does,
    until the server has it (``reached()``): on a loaded machine a keystroke can land before
    the field is wired up, and a user would simply type it again. Fails after ``tries``."""
    field = box if box is not None else text_box(page, label)
    for _ in range(tries):
        field.fill(value)
        field.press("Enter")
        if wait_for(reached, timeout=10):
            return
    raise AssertionError(f"the server never got {value!r} for {label!r} in {tries} tries")


def choose(page, label: str, option: str) -> None:  # type: ignore[no-untyped-def]
    """Pick an option of a viser dropdown (a Mantine select) as a user does."""
    text_box(page, label).click()
    page.get_by_role("option", name=option, exact=True).first.click()


# --- screenshots --------------------------------------------------------------------------


def drawn_fraction(png: bytes) -> tuple[float, int]:
    """The share of pixels that differ from the most common colour (the background), and the
    number of distinct colours, of a PNG screenshot."""
    image = Image.open(io.BytesIO(png)).convert("RGB")
    counts = image.getcolors(maxcolors=image.width * image.height) or []
    background = max(count for count, _ in counts)
    return 1.0 - background / (image.width * image.height), len(counts)


def _rotation(wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = wxyz
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def canvas_point(tab: Tab, size: tuple[float, float], point: np.ndarray) -> tuple[float, float]:
    """Where the world point (x, y, z) appears on a canvas of ``size`` (W, H), from the
    browser's camera (viser: OpenCV convention, +z forward, +y down; vertical fov)."""
    camera = tab.client.camera
    local = _rotation(np.asarray(camera.wxyz)).T @ (point - np.asarray(camera.position))
    focal = (size[1] / 2) / math.tan(camera.fov / 2)
    return size[0] / 2 + focal * local[0] / local[2], size[1] / 2 + focal * local[1] / local[2]
