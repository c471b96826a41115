"""PFRNN (Ma et al. 2020) as in its reference implementation (Yusufma03/pfrnns, PF-GRU): the
map-conditioned input embedding of :class:`~mepfrnn.models.layers.MapInputEncoder`, then the
particle GRU cell of :mod:`mepfrnn.models.particle` with PF-RNN's extractors and learned
observation weight::

    x      = [ReLU(measurement_embedding(y)) * m_y, ReLU(motion_embedding(u)) * m_u]   # 64
    o, a   = LeakyReLU(measurement_extractor(x)), LeakyReLU(motion_extractor(x))       # 32 each
    e      = a                                    # the cell input
    w'     = observation([h'_k, o]) + w           # Linear(H + 32, 1), then LogSumExp

Parameters at the paper's sizes: 48 208 that do not depend on the world plus the map Linear
``32 * ceil(H/2) * ceil(W/2) * 64 + 64``: 99 472 (10x10), 214 160 (18x18), 449 680 (27x27),
291 984 (34x14). The reference also builds two convolutions for maps wider than 18 that its
forward pass never uses (15 712 parameters); they are left out here. Dropout is left out too
(it has no parameters).

A flaw of the reference kept as is: the observation weight is *linear* in [h'_k, o], and o is
the same for every particle of a trajectory, so its share ``W_o o + b`` is a per-trajectory
constant that the LogSumExp normalisation cancels. The weights therefore depend on h'_k only;
``measurement_extractor`` and ``observation.bias`` get no gradient (the measurement still
reaches the particles through the cell input e, which is built from the whole embedding x).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from pydantic import Field
from torch import nn

from mepfrnn.models.fused import Increment
from mepfrnn.models.layers import MapInputEncoder
from mepfrnn.models.particle import ParticleConfig, ParticleGRU
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World


class PFRNNConfig(ParticleConfig):
    """PFRNN sizes (the reference implementation's as defaults)."""

    map_embedding: int = Field(64, ge=1, le=4096)
    measurement_embedding: int = Field(32, ge=1, le=4096)
    motion_embedding: int = Field(32, ge=1, le=4096)
    extractor: int = Field(32, ge=1, le=4096, description="o_t(x_t) and u_t(x_t) sizes")


class PFRNN(ParticleGRU):
    """PF-GRU on the map-conditioned embedding, K = 30 particles by default."""

    kind: ClassVar[str] = "pfrnn"
    loss_name: ClassVar[str] = "wmse"
    world_specific: ClassVar[bool] = True
    increment_form: ClassVar[Increment] = "linear"
    Config: ClassVar[type[PFRNNConfig]] = PFRNNConfig

    config: PFRNNConfig

    def __init__(self, config: PFRNNConfig, world: World, sim: SimConfig) -> None:
        super().__init__(config, world, sim, input_size=config.extractor)
        self.encoder = MapInputEncoder(
            world,
            sim.num_beacons,
            config.map_embedding,
            config.measurement_embedding,
            config.motion_embedding,
        )
        size = self.encoder.out_features
        self.measurement_extractor = nn.Linear(size, config.extractor)
        self.motion_extractor = nn.Linear(size, config.extractor)
        self.observation = nn.Linear(config.hidden + config.extractor, 1)

    def make_context(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encoder.context()

    def encode_inputs(
        self, inputs: torch.Tensor, context: Any
    ) -> tuple[torch.Tensor, torch.Tensor]:
        embedded = self.encoder(inputs, context)
        observed = F.leaky_relu(self.measurement_extractor(embedded))
        motion = F.leaky_relu(self.motion_extractor(embedded))
        weight = self.observation.weight[:, self.hidden_size :]
        return motion, F.linear(observed, weight, self.observation.bias)  # (B, T, 1)

    def increment_weights(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        return self.observation.weight[:, : self.hidden_size], None

    def weight_increment(self, hidden: torch.Tensor, weight_input: torch.Tensor) -> torch.Tensor:
        own = F.linear(hidden, self.observation.weight[:, : self.hidden_size]).squeeze(-1)
        return own + weight_input  # (B, K) + (B, 1)
