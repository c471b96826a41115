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

from mepfrnn.checkpoint import find_checkpoints, load_checkpoint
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
    """The world files of one directory (JSON, or reference CSV grids), by file stem.

    ``min_beacons`` (the lab passes ``SimConfig.num_beacons``): a world with fewer beacons than
    one measurement needs is refused like an invalid file (no filter could run on it)."""

    def __init__(
        self, directory: Path, min_beacons: int = 0, read_only: tuple[Path, ...] = ()
    ) -> None:
        #: Where uploads and saved worlds are written (the user's folder).
        self.directory = Path(directory).resolve()
        #: Further folders listed but never written (the shipped worlds of an installed
        #: mepfrnn); a world of the same name in ``directory`` wins.
        self.read_only = tuple(
            d for d in (Path(p).resolve() for p in read_only) if d != self.directory
        )
        self.min_beacons = int(min_beacons)
        self._lock = threading.Lock()
        # One scan at a time, listing included: a scan that listed the folder before a file
        # appeared must not finish after one that saw it and drop it from the list again.
        self._scan_lock = threading.Lock()
        self._entries: dict[str, WorldEntry] = {}
        self.version = 0  # bumped whenever the set of files or their contents changes
        self.rescan()

    def rescan(self) -> bool:
        """Re-read changed files; True when anything changed since the last scan."""
        with self._scan_lock:
            return self._scan()

    def _scan(self) -> bool:
        paths: dict[str, Path] = {}
        for directory in (*self.read_only, self.directory):
            if not directory.is_dir():
                continue
            found: dict[str, Path] = {}
            for path in sorted(directory.iterdir()):
                if path.suffix.lower() in WORLD_SUFFIXES and path.is_file():
                    # A JSON file wins over a CSV grid of the same name.
                    if path.stem not in found or path.suffix.lower() == ".json":
                        found[path.stem] = path
            paths.update(found)  # the user's folder comes last and wins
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
                    world = load_world(path)
                    self.check_usable(world, path.name)
                    entries[name] = WorldEntry(name, path, stamp, world, None)
                except MepfrnnError as error:
                    entries[name] = WorldEntry(name, path, stamp, None, str(error))
            changed = entries != self._entries
            if changed:
                self._entries = entries
                self.version += 1
            return changed

    def check_usable(self, world: World, filename: str) -> None:
        """Refuse a world the lab could not run a filter on (too few beacons)."""
        if len(world.beacons) < self.min_beacons:
            raise MepfrnnError(
                f"'{filename}': world '{world.name}' has {len(world.beacons)} beacons, fewer "
                f"than the {self.min_beacons} nearest ones the measurement needs"
            )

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
        self.check_usable(world, filename)  # refused before anything is written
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

    def label(self, roots: tuple[Path, ...], world: World | None = None) -> str:
        """``<dir> · MSE_c 0.123`` (and the world it was trained on when that differs), the
        folder relative to the first of the catalog's ``roots`` that holds it."""
        where = self.path.name
        for root in roots:
            if self.path.is_relative_to(root):
                where = self.path.relative_to(root).as_posix()
                break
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
    also decides which fit a world: world-specific kinds only their own world).

    Every checkpoint is loaded once when catalogued (again only when its files change): one
    whose manifest reads but whose weights do not load is listed nowhere; :meth:`errors` gives
    its one-line reason, so the app can announce it."""

    def __init__(self, root: Path, read_only: tuple[Path, ...] = ()) -> None:
        #: Where the lab's training jobs write (the user's folder).
        self.root = Path(root)
        #: Further folders whose checkpoints are listed but never written (the shipped ones);
        #: one inside the root (a clone's checkpoints/equal-budget/) is listed with the root.
        mine = self.root.resolve()
        self.read_only = tuple(
            Path(p)
            for p in read_only
            if mine != Path(p).resolve() and mine not in Path(p).resolve().parents
        )
        self._lock = threading.Lock()
        self._scan_lock = threading.Lock()  # one scan at a time, as in WorldCatalog
        self._stamp: tuple[Any, ...] | None = None
        self._fits: dict[str, list[CheckpointChoice]] = {}  # by world fingerprint
        self._checked: dict[Path, tuple[tuple[Any, ...], str | None]] = {}  # stamp, error
        self.version = 0
        self.rescan()

    def _file_stamp(self, directory: Path) -> tuple[Any, ...]:
        stamp = []
        for name in ("manifest.json", "weights.pt"):
            try:
                stat = (directory / name).stat()
                stamp.append((stat.st_size, stat.st_mtime_ns))
            except OSError:
                stamp.append(None)
        return tuple(stamp)

    def _broken(self, directory: Path) -> str | None:
        """Why the checkpoint in ``directory`` cannot be loaded, or None (cached by stamp)."""
        stamp = self._file_stamp(directory)
        with self._lock:
            cached = self._checked.get(directory)
        if cached is not None and cached[0] == stamp:
            return cached[1]
        try:
            load_checkpoint(directory)
            error = None
        except MepfrnnError as problem:
            error = str(problem)
        except Exception as problem:  # a broken file must never break the catalog
            error = f"checkpoint {directory}: {type(problem).__name__}: {problem}"
        with self._lock:
            self._checked[directory] = (stamp, error)
        return error

    def roots(self) -> tuple[Path, ...]:
        """Every folder searched: the user's first, then the read-only ones."""
        return (self.root, *self.read_only)

    def _find(self, world: World | None = None) -> list[Any]:
        infos: list[Any] = []
        for root in self.roots():
            try:
                infos += find_checkpoints(root, world)
            except (MepfrnnError, OSError):
                continue
        return infos

    def errors(self) -> dict[Path, str]:
        """Checkpoints whose manifest reads but whose weights do not load, with the reason."""
        with self._lock:
            return {path: error for path, (_, error) in self._checked.items() if error}

    def _dir_stamp(self) -> tuple[Any, ...]:
        """Cheap change detector: every manifest and weights file below the root, with its
        size and mtime."""
        files = []
        for root in self.roots():
            if root.is_dir():
                files += [*root.rglob("manifest.json"), *root.rglob("weights.pt")]
        stamp = []
        for path in sorted(files):
            try:
                stat = path.stat()
            except OSError:
                continue
            stamp.append((str(path), stat.st_size, stat.st_mtime_ns))
        return tuple(stamp)

    def rescan(self, force: bool = False) -> bool:
        """Forget cached lists when a checkpoint appeared, vanished or changed."""
        with self._scan_lock:
            return self._scan(force)

    def _scan(self, force: bool) -> bool:
        stamp = self._dir_stamp()
        with self._lock:
            if not force and stamp == self._stamp:
                return False
            changed = stamp != self._stamp
            self._stamp = stamp
            self._fits.clear()
        if changed:  # load what is new or changed now, so errors() is complete
            infos = self._find()
            present = {Path(info.path) for info in infos}
            for path in present:
                self._broken(path)
            with self._lock:
                for path in [p for p in self._checked if p not in present]:
                    del self._checked[path]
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
            infos = self._find(world)
            choices = sorted(
                (_choice(info) for info in infos if self._broken(Path(info.path)) is None),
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
