"""mePFRNN (Korkin, Oseledets, Katrutsa): a particle GRU with no world input at all, so its
parameter count is the same for every world; and ``mepfrnn-w``, the variant whose weight model
also sees each particle's hidden state.

Scheme (paper) with u the standardised motion (3) and y the standardised measurement (k)::

    e_u = LeakyReLU(fuse([ReLU(motion_embedding(u)), ReLU(measurement_embedding(y))]))
    e   = [e_u, y]                                     # the cell input, E = 32 + k
    ... the particle GRU cell of mepfrnn.models.particle on e ...
    w'  = weight_mlp(y) ** 2 + w                       # then normalised by LogSumExp

``weight_mlp`` is Linear(k, k) LeakyReLU(0.1) Linear(k, 1, no bias). Layer shapes at the paper's
sizes (H = 64, embeddings 32, k = 5, K = 30) and their parameters::

    motion_embedding       Linear(3, 32)              128
    measurement_embedding  Linear(5, 32)              192
    fuse                   Linear(64, 32)           2 080
    gates (z, r)           Linear(64 + 37, 128)    13 056
    proposal (mu, Sigma)   Linear(64 + 37, 128)    13 056
    batch_norm             BatchNorm1d(30)             60
    weight_mlp             Linear(5, 5), Linear(5, 1)  35
    head                   Linear(64, 3)              195
                                                   ------
                                                   28 802

The flaw: y is the same for every particle of a trajectory, so the paper's increment is the same
for all of them and the LogSumExp normalisation cancels it: the weights stay uniform (-log K) and
``weight_mlp`` gets no gradient. ``mepfrnn-w`` feeds the weight MLP [h'_k, y] instead
(first layer Linear(H + k, k): 29 122 parameters at the paper's sizes), still world-free.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from pydantic import Field
from torch import nn

from mepfrnn.geometry import nearest_beacons
from mepfrnn.models.fused import Increment
from mepfrnn.models.particle import ParticleConfig, ParticleGRU
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World


class MePFRNNConfig(ParticleConfig):
    """mePFRNN sizes (the paper's as defaults)."""

    motion_embedding: int = Field(32, ge=1, le=4096)
    measurement_embedding: int = Field(32, ge=1, le=4096)
    fused_embedding: int = Field(32, ge=1, le=4096, description="e_u size")
    weight_hidden: int | None = Field(
        None, ge=1, le=4096, description="weight MLP hidden width (None: k, as the paper)"
    )


class MePFRNN(ParticleGRU):
    """The paper's mePFRNN: the weight MLP sees the measurement only."""

    kind: ClassVar[str] = "mepfrnn"
    loss_name: ClassVar[str] = "loss_l"
    world_specific: ClassVar[bool] = False
    weight_sees_hidden: ClassVar[bool] = False
    Config: ClassVar[type[MePFRNNConfig]] = MePFRNNConfig

    config: MePFRNNConfig

    def __init__(self, config: MePFRNNConfig, world: World, sim: SimConfig) -> None:
        k = sim.num_beacons
        super().__init__(config, world, sim, input_size=config.fused_embedding + k)
        self.num_beacons = k
        self.motion_embedding = nn.Linear(3, config.motion_embedding)
        self.measurement_embedding = nn.Linear(k, config.measurement_embedding)
        self.fuse = nn.Linear(
            config.motion_embedding + config.measurement_embedding, config.fused_embedding
        )
        width = config.weight_hidden or k
        extra = config.hidden if self.weight_sees_hidden else 0
        self.weight_mlp = nn.Sequential(
            nn.Linear(extra + k, width), nn.LeakyReLU(0.1), nn.Linear(width, 1, bias=False)
        )

    def cell_input(self, inputs: torch.Tensor) -> torch.Tensor:
        """The cell input e = [e_u, y] (B, T, 32 + k) from standardised inputs."""
        measurement = inputs[..., 3:]
        motion = F.relu(self.motion_embedding(inputs[..., :3]))
        embedded = F.relu(self.measurement_embedding(measurement))
        fused = F.leaky_relu(self.fuse(torch.cat([motion, embedded], -1)))
        return torch.cat([fused, measurement], -1)

    def encode_inputs(
        self, inputs: torch.Tensor, context: Any
    ) -> tuple[torch.Tensor, torch.Tensor]:
        measurement = inputs[..., 3:]
        cell = self.cell_input(inputs)
        if self.weight_sees_hidden:
            # The measurement's share of the first weight layer, for all steps at once.
            first = self.weight_mlp[0]
            return cell, F.linear(measurement, first.weight[:, self.hidden_size :], first.bias)
        return cell, self.weight_mlp(measurement).square()  # (B, T, 1), same for every particle

    def increment_weights(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        if not self.weight_sees_hidden:
            return None, None
        return self.weight_mlp[0].weight[:, : self.hidden_size], self.weight_mlp[2].weight

    def weight_increment(self, hidden: torch.Tensor, weight_input: torch.Tensor) -> torch.Tensor:
        if not self.weight_sees_hidden:
            return weight_input  # (B, 1): broadcast over particles, cancelled by LogSumExp
        first, last = self.weight_mlp[0], self.weight_mlp[2]
        pre = F.linear(hidden, first.weight[:, : self.hidden_size]) + weight_input.unsqueeze(1)
        return F.linear(F.leaky_relu(pre, 0.1), last.weight).squeeze(-1).square()


class MePFRNNW(MePFRNN):
    """``mepfrnn-w``: the weight MLP sees [h'_k, y], so the weights can differ per particle."""

    kind: ClassVar[str] = "mepfrnn-w"
    weight_sees_hidden: ClassVar[bool] = True
    increment_form: ClassVar[Increment] = "mlp"


class MePFRNNSConfig(MePFRNNConfig):
    """``mepfrnn-s`` sizes: mePFRNN's, plus the sensor model's sigma and whether it is learned."""

    sensor_sigma: float = Field(
        0.3,
        gt=0.0,
        le=10.0,
        description="sigma of the Gaussian range likelihood: where it starts if learned, "
        "its value if held (the PF's is 0.3)",
    )
    learn_sensor_sigma: bool = Field(
        True,
        description="learn sigma (a parameter) or hold it at sensor_sigma (a saved buffer): "
        "a learned one drifted wide on world18 and world27, leaving the weights equal "
        "(docs/results.md, 'mePFRNN-S's learned sigma, probed')",
    )


#: The learned sigma is kept in this range: below it the weights of 30 particles collapse onto
#: one, above it the measurement says nothing.
SENSOR_SIGMA_RANGE = (0.03, 5.0)


class MePFRNNS(MePFRNN):
    """``mepfrnn-s`` (beyond the paper): the weights carry the measurement through the sensor
    model itself. Each particle's decoded pose predicts the measurement h(x) (sorted distances
    to the k nearest beacons, the simulator's own function, mepfrnn.geometry.nearest_beacons),
    and its log-weight grows by the Gaussian log-likelihood of the actual measurement,
    ``-|y - h(x_k)|^2 / (2 sigma^2)``, with sigma learned or held (``learn_sensor_sigma``).

    The beacons are the world's, held as a buffer that is not saved: like the head's world
    size, they come from the world the model is built for, so the parameters (mePFRNN's minus
    its weight MLP, plus sigma if learned: 28 768 at the paper's sizes) and the checkpoint do
    not depend on the world. The learned map of PFRNN is not needed: the beacon positions are
    known, exactly as the PF knows them. The gradient reaches the pose head through h(x), so the
    head learns to decode poses that explain the measurements. The fused step has the same
    increment in its "sensor" form (mepfrnn.models.fused.cell_step), tested against this plain one.
    """

    kind: ClassVar[str] = "mepfrnn-s"
    increment_form: ClassVar[Increment] = "sensor"
    Config: ClassVar[type[MePFRNNSConfig]] = MePFRNNSConfig  # type: ignore[assignment]

    config: MePFRNNSConfig

    def __init__(self, config: MePFRNNSConfig, world: World, sim: SimConfig) -> None:
        super().__init__(config, world, sim)
        del self.weight_mlp  # the sensor model replaces it
        beacons = torch.from_numpy(world.beacon_array).float()
        self.register_buffer("beacons", beacons, persistent=False)
        log_sigma = torch.tensor(math.log(config.sensor_sigma))
        if config.learn_sensor_sigma:
            self.log_sigma = nn.Parameter(log_sigma)
        else:  # the same state-dict key either way
            self.register_buffer("log_sigma", log_sigma)

    @property
    def sigma(self) -> torch.Tensor:
        low, high = SENSOR_SIGMA_RANGE
        return self.log_sigma.exp().clamp(low, high)

    def encode_inputs(
        self, inputs: torch.Tensor, context: Any
    ) -> tuple[torch.Tensor, torch.Tensor]:
        ranges = inputs[..., 3:] * self.input_std[3:] + self.input_mean[3:]  # world units
        return self.cell_input(inputs), ranges  # weight input: (B, T, k)

    def increment_weights(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The fused step's sensor form: the beacons, and [width, height, -1 / (2 sigma^2)]."""
        size = self.beacons.new_tensor([self.head.width, self.head.height])
        return self.beacons, torch.cat([size, (-0.5 / self.sigma.square()).view(1)])

    def weight_increment(self, hidden: torch.Tensor, weight_input: torch.Tensor) -> torch.Tensor:
        predicted, _ = nearest_beacons(self.head(hidden)[..., :2], self.beacons, self.num_beacons)
        squared_error = (predicted - weight_input.unsqueeze(1)).square().sum(-1)  # (B, K)
        return squared_error * (-0.5 / self.sigma.square())
