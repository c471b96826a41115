"""Data sets on disk: simulated splits as .npz files with their world and SimConfig inside."""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, Field, ValidationError

from mepfrnn.atomic import atomic_write
from mepfrnn.errors import MepfrnnError
from mepfrnn.simulate import Trajectories, simulate
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World, world_from_json

SPLIT_SEEDS = {"train": 1, "val": 2, "test": 3}
DATA_DIR = Path("data")


class SplitSizes(BaseModel):
    """Trajectories per split; the paper's 8000 / 1000 / 10000 by default."""

    train: int = Field(8000, ge=0)
    val: int = Field(1000, ge=0)
    test: int = Field(10000, ge=0)


def save_trajectories(
    path: Path, trajectories: Trajectories, world: World, config: SimConfig, seed: int
) -> None:
    """Write trajectories atomically (temporary file + rename) with world and config inside."""
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"world": json.loads(world.to_json()), "sim": config.model_dump(), "seed": seed}
    arrays = {
        "starts": trajectories.starts,
        "states": trajectories.states,
        "motions": trajectories.motions,
        "measurements": trajectories.measurements,
        "collided": trajectories.collided,
    }
    saved = {name: value.cpu().numpy() for name, value in arrays.items()}
    atomic_write(
        path, lambda handle: np.savez_compressed(handle, **saved, meta=np.array(json.dumps(meta)))
    )


def load_trajectories(path: Path) -> tuple[Trajectories, World, SimConfig, int]:
    """Read a data file written by :func:`save_trajectories`."""
    if not path.is_file():
        raise MepfrnnError(f"data file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: torch.from_numpy(data[key]) for key in Trajectories.__annotations__}
            meta = json.loads(str(data["meta"]))
        world = world_from_json(json.dumps(meta["world"]), f"{path} (world)")
        config = SimConfig.model_validate(meta["sim"])
        seed = int(meta["seed"])
    except (
        OSError,
        ValueError,
        TypeError,
        KeyError,
        zipfile.BadZipFile,
        EOFError,
        ValidationError,
    ) as error:
        raise MepfrnnError(f"corrupt data file {path}: {one_line(error)}") from None
    _check_arrays(arrays, config, path)
    return Trajectories(**arrays), world, config, seed


def _check_arrays(arrays: dict[str, torch.Tensor], config: SimConfig, path: Path) -> None:
    """Shapes that agree with each other and with the file's own config, finite numbers: a
    damaged or hand-edited cache fails here in one line, not deep inside a filter."""
    n = arrays["starts"].shape[0] if arrays["starts"].ndim else -1
    t, k = config.steps, config.num_beacons
    expected = {
        "starts": (n, 3),
        "states": (n, t, 3),
        "motions": (n, t, 3),
        "measurements": (n, t, k),
        "collided": (n, t),
    }
    for name, shape in expected.items():
        if tuple(arrays[name].shape) != shape:
            raise MepfrnnError(
                f"corrupt data file {path}: '{name}' has shape {tuple(arrays[name].shape)}, "
                f"expected {shape} ({n} trajectories of {t} steps, {k} ranges)"
            )
        if arrays[name].is_floating_point() and not bool(torch.isfinite(arrays[name]).all()):
            raise MepfrnnError(f"corrupt data file {path}: '{name}' holds NaN or infinity")


def one_line(error: BaseException) -> str:
    return " ".join(str(error).split()) or type(error).__name__


def split_path(
    data_dir: Path, world: World, split: str, size: int, config: SimConfig | None = None
) -> Path:
    """Where a split is cached: ``<data_dir>/<world>/<split>-<size>.npz`` for the paper's
    SimConfig, with a short config hash appended for any other config (so a run with, say,
    ``--steps 50`` never replaces the default files others rely on)."""
    stem = f"{split}-{size}"
    if config is not None and config != SimConfig():
        digest = hashlib.sha256(config.model_dump_json().encode()).hexdigest()[:8]
        stem += f"-{digest}"
    return Path(data_dir) / world.name / f"{stem}.npz"


def load_or_simulate(
    world: World,
    split: str,
    size: int,
    config: SimConfig | None = None,
    data_dir: Path = DATA_DIR,
    progress: Callable[[int, int], None] | None = None,
) -> Trajectories:
    """The split's trajectories from ``data_dir``, simulating and caching them when missing or
    when the cached file was made for another world or config."""
    config = config or SimConfig()
    if split not in SPLIT_SEEDS:
        raise MepfrnnError(f"unknown split '{split}' (known: {', '.join(SPLIT_SEEDS)})")
    seed = SPLIT_SEEDS[split]
    if Path(data_dir).exists() and not Path(data_dir).is_dir():
        raise MepfrnnError(f"data folder {data_dir} is a file, not a folder")
    path = split_path(data_dir, world, split, size, config)
    if path.is_file():
        try:
            trajectories, cached_world, cached_config, cached_seed = load_trajectories(path)
            same = (
                cached_world.fingerprint() == world.fingerprint()
                and cached_config == config
                and cached_seed == seed
                and len(trajectories) == size
            )
            if same:
                return trajectories
        except MepfrnnError:
            pass  # a corrupt cache is regenerated below (it is derived data)
    trajectories = simulate(world, size, config, seed=seed, progress=progress)
    try:
        save_trajectories(path, trajectories, world, config, seed)
    except OSError as error:
        raise MepfrnnError(f"cannot write the data cache {path}: {error.strerror}") from None
    return trajectories


def load_split_prefix(
    world: World,
    split: str,
    size: int,
    config: SimConfig | None = None,
    data_dir: Path = DATA_DIR,
) -> Trajectories:
    """The first ``size`` trajectories of the split at the paper's size (:class:`SplitSizes`).

    A split of N trajectories is not the start of a split of 10 000: the simulator draws the
    whole batch's noise at once. So ``load_or_simulate(world, "test", 1000)`` is not Table 2's
    trajectories, which are the first 1 000 of Table 1's 10 000; this is (and, for ``size`` at
    most the paper's, the same runs whatever the size asked for). Larger sizes are simulated
    as asked."""
    full = getattr(SplitSizes(), split, None)
    if full is None or size > full:
        return load_or_simulate(world, split, size, config, data_dir)
    return load_or_simulate(world, split, full, config, data_dir).subset(slice(0, size))
