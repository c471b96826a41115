"""The GRU baselines of the paper, on PF-RNN's map-conditioned input embedding.

* **HeavyGRU**: one GRU whose hidden size is chosen so that the whole model has about
  ``parameter_factor`` (default K = 30) times PFRNN's parameters on the same world; it has no
  particles.
* **EnsembleGRU**: K small GRUs (their own weights, a shared input encoder) whose poses are
  averaged; the hidden size is chosen so that the whole model has about PFRNN's parameters. Its
  members are its "particles" (equal weights). The members run as one batched matmul per step
  (weights stacked (K, ., .)), never a Python loop over members.

Both start from a zero hidden state and decode with the same pose head as the particle models.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar, Literal, NamedTuple

import torch
from pydantic import Field, model_validator
from torch import nn

from mepfrnn.filters.base import FilterOutput
from mepfrnn.models.base import ModelConfig, NeuralModel, StepOutput
from mepfrnn.models.layers import MapInputEncoder, PoseHead, decode_pose, pose_mean
from mepfrnn.models.pfrnn import PFRNN
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def fit_size(total: Callable[[int], int], target: float, largest: int = 16384) -> int:
    """The smallest-error integer size in [1, largest] for an increasing ``total(size)``."""
    low, high = 1, largest
    while low < high:  # first size whose total reaches the target
        mid = (low + high) // 2
        if total(mid) < target:
            low = mid + 1
        else:
            high = mid
    candidates = [size for size in (low - 1, low) if size >= 1]
    return min(candidates, key=lambda size: abs(total(size) - target))


def gru_parameters(inputs: int, hidden: int) -> int:
    """Parameters of one GRU layer (two bias vectors, as torch.nn.GRU) and its pose head."""
    return 3 * (inputs * hidden + hidden * hidden + 2 * hidden) + 3 * hidden + 3


class GRUConfig(ModelConfig):
    """Input encoder sizes (PFRNN's) and the GRU size or the parameter budget that sets it."""

    hidden: int | None = Field(
        None, ge=1, le=16384, description="GRU hidden size (None: sized from parameter_factor)"
    )
    map_embedding: int = Field(64, ge=1, le=4096)
    measurement_embedding: int = Field(32, ge=1, le=4096)
    motion_embedding: int = Field(32, ge=1, le=4096)


# HeavyGRU's parameter counts in the paper's Table 1 (the figures its results come from); its
# text says K x PFRNN's instead (2.99 M / 6.42 M / 13.5 M / 8.76 M here), kept as sizing "text".
TABLE1_HEAVYGRU_PARAMETERS = {
    "world10": 2_453_239,
    "world18": 2_682_615,
    "world27": 3_169_367,
    "labyrinth": 2_838_263,
}


class HeavyGRUConfig(GRUConfig):
    sizing: Literal["table1", "text"] = Field(
        "table1",
        description="table1: the paper's Table 1 count on its four worlds (text rule elsewhere); "
        "text: parameter_factor x PFRNN's parameters",
    )
    parameter_factor: float = Field(
        30.0, gt=0.0, le=1000.0, description="target parameters / PFRNN's on the world (text)"
    )

    @model_validator(mode="before")
    @classmethod
    def _older_manifests_used_the_text(cls, data: Any) -> Any:
        """Configs saved before ``sizing`` existed were sized by the text's rule."""
        if isinstance(data, dict) and data and "sizing" not in data:
            return {**data, "sizing": "text"}
        return data


class EnsembleGRUConfig(GRUConfig):
    members: int = Field(30, ge=1, le=10_000, description="K, GRUs in the ensemble")
    parameter_factor: float = Field(
        1.0, gt=0.0, le=1000.0, description="target parameters / PFRNN's on the world"
    )


class GRUState(NamedTuple):
    hidden: torch.Tensor  # HeavyGRU (1, B, H); EnsembleGRU (K, B, H)
    context: Any  # the encoded map


def _pfrnn_parameters(config: GRUConfig, world: World, sim: SimConfig) -> int:
    reference = PFRNN.Config(
        map_embedding=config.map_embedding,
        measurement_embedding=config.measurement_embedding,
        motion_embedding=config.motion_embedding,
    )
    return count_parameters(PFRNN(reference, world, sim))


class _MapGRU(NeuralModel):
    """Shared parts: the map-conditioned encoder and the parameter-budget sizing."""

    loss_name: ClassVar[str] = "wmse"
    world_specific: ClassVar[bool] = True

    def __init__(self, config: GRUConfig, world: World, sim: SimConfig) -> None:
        super().__init__(config, world, sim)
        self.encoder = MapInputEncoder(
            world,
            sim.num_beacons,
            config.map_embedding,
            config.measurement_embedding,
            config.motion_embedding,
        )

    def _size(
        self, config: HeavyGRUConfig | EnsembleGRUConfig, world: World, sim: SimConfig, copies: int
    ) -> int:
        if config.hidden is not None:
            return config.hidden
        table1 = TABLE1_HEAVYGRU_PARAMETERS.get(world.name)
        if getattr(config, "sizing", "text") == "table1" and table1 is not None:
            target: float = table1
        else:
            target = config.parameter_factor * _pfrnn_parameters(config, world, sim)
        fixed = count_parameters(self.encoder)
        inputs = self.encoder.out_features
        return fit_size(lambda h: fixed + copies * gru_parameters(inputs, h), target)

    def _embed(self, motions: torch.Tensor, measurements: torch.Tensor, context: Any):
        return self.encoder(self.normalize(motions, measurements), context)


class HeavyGRU(_MapGRU):
    """One large GRU; no particles."""

    kind: ClassVar[str] = "heavygru"
    Config: ClassVar[type[HeavyGRUConfig]] = HeavyGRUConfig

    def __init__(self, config: HeavyGRUConfig, world: World, sim: SimConfig) -> None:
        super().__init__(config, world, sim)
        self.hidden_size = self._size(config, world, sim, copies=1)
        self.gru = nn.GRU(self.encoder.out_features, self.hidden_size, batch_first=True)
        self.head = PoseHead(self.hidden_size, world.width, world.height)

    @property
    def num_particles(self) -> int:
        return 1

    def initial_state(self, batch_size: int) -> GRUState:
        device = self.head.linear.weight.device
        return GRUState(
            torch.zeros(1, batch_size, self.hidden_size, device=device), self.encoder.context()
        )

    def step(
        self, state: GRUState, motion: torch.Tensor, measurement: torch.Tensor
    ) -> tuple[GRUState, StepOutput]:
        embedded = self._embed(motion[:, None], measurement[:, None], state.context)
        out, hidden = self.gru(embedded, state.hidden)
        return GRUState(hidden, state.context), StepOutput(estimate=self.head(out[:, 0]))

    def forward(
        self, motions: torch.Tensor, measurements: torch.Tensor, keep_particles: bool = False
    ) -> FilterOutput:
        state = self.initial_state(motions.shape[0])
        out, _ = self.gru(self._embed(motions, measurements, state.context), state.hidden)
        return FilterOutput(self.head(out))


class EnsembleGRU(_MapGRU):
    """K small GRUs run as one batched GRU; estimate = mean pose of the members."""

    kind: ClassVar[str] = "ensemblegru"
    Config: ClassVar[type[EnsembleGRUConfig]] = EnsembleGRUConfig

    def __init__(self, config: EnsembleGRUConfig, world: World, sim: SimConfig) -> None:
        super().__init__(config, world, sim)
        members, inputs = config.members, self.encoder.out_features
        self.members = members
        self.hidden_size = h = self._size(config, world, sim, copies=members)
        self.width, self.height = float(world.width), float(world.height)
        self.weight_ih = nn.Parameter(torch.empty(members, 3 * h, inputs))
        self.weight_hh = nn.Parameter(torch.empty(members, 3 * h, h))
        self.bias_ih = nn.Parameter(torch.empty(members, 3 * h))
        self.bias_hh = nn.Parameter(torch.empty(members, 3 * h))
        self.head_weight = nn.Parameter(torch.empty(members, 3, h))
        self.head_bias = nn.Parameter(torch.empty(members, 3))
        bound = 1.0 / math.sqrt(h)  # torch.nn.GRU's and nn.Linear's default ranges
        for parameter in self.parameters(recurse=False):
            nn.init.uniform_(parameter, -bound, bound)

    @property
    def num_particles(self) -> int:
        return self.members

    def initial_state(self, batch_size: int) -> GRUState:
        device = self.weight_hh.device
        hidden = torch.zeros(self.members, batch_size, self.hidden_size, device=device)
        return GRUState(hidden, self.encoder.context())

    def _input_gates(self, embedded: torch.Tensor) -> torch.Tensor:
        """(B, T, D) -> input-side gate pre-activations (T, K, B, 3H) of every member."""
        return torch.einsum("btd,kgd->tkbg", embedded, self.weight_ih) + self.bias_ih[:, None]

    def _cell(self, hidden: torch.Tensor, gates_in: torch.Tensor) -> torch.Tensor:
        """torch.nn.GRU's cell for all members: hidden (K, B, H), gates_in (K, B, 3H)."""
        h = self.hidden_size
        gates_h = torch.baddbmm(self.bias_hh[:, None], hidden, self.weight_hh.transpose(1, 2))
        r, z = torch.sigmoid(gates_in[..., : 2 * h] + gates_h[..., : 2 * h]).chunk(2, -1)
        candidate = torch.tanh(gates_in[..., 2 * h :] + r * gates_h[..., 2 * h :])
        return torch.lerp(candidate, hidden, z)  # (1 - z) * n + z * h

    def _poses(self, hidden: torch.Tensor) -> torch.Tensor:
        """Hidden states (..., K, B, H) -> member poses (..., B, K, 3)."""
        raw = torch.einsum("...kbh,kgh->...bkg", hidden, self.head_weight) + self.head_bias
        return decode_pose(raw, self.width, self.height)

    def step(
        self, state: GRUState, motion: torch.Tensor, measurement: torch.Tensor
    ) -> tuple[GRUState, StepOutput]:
        embedded = self._embed(motion[:, None], measurement[:, None], state.context)
        hidden = self._cell(state.hidden, self._input_gates(embedded)[0])
        poses = self._poses(hidden)
        weights = poses.new_full(poses.shape[:-1], 1.0 / self.members)
        return GRUState(hidden, state.context), StepOutput(
            estimate=pose_mean(poses, weights), particles=poses, weights=weights
        )

    def forward(
        self, motions: torch.Tensor, measurements: torch.Tensor, keep_particles: bool = False
    ) -> FilterOutput:
        state = self.initial_state(motions.shape[0])
        gates_in = self._input_gates(self._embed(motions, measurements, state.context))
        hidden, states = state.hidden, []
        for t in range(motions.shape[1]):
            hidden = self._cell(hidden, gates_in[t])
            states.append(hidden)
        poses = self._poses(torch.stack(states)).transpose(0, 1)  # (B, T, K, 3)
        estimates = pose_mean(poses)
        if not keep_particles:
            return FilterOutput(estimates)
        weights = poses.new_full(poses.shape[:-1], 1.0 / self.members)
        return FilterOutput(estimates, poses, weights)


__all__ = ["HeavyGRU", "EnsembleGRU", "count_parameters", "fit_size", "gru_parameters"]
