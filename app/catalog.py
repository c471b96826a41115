"""What the lab can show: the world files in ``worlds/`` and the checkpoints in ``checkpoints/``.

Both catalogs are shared by every tab, rescan cheaply (file names, sizes and modification times)
and never raise on a bad file: a world file that fails validation is reported by name with its
one-line error, so the app can notify instead of crashing.
"""

from __future__ import annotations

import os
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mepfrnn.checkpoint import find_checkpoints
from mepfrnn.errors import MepfrnnError
from mepfrnn.world import World, load_world, world_from_json

WORLD_SUFFIXES = (".json", ".csv")
MAX_UPLOAD_BYTES = 2_000_000


@dataclass(frozen=True)
class WorldEntry:
    """One world file: its validated world, or the one-line reason it is unusable."""

    name: str
    path: Path
    stamp: tuple[int, int]  # (size, mtime_ns): reparse only when the file changes
    world: World | None
    error: str | None


class WorldCatalog:
    """The world files of one directory (JSON, or reference CSV grids), by file stem."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory).resolve()
        self._lock = threading.Lock()
        self._entries: dict[str, WorldEntry] = {}
        self.version = 0  # bumped whenever the set of files or their contents changes
        self.rescan()

    def rescan(self) -> bool:
        """Re-read changed files; True when anything changed since the last scan."""
        paths: dict[str, Path] = {}
        if self.directory.is_dir():
            for path in sorted(self.directory.iterdir()):
                if path.suffix.lower() in WORLD_SUFFIXES and path.is_file():
                    # A JSON file wins over a CSV grid of the same name.
                    if path.stem not in paths or path.suffix.lower() == ".json":
                        paths[path.stem] = path
        with self._lock:
            entries: dict[str, WorldEntry] = {}
            for name, path in paths.items():
                try:
                    stat = path.stat()
                except OSError:
                    continue
                stamp = (stat.st_size, stat.st_mtime_ns)
                old = self._entries.get(name)
                if old is not None and old.path == path and old.stamp == stamp:
                    entries[name] = old
                    continue
                try:
                    entries[name] = WorldEntry(name, path, stamp, load_world(path), None)
                except MepfrnnError as error:
                    entries[name] = WorldEntry(name, path, stamp, None, str(error))
            changed = entries != self._entries
            if changed:
                self._entries = entries
                self.version += 1
            return changed

    def names(self) -> list[str]:
        """Names of the valid worlds, sorted."""
        with self._lock:
            return [name for name, entry in self._entries.items() if entry.world is not None]

    def errors(self) -> dict[str, str]:
        """One-line errors of the world files that failed validation, by file name."""
        with self._lock:
            return {
                entry.path.name: entry.error
                for entry in self._entries.values()
                if entry.error is not None
            }

    def get(self, name: str) -> World:
        """The world of that name; a file changed since the last scan is re-read first."""
        self.rescan()
        with self._lock:
            entry = self._entries.get(name)
        if entry is None:
            raise MepfrnnError(f"world '{name}' is no longer in {self.directory}")
        if entry.world is None:
            raise MepfrnnError(str(entry.error))
        return entry.world

    def path(self, name: str) -> Path:
        """The file a world was read from."""
        with self._lock:
            entry = self._entries.get(name)
        if entry is None:
            raise MepfrnnError(f"world '{name}' is no longer in {self.directory}")
        return entry.path

    def add_file(self, filename: str, content: bytes) -> World:
        """Validate an uploaded world file and write it into the directory, never overwriting
        an existing file. The world's name must match the file name."""
        path = Path(filename)
        if path.name != filename or path.suffix.lower() != ".json" or not path.stem:
            raise MepfrnnError(f"'{filename}': upload a world as a .json file")
        if len(content) > MAX_UPLOAD_BYTES:
            raise MepfrnnError(f"'{filename}' is larger than {MAX_UPLOAD_BYTES} bytes")
        try:
            text = content.decode("utf-8")
        except UnicodeDecodeError:
            raise MepfrnnError(f"'{filename}' is not UTF-8 text") from None
        world = world_from_json(text, filename)
        if world.name != path.stem:
            raise MepfrnnError(
                f"'{filename}': the world is named '{world.name}'; name the file "
                f"'{world.name}.json'"
            )
        target = self.directory / path.name
        if target.exists() or world.name in self.names():
            raise MepfrnnError(f"a world named '{world.name}' already exists; not overwritten")
        self.directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.directory, suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as handle:
                handle.write(text)
            os.link(tmp, target)  # fails instead of replacing a file created meanwhile
        except FileExistsError:
            raise MepfrnnError(
                f"a world named '{world.name}' already exists; not overwritten"
            ) from None
        finally:
            Path(tmp).unlink(missing_ok=True)
        self.rescan()
        return world


@dataclass(frozen=True)
class CheckpointChoice:
    """A checkpoint as the app offers it: where it is, which model, and a label for menus."""

    path: Path
    kind: str
    world_name: str
    val_mse_c: float | None

    def label(self, root: Path, world: World | None = None) -> str:
        """``<dir> · MSE_c 0.123`` (and the world it was trained on when that differs)."""
        try:
            where = str(self.path.relative_to(root))
        except ValueError:
            where = self.path.name
        score = "" if self.val_mse_c is None else f" · MSE_c {self.val_mse_c:.3f}"
        other = (
            f" · trained on {self.world_name}"
            if world is not None and self.world_name and self.world_name != world.name
            else ""
        )
        return f"{where}{score}{other}"


def _choice(info: Any) -> CheckpointChoice:
    val = info.val_mse_c
    return CheckpointChoice(
        path=Path(info.path),
        kind=str(info.kind),
        world_name=str(info.world_name or ""),
        val_mse_c=None if val is None else float(val),
    )


class CheckpointCatalog:
    """The usable checkpoints under one directory, as ``mepfrnn.checkpoint`` finds them (which
    also decides which fit a world: world-specific kinds only their own world)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self._lock = threading.Lock()
        self._stamp: tuple[Any, ...] | None = None
        self._fits: dict[str, list[CheckpointChoice]] = {}  # by world fingerprint
        self.version = 0
        self.rescan()

    def _dir_stamp(self) -> tuple[Any, ...]:
        """Cheap change detector: every manifest and weights file below the root, with its
        size and mtime."""
        if not self.root.is_dir():
            return ()
        stamp = []
        for path in sorted([*self.root.rglob("manifest.json"), *self.root.rglob("weights.pt")]):
            try:
                stat = path.stat()
            except OSError:
                continue
            stamp.append((str(path), stat.st_size, stat.st_mtime_ns))
        return tuple(stamp)

    def rescan(self, force: bool = False) -> bool:
        """Forget cached lists when a checkpoint appeared, vanished or changed."""
        stamp = self._dir_stamp()
        with self._lock:
            if not force and stamp == self._stamp:
                return False
            changed = stamp != self._stamp
            self._stamp = stamp
            self._fits.clear()
            if changed:
                self.version += 1
            return changed

    def for_world(self, world: World, kind: str | None = None) -> list[CheckpointChoice]:
        """Checkpoints usable on this world: those trained on it first, each group best
        validation MSE_c first (a world-independent mePFRNN trained on a small world has a
        small MSE_c there, which says nothing about this world)."""
        key = world.fingerprint()
        with self._lock:
            choices = self._fits.get(key)
        if choices is None:
            try:
                infos = find_checkpoints(self.root, world)
            except (MepfrnnError, OSError):
                infos = []
            choices = sorted(
                (_choice(info) for info in infos),
                key=lambda c: (
                    c.world_name != world.name,
                    c.val_mse_c is None,
                    c.val_mse_c or 0.0,
                    str(c.path),
                ),
            )
            with self._lock:
                self._fits[key] = choices
        return [c for c in choices if kind is None or c.kind == kind]
