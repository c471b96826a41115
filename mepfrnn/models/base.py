"""What every neural filter shares: the ``NeuralModel`` module contract and the ``NeuralFilter``
wrapper that puts any such model behind the one :class:`~mepfrnn.filters.base.Filter` interface.

A ``NeuralModel`` takes RAW inputs (motions (B, T, 3), measurements (B, T, k)) and standardises
them itself with training-set statistics kept as buffers (``input_mean``, ``input_std``, set by
the trainer with :meth:`NeuralModel.set_normalization`), so a checkpoint carries them. Its
estimates are poses in world units with heading in (-pi, pi]. Particle models decode every
particle's hidden state with the same output head, so the app can draw their latent clouds.
"""

from __future__ import annotations

import contextlib
import functools
from abc import ABC, abstractmethod
from typing import Any, ClassVar, Literal

import torch
from pydantic import BaseModel, ConfigDict
from torch import nn

from mepfrnn.filters.base import Filter, FilterOutput
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World

State = Any  # a model's recurrent state: a tensor or a tuple of tensors, batch-first
Precision = Literal["float32", "bfloat16"]
SMALL_BATCH = 8  # up to this many trajectories: no autocast and no compiled step


@torch.compiler.assume_constant_result  # compiled code takes it as a constant
def bfloat16_pays(device_type: str) -> bool:
    """Whether bfloat16 matmuls are native on ``device_type``: a GPU, or a CPU with AMX or
    AVX-512 BF16. Elsewhere oneDNN emulates them: on a 2-core AVX2 AMD EPYC, a (4500 x 64) @
    (64 x 128) product ran at 1.6 GFLOP/s in bfloat16 against 41 in float32 (one thread), and a
    mePFRNN training step took 18.8 s instead of 2.8 (``benchmarks/bench_models.py``). There a
    model or recipe asking for bfloat16 runs float32 matmuls, which are more precise."""
    return _bfloat16_native(device_type)


@functools.cache  # not called by compiled code directly: dynamo warns on traced caches
def _bfloat16_native(device_type: str) -> bool:
    if device_type != "cpu":
        return True
    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


class ModelConfig(BaseModel):
    """Base of every model's pydantic config (each model subclasses it with its sizes)."""

    model_config = ConfigDict(extra="forbid")


class StepOutput(BaseModel):
    """One step of a model: estimate (B, 3); particles (B, K, 3) and weights (B, K) or None."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    estimate: torch.Tensor
    particles: torch.Tensor | None = None
    weights: torch.Tensor | None = None


class NeuralModel(nn.Module, ABC):
    """A trainable filter as a torch module."""

    kind: ClassVar[str]  # registry name, e.g. "mepfrnn"
    loss_name: ClassVar[str]  # "loss_l" (mePFRNN) or "wmse" (baselines), see mepfrnn.metrics
    world_specific: ClassVar[bool]  # True when the architecture depends on the world's map

    def __init__(self, config: ModelConfig, world: World, sim: SimConfig) -> None:
        super().__init__()
        self.config = config
        self.world_meta = {"name": world.name, "width": world.width, "height": world.height}
        k = sim.num_beacons
        self.register_buffer("input_mean", torch.zeros(3 + k))
        self.register_buffer("input_std", torch.ones(3 + k))
        self.generator: torch.Generator | None = None  # the model's sampling randomness
        # The fused (compiled) step is the default; False runs the plain reference cell.
        self.fused = True
        # "bfloat16": matmuls in bfloat16 (autocast), state, weights and log-weights float32.
        self.precision: Precision = "float32"

    def precision_context(self, batch: int | None = None) -> contextlib.AbstractContextManager:
        """Autocast to bfloat16 matmuls when ``precision`` asks for it, else nothing. A small
        ``batch`` (at most ``SMALL_BATCH`` trajectories, the lab's stream) runs in float32:
        there autocast's casts cost more than its matmuls save; so does every batch where
        bfloat16 is emulated (:func:`bfloat16_pays`)."""
        if self.matmul_precision(batch) == "bfloat16":
            return torch.autocast(self.input_mean.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def matmul_precision(self, batch: int | None = None) -> Precision:
        """The precision the matmuls of a ``batch`` really run in (see ``precision_context``)."""
        if (
            self.precision == "bfloat16"
            and (batch is None or batch > SMALL_BATCH)
            and bfloat16_pays(self.input_mean.device.type)
        ):
            return "bfloat16"
        return "float32"

    @property
    @abstractmethod
    def num_particles(self) -> int:
        """Particles (or ensemble members) per trajectory; 1 without particles."""

    def set_normalization(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.input_mean.copy_(mean)
        self.input_std.copy_(std.clamp_min(1e-6))

    def normalize(self, motion: torch.Tensor, measurement: torch.Tensor) -> torch.Tensor:
        """Standardised [motion, measurement] along the last axis."""
        return (torch.cat([motion, measurement], -1) - self.input_mean) / self.input_std

    @abstractmethod
    def initial_state(self, batch_size: int) -> State:
        """The state before the first step (unknown start: the model's learned/random prior)."""

    @abstractmethod
    def step(
        self, state: State, motion: torch.Tensor, measurement: torch.Tensor
    ) -> tuple[State, StepOutput]:
        """One step on raw motion (B, 3) and measurement (B, k)."""

    def forward(
        self, motions: torch.Tensor, measurements: torch.Tensor, keep_particles: bool = False
    ) -> FilterOutput:
        """Whole sequences (B, T, .) -> estimates (B, T, 3) (and particles/weights)."""
        state = self.initial_state(motions.shape[0])
        estimates, particles, weights = [], [], []
        for t in range(motions.shape[1]):
            state, out = self.step(state, motions[:, t], measurements[:, t])
            estimates.append(out.estimate)
            if keep_particles and out.particles is not None and out.weights is not None:
                particles.append(out.particles)
                weights.append(out.weights)
        return FilterOutput(
            torch.stack(estimates, 1),
            torch.stack(particles, 1) if particles else None,
            torch.stack(weights, 1) if weights else None,
        )


class NeuralFilter(Filter):
    """Any :class:`NeuralModel` behind the Filter interface (evaluation mode, no gradients)."""

    def __init__(
        self,
        model: NeuralModel,
        world: World,
        sim: SimConfig,
        device: torch.device | str = "cpu",
        label: str | None = None,
    ) -> None:
        super().__init__(world, sim, device)
        self.model = model.to(self.device).eval()
        self.kind = model.kind  # type: ignore[misc]  # per-instance kind of the wrapped model
        self.label = label
        self._state: State = None
        self._out: StepOutput | None = None

    @property
    def name(self) -> str:
        return self.label or f"{self.kind} ({self.num_particles})"

    @property
    def num_particles(self) -> int:
        return self.model.num_particles

    @property
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.model.parameters() if p.requires_grad)

    @property
    def parameter_memory_mb(self) -> float:
        return sum(p.numel() * p.element_size() for p in self.model.parameters()) / 2**20

    def _seed(self, seed: int | None) -> None:
        self.model.generator = (
            None if seed is None else torch.Generator(device=self.device).manual_seed(seed)
        )

    @torch.no_grad()
    def reset(
        self, batch_size: int, *, seed: int | None = None, init_pose: torch.Tensor | None = None
    ) -> None:
        # Neural filters learn global localization; a known start is not used by them.
        self._seed(seed)
        self._state = self.model.initial_state(batch_size)
        self._out = None

    @torch.no_grad()
    def step(self, motion: torch.Tensor, measurement: torch.Tensor) -> None:
        self._state, self._out = self.model.step(
            self._state, motion.to(self.device), measurement.to(self.device)
        )

    def estimate(self) -> torch.Tensor:
        if self._out is None:
            raise RuntimeError("estimate() before the first step()")
        return self._out.estimate

    def particles(self) -> torch.Tensor | None:
        return None if self._out is None else self._out.particles

    def weights(self) -> torch.Tensor | None:
        return None if self._out is None else self._out.weights

    @torch.no_grad()
    def run(
        self,
        motions: torch.Tensor,
        measurements: torch.Tensor,
        *,
        keep_particles: bool = False,
        seed: int | None = None,
        init_pose: torch.Tensor | None = None,
    ) -> FilterOutput:
        self._seed(seed)
        return self.model(motions.to(self.device), measurements.to(self.device), keep_particles)
