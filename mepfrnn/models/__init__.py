"""The trainable filters by kind. Every class has ``Config`` (a pydantic ModelConfig with the
paper's sizes as defaults), ``loss_name`` and ``world_specific``, and is built as
``cls(cls.Config(**config_dict), world, sim)``."""

from __future__ import annotations

from typing import Any

from mepfrnn.errors import MepfrnnError
from mepfrnn.models.base import ModelConfig, NeuralFilter, NeuralModel, StepOutput
from mepfrnn.models.gru import EnsembleGRU, HeavyGRU
from mepfrnn.models.mepfrnn import MePFRNN, MePFRNNS, MePFRNNW
from mepfrnn.models.pfrnn import PFRNN
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World

MODEL_CLASSES: dict[str, type[NeuralModel]] = {
    cls.kind: cls for cls in (MePFRNN, MePFRNNW, MePFRNNS, PFRNN, HeavyGRU, EnsembleGRU)
}


def model_class(kind: str) -> type[NeuralModel]:
    """The class of a model kind, or a one-line error listing the known kinds."""
    if kind not in MODEL_CLASSES:
        raise MepfrnnError(f"unknown model kind '{kind}' (known: {', '.join(MODEL_CLASSES)})")
    return MODEL_CLASSES[kind]


def build_model(
    kind: str, world: World, sim: SimConfig | None = None, config: dict[str, Any] | None = None
) -> NeuralModel:
    """A freshly initialised model of ``kind`` for ``world`` (config fields override defaults)."""
    from pydantic import ValidationError

    from mepfrnn.errors import describe_validation_error

    cls = model_class(kind)
    try:
        parsed = cls.Config(**(config or {}))  # type: ignore[attr-defined]
    except ValidationError as error:
        raise MepfrnnError(describe_validation_error(error, f"{kind} config")) from None
    return cls(parsed, world, sim or SimConfig())


__all__ = [
    "MODEL_CLASSES",
    "EnsembleGRU",
    "HeavyGRU",
    "MePFRNN",
    "MePFRNNS",
    "MePFRNNW",
    "ModelConfig",
    "NeuralFilter",
    "NeuralModel",
    "PFRNN",
    "StepOutput",
    "build_model",
    "model_class",
]
