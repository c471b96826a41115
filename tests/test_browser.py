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
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from browser_support import (
    OUTPUT,
    REPO,
    choose,
    close_notifications,
    drawn_fraction,
    open_page,
    text_box,
)
from lab_client import running_lab, untrained_checkpoint, wait_for
from PIL import Image

from mepfrnn.lab.server import Lab
from mepfrnn.world import get_world

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    with running_lab(tmp_path_factory.mktemp("browser-lab"), default_world="world27") as lab:
        yield lab


def test_page_renders_and_play_advances_time(chromium: Path, lab: Lab, tmp_path: Path) -> None:
    OUTPUT.mkdir(exist_ok=True)
    with open_page(chromium, lab, tmp_path / "profile") as (page, tab, _):
        # The canvas renders the world: many colours, and much of it not background.
        time.sleep(2.0)
        canvas = page.locator("canvas").first
        box = canvas.bounding_box()
        assert box is not None and box["width"] > 300 and box["height"] > 300
        drawn, colours = drawn_fraction(canvas.screenshot())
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

        close_notifications(page)
        time.sleep(1.0)
        page.screenshot(path=str(OUTPUT / "app.png"))
        drawn, _ = drawn_fraction((OUTPUT / "app.png").read_bytes())
        assert drawn > 0.05, f"the page screenshot looks blank ({drawn:.1%} drawn)"
        if os.environ.get("MEPFRNN_DOCS_SCREENSHOT"):
            shutil.copy(OUTPUT / "app.png", REPO / "docs" / "app.png")


def _step_in_page(text: str) -> int | None:
    match = re.search(r"step\s*(\d+)\s*/\s*100", text)
    return int(match.group(1)) if match else None


# --- issue 12: what a new user met ------------------------------------------------------------


def number_box(page, label: str):  # type: ignore[no-untyped-def]
    """The number input of a viser slider or number field, found by its label."""
    return page.locator(
        f"xpath=//label[normalize-space()='{label}']/../../.."
        "//input[contains(@class,'mantine-NumberInput-input')]"
    ).first


def notifications(page) -> str:  # type: ignore[no-untyped-def]
    return " | ".join(page.locator(".mantine-Notification-root").all_inner_texts())


@pytest.fixture(scope="module")
def ckpt_lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    """A lab with mePFRNN checkpoints trained on world10 and on world18 (untrained weights)."""
    root = tmp_path_factory.mktemp("browser-ckpt-lab")
    for name in ("world10", "world18"):
        untrained_checkpoint(root / "checkpoints" / name / "mepfrnn", "mepfrnn", get_world(name))
    with running_lab(root) as lab:
        yield lab


def test_a_world_switch_shows_the_new_worlds_checkpoint(
    chromium: Path, ckpt_lab: Lab, tmp_path: Path
) -> None:
    with open_page(chromium, ckpt_lab, tmp_path / "profile") as (page, tab, _):
        ckpt = text_box(page, "mePFRNN ckpt")
        assert ckpt.input_value().startswith("world10/mepfrnn")
        page.wait_for_function("() => document.body.innerText.includes('world10/mepfrnn')")
        choose(page, "World", "world18")
        assert wait_for(lambda: tab.session.world.name == "world18", timeout=10)
        page.wait_for_function(
            "() => document.body.innerText.includes('world18/mepfrnn')", timeout=10_000
        )
        assert ckpt.input_value().startswith("world18/mepfrnn")
        assert tab.session.slots["mepfrnn"].checkpoint.parent.name == "world18"
        # No checkpoint of its own: the filter is off and the menu says so.
        choose(page, "World", "world27")
        assert wait_for(lambda: tab.session.world.name == "world27", timeout=10)
        page.wait_for_function(
            "() => document.body.innerText.includes('switched off')", timeout=10_000
        )
        assert wait_for(lambda: ckpt.input_value() == "(none trained on this world)", timeout=5)
        assert "mepfrnn" not in tab.session.tracks


def test_typed_values_apply_on_commit_and_refusals_restore(
    chromium: Path, lab: Lab, tmp_path: Path
) -> None:
    with open_page(chromium, lab, tmp_path / "profile") as (page, tab, _):
        tab.player.prefetch = False
        rebuilt: list[int] = []
        original = tab.session._rebuild

        def counting(kind: str) -> None:
            if kind == "pf":
                rebuilt.append(tab.session.slots["pf"].particles)
            original(kind)

        tab.session._rebuild = counting  # type: ignore[method-assign]
        notices = len(tab.notices)
        box = number_box(page, "PF particles")
        box.click()
        box.press("Control+a")
        box.press("Backspace")
        box.type("2000", delay=120)  # one update per keystroke: 2, 20, 200, 2000
        assert wait_for(lambda: tab.session.slots["pf"].particles == 2000, timeout=10)
        time.sleep(1.0)
        assert rebuilt == [2000], rebuilt
        assert tab.notices[notices:] == [], tab.notices[notices:]
        assert "outside" not in notifications(page)
        # A speed of 0 is refused, and the field shows the last good speed again.
        speed = number_box(page, "Speed (steps/s)")
        good = tab.player.speed
        speed.click()
        speed.press("Control+a")
        speed.type("0", delay=50)
        page.wait_for_function(
            "() => document.body.innerText.includes('playback speed must be')", timeout=10_000
        )
        assert tab.player.speed == good
        assert wait_for(lambda: speed.input_value() == f"{good:g}", timeout=5), speed.input_value()


def test_the_legend_explains_the_scene(chromium: Path, lab: Lab, tmp_path: Path) -> None:
    with open_page(chromium, lab, tmp_path / "profile", 1280, 720) as (page, tab, _):
        legend = page.locator("xpath=//*[normalize-space()='Legend']/ancestor::*[4]").first
        page.get_by_text("true pose").first.wait_for(timeout=10_000)
        text = page.inner_text("body")
        for words in ("true pose", "PF (200)", "MKF (50)", "beacon", "obstacle", "shade"):
            assert words in text, words
        # Each filter's glyphs in its own colour, drawn in the page.
        fills = page.eval_on_selector_all(
            "svg polygon", "els => els.map(e => e.getAttribute('fill'))"
        )
        assert "rgb(230, 126, 34)" in fills and "rgb(142, 68, 173)" in fills
        page.get_by_text("true pose").first.scroll_into_view_if_needed()
        OUTPUT.mkdir(exist_ok=True)
        legend.screenshot(path=str(OUTPUT / "legend.png"))
        # Without a filter the legend drops its rows (no stale entries).
        tab.controls.slots["pf"].toggle.value = False
        page.wait_for_function(
            "() => !document.body.innerText.includes('PF (200): estimate')", timeout=10_000
        )


def _pixels_near(png: bytes, rgb: tuple[int, int, int], tolerance: int = 40) -> int:
    import numpy as np

    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return int((np.abs(image - np.array(rgb)).sum(-1) < tolerance).sum())


def test_the_measurement_lines_are_drawn_and_can_be_hidden(
    chromium: Path, lab: Lab, tmp_path: Path
) -> None:
    from mepfrnn.lab.scene import MEASURE_COLOR

    with open_page(chromium, lab, tmp_path / "profile") as (page, tab, _):
        close_notifications(page)
        time.sleep(1.5)
        canvas = page.locator("canvas").first
        shown = _pixels_near(canvas.screenshot(), MEASURE_COLOR)
        page.get_by_text("Measurement", exact=True).first.click()  # the Show checkbox
        assert wait_for(lambda: not tab.scene.measurement_shown, timeout=10)
        time.sleep(1.5)
        hidden = _pixels_near(canvas.screenshot(), MEASURE_COLOR)
        assert shown > 80 and hidden < shown / 4, (shown, hidden)


def test_phase_stepping_in_the_page(chromium: Path, lab: Lab, tmp_path: Path) -> None:
    with open_page(chromium, lab, tmp_path / "profile", 1600, 1000) as (page, tab, _):
        tab.player.prefetch = False
        page.get_by_text("Phase stepping", exact=True).first.click()
        assert wait_for(lambda: tab.session.phase == "weight", timeout=10)
        forward = page.get_by_role("button", name="Forward ▶").first
        for time_step, phase in ((1, "resample"), (2, "predict"), (2, "weight")):
            forward.click()
            assert wait_for(lambda p=phase: tab.session.phase == p, timeout=10), phase
            assert tab.session.time == time_step
            page.wait_for_function(
                f"() => /step\\s*{time_step}\\s*\\/\\s*100\\s*·\\s*{phase}/"
                ".test(document.body.innerText)",
                timeout=10_000,
            )
        text = page.inner_text("body")
        assert "2 weight" in text and "ESS / K per step" in text
        assert "particles per weight" in text
        choose(page, "PF resampling", "systematic")
        assert wait_for(lambda: tab.session.slots["pf"].resampling == "systematic", timeout=10)

        # The slot changes first, the filter is rebuilt for it right after.
        def rebuilt() -> bool:
            track = tab.session.tracks.get("pf")
            return track is not None and track.filter.config.resampling == "systematic"

        assert wait_for(rebuilt, timeout=10)
        close_notifications(page)
        OUTPUT.mkdir(exist_ok=True)
        page.screenshot(path=str(OUTPUT / "phases.png"))


def test_kidnap_and_drive_from_the_page(chromium: Path, lab: Lab, tmp_path: Path) -> None:
    with open_page(chromium, lab, tmp_path / "profile", 1600, 1000) as (page, tab, _):
        start = tab.session.trajectory.states[0].copy()
        page.get_by_role("button", name="Kidnap the robot").first.click()
        assert wait_for(lambda: tab.session.trajectory.kidnaps == (2,), timeout=10)
        page.get_by_text("the filters were not told").first.wait_for(timeout=10_000)
        page.wait_for_function("() => /step\\s*2\\s*\\/\\s*100/.test(document.body.innerText)")
        moved = tab.session.trajectory.states[1]
        assert np.linalg.norm(moved[:2] - start[:2]) > 2.5
        page.get_by_role("button", name="↑ Ahead").first.click()
        assert wait_for(lambda: tab.session.time == 3 and tab.session.driving, timeout=10)
        page.get_by_role("button", name="↶ Left").first.click()
        assert wait_for(lambda: tab.session.time == 4, timeout=10)
        page.wait_for_function("() => /step\\s*4\\s*\\/\\s*100/.test(document.body.innerText)")


def _orange_pixels(png: bytes) -> int:
    """Pixels of the PF's orange (230, 126, 34), opaque or blended: red well above green, green
    well below red (beacon yellow has green near red), blue lowest."""
    import numpy as np

    x = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    return int(((r - b > 50) & (g < 0.88 * r) & (g > b) & (b > 25)).sum())


def test_clouds_hide_from_the_show_folder(chromium: Path, lab: Lab, tmp_path: Path) -> None:
    with open_page(chromium, lab, tmp_path / "profile", 1600, 1000) as (page, tab, _):
        close_notifications(page)
        with tab.session.lock:
            for handle in (
                tab.controls.show_measurement,
                tab.controls.show_estimates,
                tab.controls.show_paths,
                tab.controls.slots["mkf"].toggle,
            ):
                handle.value = False
            tab.controls.slots["pf"].particles.value = 2000
            tab.controls.world.value = "world10"  # small: big glyphs
        time.sleep(2.0)
        close_notifications(page)
        time.sleep(0.5)
        canvas = page.locator("canvas").first
        shown = _orange_pixels(canvas.screenshot())
        page.get_by_text("Particle clouds", exact=True).first.click()
        assert wait_for(lambda: not tab.controls.show_clouds.value, timeout=10)
        # The value arrives first, the redraw it causes right after (under load: later).
        cloud = "/filters/pf/cloud"
        assert wait_for(lambda: tab.client.scene.get_handle_by_name(cloud) is None, timeout=10)
        time.sleep(2.0)
        hidden = _orange_pixels(canvas.screenshot())
        assert shown > 100 and hidden < shown / 4, (shown, hidden)


def test_trajectory_length_and_a_large_pf_from_the_page(
    chromium: Path, lab: Lab, tmp_path: Path
) -> None:
    with open_page(chromium, lab, tmp_path / "profile", 1600, 1000) as (page, tab, _):
        page.get_by_text("Simulation", exact=True).first.click()  # the folder starts closed
        box = number_box(page, "Trajectory length")
        box.click()
        box.press("Control+a")
        box.type("40", delay=60)
        assert wait_for(lambda: tab.session.trajectory.steps == 40, timeout=10)
        page.wait_for_function("() => /step\\s*1\\s*\\/\\s*40/.test(document.body.innerText)")
        particles = number_box(page, "PF particles")
        particles.click()
        particles.press("Control+a")
        particles.type("100000", delay=60)
        assert wait_for(lambda: tab.session.slots["pf"].particles == 100_000, timeout=20)
        page.wait_for_function(
            "() => document.body.innerText.includes('PF (100000)')", timeout=20_000
        )


def test_the_camera_follows_the_robot_in_the_page(chromium: Path, lab: Lab, tmp_path: Path) -> None:
    with open_page(chromium, lab, tmp_path / "profile", 1400, 860) as (page, tab, _):
        page.get_by_text("Follow the robot", exact=True).first.click()
        assert wait_for(lambda: tab.controls.follow.value, timeout=10)
        for t in (10, 30):
            with tab.session.lock:
                tab.controls.time.value = t
            truth = tab.session.trajectory.states[t - 1, :2]
            # The browser reports its camera back: it looks at (near: the client eases its
            # camera) the true pose now, far from the world's centre where it started.
            assert np.linalg.norm(truth - 13.5) > 3
            assert wait_for(
                lambda xy=truth: np.linalg.norm(tab.client.camera.look_at[:2] - xy) < 1.5,
                timeout=10,
            ), (tab.client.camera.look_at, truth)


def test_exports_download_a_png_and_a_csv(chromium: Path, lab: Lab, tmp_path: Path) -> None:
    with open_page(chromium, lab, tmp_path / "profile", 1400, 860) as (page, tab, _):
        page.get_by_text("Export", exact=True).first.click()  # the folder starts closed
        with page.expect_download(timeout=60_000) as download:
            page.get_by_role("button", name="Run as CSV").first.click()
        text = Path(download.value.path()).read_text()
        assert download.value.suggested_filename == f"world27-seed{tab.session.trajectory.seed}.csv"
        assert len(text.strip().splitlines()) == 2 + tab.session.steps
        with page.expect_download(timeout=60_000) as download:
            page.get_by_role("button", name="Step as PNG").first.click()
        png = Path(download.value.path()).read_bytes()
        assert download.value.suggested_filename.endswith("-step1.png")
        drawn, colours = drawn_fraction(png)
        assert Image.open(io.BytesIO(png)).size == (1280, 720)
        assert drawn > 0.05 and colours > 20, (drawn, colours)


def test_keyboard_shortcuts_step_play_and_drive(chromium: Path, lab: Lab, tmp_path: Path) -> None:
    with open_page(chromium, lab, tmp_path / "profile", 1600, 1000) as (page, tab, _):
        page.get_by_text("Keys: space play/pause").first.wait_for(timeout=10_000)
        page.locator("canvas").last.click(position={"x": 5, "y": 5})  # focus on the page
        s = tab.session
        assert s.time == 1
        for key, expected in (("ArrowRight", 2), ("ArrowRight", 3), ("ArrowLeft", 2)):
            page.keyboard.press(key)
            assert wait_for(lambda t=expected: s.time == t, timeout=10), (key, s.time)
        page.wait_for_function("() => /step\\s*2\\s*\\/\\s*100/.test(document.body.innerText)")
        # Keys typed into a field are the field's: the seed box takes the arrows.
        text_box(page, "Seed").click()
        page.keyboard.press("ArrowRight")
        time.sleep(0.5)
        assert s.time == 2
        page.locator("canvas").last.click(position={"x": 5, "y": 5})
        page.keyboard.press(" ")
        assert wait_for(lambda: s.time >= 5, timeout=20), s.time
        page.get_by_role("button", name="Pause").first.wait_for(timeout=10_000)
        page.keyboard.press(" ")
        page.get_by_role("button", name="Play").first.wait_for(timeout=10_000)
        stopped = s.time
        time.sleep(0.6)
        assert s.time == stopped  # paused
        # Driving: W goes ahead and starts driving by hand; A turns left.
        page.keyboard.press("w")
        assert wait_for(lambda: s.driving and s.time == stopped + 1, timeout=10), s.time
        heading = s.trajectory.states[s.time - 1][2]
        page.keyboard.press("a")
        assert wait_for(lambda: s.time == stopped + 2, timeout=10)
        turned = (s.trajectory.states[s.time - 1][2] - heading + np.pi) % (2 * np.pi) - np.pi
        assert turned > 0.2  # 30 degrees to the left, give or take the motion noise


def test_a_pf_of_10_or_11_particles_draws_without_gl_errors(
    chromium: Path, lab: Lab, tmp_path: Path
) -> None:
    # Issue 12 saw GL_INVALID_OPERATION after such changes (1 run in 3 on the AMD machine):
    # viser's client rebuilt the instanced mesh for every new per-instance opacity array and
    # drew the disposed one in between; the clouds now shade by colour (scene.shaded).
    with open_page(chromium, lab, tmp_path / "profile", 1280, 720) as (page, tab, console):
        for count in (10, 11, 10, 200, 11):
            with tab.session.lock:
                tab.controls.slots["pf"].particles.value = count
            assert tab.session.slots["pf"].particles == count
            for _ in range(3):
                tab.session.step(+1)
                time.sleep(0.05)
            time.sleep(0.3)
        page.wait_for_function("() => /step\\s*16\\s*\\/\\s*100/.test(document.body.innerText)")
        time.sleep(1.0)
        errors = [text for _, text in console if "GL_INVALID" in text or "Invalid" in text]
        assert not errors, errors[:3]
