"""Where mepfrnn reads and writes (mepfrnn.paths): shipped data is found from any folder, your
own files come first and are written under the current folder, never into the package."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from mepfrnn.commands.train import load_recipe
from mepfrnn.lab.catalog import CheckpointCatalog, WorldCatalog
from mepfrnn.paths import REPO_DIR, shipped, user_or_shipped
from mepfrnn.specs import checkpoint_path
from mepfrnn.world import get_world, world_from_json


def test_shipped_folders_in_a_clone_are_the_top_level_ones() -> None:
    for name in ("worlds", "recipes"):
        assert shipped(name) == REPO_DIR / name and shipped(name).is_dir()
    # The shipped checkpoints are the equal-budget runs, trained where they lie.
    assert shipped("checkpoints") == REPO_DIR / "checkpoints" / "equal-budget"
    assert (shipped("checkpoints") / "world10" / "mepfrnn" / "manifest.json").is_file()


def test_a_clones_own_folder_reads_the_shipped_checkpoints(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO_DIR)  # ./checkpoints is the repository's, which holds the shipped ones
    assert user_or_shipped("checkpoints") == shipped("checkpoints")
    assert user_or_shipped("worlds") == shipped("worlds")


def test_shipped_names_resolve_from_an_empty_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert checkpoint_path("world10/mepfrnn") == shipped("checkpoints") / "world10" / "mepfrnn"
    assert checkpoint_path("checkpoints/world10/mepfrnn").is_dir()
    assert checkpoint_path("nowhere/at/all") == Path("nowhere/at/all")  # left for the error
    assert load_recipe(Path("equal-budget.json")).runs
    assert load_recipe(Path("recipes/equal-budget")).runs
    assert user_or_shipped("checkpoints") == shipped("checkpoints")
    (tmp_path / "checkpoints").mkdir()
    assert user_or_shipped("checkpoints") == Path("checkpoints")


def test_your_worlds_folder_is_searched_by_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "worlds").mkdir()
    world = world_from_json(get_world("world10").to_json().replace('"world10"', '"mine"'))
    world.save(tmp_path / "worlds" / "mine.json")
    assert get_world("mine").name == "mine"
    assert get_world("world10").name == "world10"  # the shipped ones still


def test_lab_catalogs_list_read_only_folders_but_write_to_yours(tmp_path: Path) -> None:
    mine = tmp_path / "worlds"
    worlds = WorldCatalog(mine, min_beacons=5, read_only=(shipped("worlds"),))
    assert set(worlds.names()) >= {"world10", "labyrinth"}
    content = get_world("world10").to_json().replace('"world10"', '"upload"').encode()
    worlds.add_file("upload.json", content)
    assert (mine / "upload.json").is_file() and "upload" in worlds.names()
    assert not (shipped("worlds") / "upload.json").exists()
    checkpoints = CheckpointCatalog(tmp_path / "ckpt", read_only=(shipped("checkpoints"),))
    choices = checkpoints.for_world(get_world("world10"), "mepfrnn")
    labels = [c.label(checkpoints.roots()) for c in choices]
    assert any(label.startswith("world10/mepfrnn ") for label in labels), labels


def test_a_world_added_while_another_scan_runs_stays_listed(tmp_path: Path) -> None:
    """The lab's folder monitor rescans while a tab saves a world: a scan that listed the folder
    before the file appeared must not finish last and drop the new world (a CI failure)."""
    worlds = WorldCatalog(tmp_path, min_beacons=5)
    stop = threading.Event()

    def monitor() -> None:
        while not stop.wait(0.0005):  # the lab's monitor pauses between scans too
            worlds.rescan()

    scanners = [threading.Thread(target=monitor) for _ in range(2)]
    for scanner in scanners:
        scanner.start()
    template = get_world("world10").to_json()
    try:
        for i in range(200):
            name = f"saved{i}"
            worlds.add_file(f"{name}.json", template.replace('"world10"', f'"{name}"').encode())
            assert name in worlds.names(), f"{name} vanished after a concurrent scan"
    finally:
        stop.set()
        for scanner in scanners:
            scanner.join()
