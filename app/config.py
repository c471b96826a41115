"""How the lab server runs: :class:`LabConfig`, the ``mepfrnn serve`` options and a few for
tests (its own module, so the server and the tabs both read it without importing each other)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mepfrnn.ssm import SimConfig
from mepfrnn.world import WORLDS_DIR

DEFAULT_WORLD = "world10"


@dataclass
class LabConfig:
    """How the lab server runs (the ``mepfrnn serve`` options and a few for tests)."""

    host: str = "127.0.0.1"
    port: int = 8080
    worlds_dir: Path = WORLDS_DIR  # listed, and where uploads and saved worlds go
    checkpoints_dir: Path = Path("checkpoints")  # listed, and where training jobs write
    # Listed but never written: the shipped worlds and checkpoints of an installed mepfrnn
    # (``mepfrnn serve`` adds them when its folders are left at their defaults; mepfrnn.paths).
    read_only_worlds: tuple[Path, ...] = ()
    read_only_checkpoints: tuple[Path, ...] = ()
    logs_dir: Path = Path("runs") / "lab-jobs"
    data_dir: Path = Path("data")  # simulated data sets of training jobs (cached)
    sim: SimConfig = field(default_factory=SimConfig)
    device: str = "cpu"
    default_world: str = DEFAULT_WORLD
    prefetch: bool = True  # record filter history ahead while a tab is idle
    poll_interval: float = 0.5
    max_jobs: int = 2
    verbose: bool = False
