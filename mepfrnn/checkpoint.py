"""Checkpoints of neural filters: a directory with ``manifest.json`` and ``weights.pt``.

* ``weights.pt`` is a plain torch state dict, loaded with ``torch.load(weights_only=True)``, so
  loading a checkpoint can never execute code. Parameters may be stored in float16
  (``dtype="float16"``); buffers (normalisation statistics, BatchNorm statistics) always stay in
  float32. Everything is float32 again after loading.
* ``manifest.json`` (:class:`Manifest`) says what the weights are: model kind and config, the
  world (name, fingerprint and full JSON), SimConfig, data sizes, epochs, best validation
  metrics, normalisation statistics, the training config, git commit and creation time.

Writes are atomic: each file is written to a temporary file in the same directory and renamed
over the old one (``os.replace``), weights first, then the manifest. A kill at any moment leaves
the previous checkpoint loadable; in the instant between the two renames the directory holds the
new weights with the previous manifest (both valid, same architecture, the manifest's metrics one
improvement behind).

World-specific models (``pfrnn``, ``heavygru``, ``ensemblegru``) only load for the world they were
trained on (same :meth:`World.fingerprint`); mePFRNN variants see no map and load for any world.
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mepfrnn.atomic import atomic_write
from mepfrnn.errors import MepfrnnError, describe_validation_error
from mepfrnn.paths import is_installed
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World, world_from_json

if TYPE_CHECKING:
    from mepfrnn.models.base import NeuralFilter, NeuralModel

FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
WEIGHTS_NAME = "weights.pt"
CHECKPOINTS_DIR = Path("checkpoints")
PROJECT_ROOT = Path(__file__).resolve().parent.parent

WeightsDtype = Literal["float32", "float16"]


class BestMetrics(BaseModel):
    """Validation metrics of the stored weights and the epoch (1-based) that produced them."""

    model_config = ConfigDict(allow_inf_nan=False)  # a NaN best score is a corrupt manifest

    val_mse_c: float
    val_fse: float
    epoch: int = Field(ge=0)


class Normalization(BaseModel):
    """Training-set mean and std of the model input [motion (3), measurement (k)]."""

    mean: list[float]
    std: list[float]


class DataSizes(BaseModel):
    """Trajectories in the training and validation splits."""

    train: int = Field(ge=0)
    val: int = Field(ge=0)


class Manifest(BaseModel):
    """What a checkpoint's weights are (``manifest.json``)."""

    model_config = ConfigDict(extra="ignore")  # newer minor fields are ignored, not fatal

    format_version: int = FORMAT_VERSION
    kind: str = Field(min_length=1)
    config: dict[str, Any] = Field(default_factory=dict, description="the model's Config")
    world_specific: bool
    world_name: str
    world_fingerprint: str
    world: dict[str, Any] = Field(description="the full world JSON it was trained on")
    sim: SimConfig
    data: DataSizes
    epochs: int = Field(ge=0, description="epochs trained when this checkpoint was written")
    best: BestMetrics
    normalization: Normalization
    num_parameters: int = Field(ge=0)
    train_config: dict[str, Any] = Field(default_factory=dict)
    git_commit: str = "unknown"
    created: str = ""
    dtype: WeightsDtype = "float32"

    def world_model(self) -> World:
        """The world this checkpoint was trained on."""
        return world_from_json(json.dumps(self.world), "checkpoint manifest (world)")

    @classmethod
    def for_model(
        cls,
        model: NeuralModel,
        world: World,
        sim: SimConfig,
        *,
        data: DataSizes,
        epochs: int,
        best: BestMetrics,
        train_config: dict[str, Any] | None = None,
        dtype: WeightsDtype = "float32",
        commit: str | None = None,
    ) -> Manifest:
        """The manifest of ``model`` as it is now: everything derivable from the model and the
        world is filled in here, so the trainer, the lab's helpers and the tests agree."""
        return cls(
            kind=model.kind,
            config=model.config.model_dump(),
            world_specific=model.world_specific,
            world_name=world.name,
            world_fingerprint=world.fingerprint(),
            world=json.loads(world.to_json()),
            sim=sim,
            data=data,
            epochs=epochs,
            best=best,
            normalization=Normalization(
                mean=model.input_mean.tolist(), std=model.input_std.tolist()
            ),
            num_parameters=sum(p.numel() for p in model.parameters() if p.requires_grad),
            train_config=train_config or {},
            git_commit=commit if commit is not None else git_commit(),
            created=now_iso(),
            dtype=dtype,
        )


@dataclass(frozen=True)
class CheckpointInfo:
    """One checkpoint found on disk (manifest only; weights are not read)."""

    path: Path
    kind: str | None = None
    world_name: str | None = None
    fingerprint: str | None = None
    world_specific: bool | None = None
    val_mse_c: float | None = None
    epochs: int | None = None
    error: str | None = None  # why it cannot be used, None when it looks fine

    @property
    def label(self) -> str:
        """Text for a dropdown: ``mepfrnn · world10 · MSE_c 0.123 (equal-budget/world10/...)``."""
        if self.error:
            return f"{self.path} (unusable: {self.error})"
        return f"{self.kind} · {self.world_name} · MSE_c {self.val_mse_c:.3g} ({self.path})"


# --- helpers ------------------------------------------------------------------------------


def model_class(kind: str) -> type[NeuralModel]:
    """The model class registered for ``kind`` (:func:`mepfrnn.models.model_class`, imported
    late: the models import this package's siblings)."""
    from mepfrnn.models import model_class as registered

    return registered(kind)


def git_commit() -> str:
    """The project's ``git rev-parse HEAD``, or 'unknown' outside a git checkout (an installed
    wheel says 'unknown' too: the folder around site-packages may be some other repository)."""
    if is_installed():
        return "unknown"
    try:
        result = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=PROJECT_ROOT,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    commit = result.stdout.strip()
    return commit if result.returncode == 0 and commit else "unknown"


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def atomic_torch_save(obj: object, path: Path) -> None:
    atomic_write(path, lambda handle: torch.save(obj, handle))


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__


def safe_torch_load(path: Path, what: str) -> Any:
    """``torch.load(weights_only=True)`` with every failure as one clear MepfrnnError."""
    if not path.is_file():
        raise MepfrnnError(f"{what} not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for a broken file
        raise MepfrnnError(f"corrupt {what} {path}: {_first_line(error)}") from None


# --- save ---------------------------------------------------------------------------------


def storable_state_dict(model: NeuralModel, dtype: WeightsDtype) -> dict[str, torch.Tensor]:
    """The model's state dict on CPU; parameters cast to ``dtype``, buffers kept as they are."""
    parameter_names = {name for name, _ in model.named_parameters()}
    state: dict[str, torch.Tensor] = {}
    for name, tensor in model.state_dict().items():
        tensor = tensor.detach().to("cpu")
        if dtype == "float16" and name in parameter_names and tensor.is_floating_point():
            tensor = tensor.to(torch.float16)
        state[name] = tensor.clone()
    return state


def save_checkpoint(directory: Path, model: NeuralModel, manifest: Manifest) -> None:
    """Write ``weights.pt`` then ``manifest.json`` atomically into ``directory``."""
    directory = Path(directory)
    state = storable_state_dict(model, manifest.dtype)
    atomic_torch_save(state, directory / WEIGHTS_NAME)
    text = manifest.model_dump_json(indent=2) + "\n"
    atomic_write(directory / MANIFEST_NAME, lambda handle: handle.write(text.encode()))


# --- load ---------------------------------------------------------------------------------


def read_manifest(directory: Path) -> Manifest:
    """The checkpoint's manifest, validated; one-line errors for every problem."""
    directory = Path(directory)
    if not directory.exists():
        raise MepfrnnError(f"checkpoint not found: {directory}")
    if not directory.is_dir():
        raise MepfrnnError(f"not a checkpoint directory: {directory}")
    path = directory / MANIFEST_NAME
    if not path.is_file():
        raise MepfrnnError(f"checkpoint {directory} has no {MANIFEST_NAME}")
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise MepfrnnError(f"corrupt checkpoint manifest {path}: {_first_line(error)}") from None
    if not isinstance(raw, dict):
        raise MepfrnnError(f"corrupt checkpoint manifest {path}: not a JSON object")
    version = raw.get("format_version")
    if version != FORMAT_VERSION:
        raise MepfrnnError(
            f"checkpoint {directory} has unknown format version {version!r} "
            f"(this mepfrnn reads version {FORMAT_VERSION})"
        )
    try:
        return Manifest.model_validate(raw)
    except ValidationError as error:
        raise MepfrnnError(
            describe_validation_error(error, f"corrupt checkpoint manifest {path}")
        ) from None


def check_world(manifest: Manifest, world: World, directory: Path) -> None:
    """A world-specific checkpoint must be used on the world it was trained for."""
    if manifest.world_specific and world.fingerprint() != manifest.world_fingerprint:
        raise MepfrnnError(
            f"checkpoint {directory} is a {manifest.kind} model trained for world "
            f"'{manifest.world_name}' (fingerprint {manifest.world_fingerprint}); it does not fit "
            f"world '{world.name}' (fingerprint {world.fingerprint()}): {manifest.kind} "
            "is world-specific"
        )


def _check_state_dict(state: object, model: NeuralModel, path: Path) -> dict[str, torch.Tensor]:
    """The stored state dict as float32-ready tensors, checked key by key against ``model``."""
    if not isinstance(state, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise MepfrnnError(f"corrupt checkpoint weights {path}: not a state dict of tensors")
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        detail = f"missing '{missing[0]}'" if missing else f"unexpected '{unexpected[0]}'"
        count = len(missing) + len(unexpected)
        raise MepfrnnError(
            f"checkpoint weights {path} do not fit the {model.kind} model of its manifest: "
            f"{detail} ({count} key{'s' if count > 1 else ''} differ)"
        )
    for name, tensor in expected.items():
        if tuple(state[name].shape) != tuple(tensor.shape):
            raise MepfrnnError(
                f"checkpoint weights {path} do not fit the {model.kind} model of its manifest: "
                f"'{name}' has shape {tuple(state[name].shape)}, the model needs "
                f"{tuple(tensor.shape)}"
            )
    return {
        name: value.to(expected[name].dtype) if value.is_floating_point() else value
        for name, value in state.items()
    }


def load_checkpoint(
    directory: Path,
    world: World | None = None,
    device: torch.device | str = "cpu",
    kind: str | None = None,
) -> tuple[NeuralModel, Manifest]:
    """The model (float32, eval mode, on ``device``) and manifest stored in ``directory``.

    ``world`` defaults to the manifest's own world; a world-specific model refuses another one.
    ``kind``, when given, must match the checkpoint's model kind.
    """
    directory = Path(directory)
    manifest = read_manifest(directory)
    if kind is not None and manifest.kind != kind:
        raise MepfrnnError(
            f"checkpoint {directory} holds a '{manifest.kind}' model, not the '{kind}' requested"
        )
    cls = model_class(manifest.kind)
    world = world if world is not None else manifest.world_model()
    check_world(manifest, world, directory)
    try:
        config = cls.Config(**manifest.config)  # type: ignore[attr-defined]
    except ValidationError as error:
        raise MepfrnnError(
            describe_validation_error(error, f"checkpoint {directory}: model config")
        ) from None
    model = cls(config, world, manifest.sim)
    weights_path = directory / WEIGHTS_NAME
    state = _check_state_dict(
        safe_torch_load(weights_path, "checkpoint weights"), model, weights_path
    )
    model.load_state_dict(state)
    built = sum(p.numel() for p in model.parameters() if p.requires_grad)
    if built != manifest.num_parameters:
        raise MepfrnnError(
            f"checkpoint {directory}: its manifest says {manifest.num_parameters} parameters but "
            f"its config builds a model of {built} (a manifest edited or from another version)"
        )
    model.precision = manifest.train_config.get("precision", "float32")
    return model.to(device).eval(), manifest


def load_filter(
    directory: Path, world: World | None = None, device: torch.device | str = "cpu"
) -> NeuralFilter:
    """A checkpoint behind the Filter interface (used by ``build_filter``)."""
    from mepfrnn.models.base import NeuralFilter

    model, manifest = load_checkpoint(directory, world, device)
    world = world if world is not None else manifest.world_model()
    return NeuralFilter(model, world, manifest.sim, device)


# --- discovery ----------------------------------------------------------------------------


def checkpoint_info(directory: Path) -> CheckpointInfo:
    """What the manifest in ``directory`` says, or the error that makes it unusable."""
    directory = Path(directory)
    try:
        manifest = read_manifest(directory)
        if not (directory / WEIGHTS_NAME).is_file():
            raise MepfrnnError(f"checkpoint {directory} has no {WEIGHTS_NAME}")
    except MepfrnnError as error:
        return CheckpointInfo(path=directory, error=str(error))
    return CheckpointInfo(
        path=directory,
        kind=manifest.kind,
        world_name=manifest.world_name,
        fingerprint=manifest.world_fingerprint,
        world_specific=manifest.world_specific,
        val_mse_c=manifest.best.val_mse_c,
        epochs=manifest.epochs,
    )


def find_checkpoints(
    root: Path = CHECKPOINTS_DIR, world: World | None = None, include_broken: bool = False
) -> list[CheckpointInfo]:
    """Every checkpoint under ``root`` (any depth), sorted by path.

    With ``world``, only those usable on it: world-independent kinds (mePFRNN variants) always,
    world-specific ones when the fingerprint matches. Unreadable checkpoints are skipped, or
    listed with ``error`` set when ``include_broken``.
    """
    root = Path(root)
    if not root.is_dir():
        return []
    found: list[CheckpointInfo] = []
    for manifest_path in sorted(root.rglob(MANIFEST_NAME)):
        info = checkpoint_info(manifest_path.parent)
        if info.error is not None:
            if include_broken:
                found.append(info)
            continue
        if world is not None and info.world_specific and info.fingerprint != world.fingerprint():
            continue
        found.append(info)
    return found


__all__ = [
    "FORMAT_VERSION",
    "BestMetrics",
    "CheckpointInfo",
    "DataSizes",
    "Manifest",
    "Normalization",
    "find_checkpoints",
    "git_commit",
    "load_checkpoint",
    "load_filter",
    "model_class",
    "read_manifest",
    "save_checkpoint",
]
