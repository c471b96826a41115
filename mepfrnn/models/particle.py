"""The particle-filter GRU cell shared by mePFRNN and PFRNN, vectorised over (batch, particle).

Per step, with ``h`` (B, K, H) the particles' hidden states, ``e`` the step's cell input (the
same for every particle of a trajectory) and ``w`` (B, K) the normalised log-weights::

    z, r   = sigmoid(gates([h, e]))                      # one Linear(H + E, 2H)
    mu, S  = proposal([r * h, e])                        # one Linear(H + E, 2H)
    d      = LeakyReLU(BatchNorm_K(mu + softplus(S) * eps)),  eps ~ N(0, 1)
    h'     = (1 - z) * d + z * h
    w'     = w + increment(h', step inputs);  w' -= logsumexp(w')
    soft resampling with q = alpha * exp(w') + (1 - alpha) / K

BatchNorm_K is ``BatchNorm1d(K)`` on (B, K, H): one channel per particle slot, statistics over
batch and hidden units, as both reference implementations do.

Two implementations of a step, chosen by ``model.fused`` (default True):

* the fused step, :func:`mepfrnn.models.fused.cell_step` compiled by ``torch.compile`` into a
  few C++ kernels for forward and backward (one artefact shared by every instance), with the
  noise generated inside the kernel from counter-based keys;
* the plain step, :meth:`ParticleGRU._advance_plain`: op by op with torch's own modules
  (``nn.BatchNorm1d``, ``searchsorted`` resampling), the oracle the fused one is tested against.

Both draw their noise from the same per-step keys (:meth:`ParticleGRU._noise_keys`, from the
model's generator), so with the same weights and seed they agree to float tolerance. Either way
the ``e`` columns of both Linears (and their biases) are applied to all T steps at once before
the time loop, so a step costs two (B*K, H) matmuls, and the head's raw outputs are decoded once
after the loop. ``model.precision = "bfloat16"`` runs the matmuls under bfloat16 autocast.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from typing import Any, ClassVar, NamedTuple

import torch
import torch.nn.functional as F
from pydantic import Field
from torch import nn

from mepfrnn.filters.base import FilterOutput
from mepfrnn.models.base import ModelConfig, NeuralModel, StepOutput
from mepfrnn.models.fused import (
    KEYS_PER_STEP,
    CellOut,
    CellParams,
    Increment,
    cell_function,
    counter_normal,
    counter_uniform,
    stream_function,
)
from mepfrnn.models.layers import PoseHead, pose_mean
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World


class ParticleConfig(ModelConfig):
    """Sizes every particle GRU shares (the papers' values as defaults)."""

    num_particles: int = Field(30, ge=1, le=10_000, description="K, particles")
    hidden: int = Field(64, ge=1, le=4096, description="H, hidden state per particle")
    alpha: float = Field(0.5, ge=0.0, le=1.0, description="soft-resampling mixture alpha")


class ParticleState(NamedTuple):
    """Recurrent state: particles' hidden states, their normalised log-weights, and the model's
    per-batch constant (the encoded map for PFRNN, None for mePFRNN)."""

    hidden: torch.Tensor  # (B, K, H)
    log_weights: torch.Tensor  # (B, K), normalised up to a per-trajectory constant
    context: Any = None


class StepInputs(NamedTuple):
    """What the steps need that does not depend on the particles, one tensor per step (unbound
    along time, so backward stacks their gradients once instead of zero-filling per step)."""

    gates: tuple[torch.Tensor, ...]  # T x (B, 1, 2H): input part of z/r pre-activations + bias
    proposal: tuple[torch.Tensor, ...]  # T x (B, 1, 2H): input part of mu/Sigma + bias
    weight: tuple[torch.Tensor, ...]  # T x (B, ...): the weight model's per-step input


class _Weights(NamedTuple):
    """Per-sequence constants of the cell: the hidden-state columns of the two fused Linears
    and, in eval mode, BatchNorm_K folded into a per-particle scale and shift."""

    gates: torch.Tensor  # (2H, H)
    proposal: torch.Tensor  # (2H, H)
    norm: tuple[torch.Tensor, torch.Tensor] | None  # (K, 1) scale, shift; None in training


class ParticleGRU(NeuralModel):
    """Base of the particle models: the cell above; subclasses define the cell input ``e`` and
    the weight increment."""

    config: ParticleConfig
    increment_form: ClassVar[Increment] = "constant"

    def __init__(self, config: ParticleConfig, world: World, sim: SimConfig, input_size: int):
        super().__init__(config, world, sim)
        hidden, particles = config.hidden, config.num_particles
        self.hidden_size = hidden
        self.input_size = input_size
        self.alpha = config.alpha
        self.gates = nn.Linear(hidden + input_size, 2 * hidden)
        self.proposal = nn.Linear(hidden + input_size, 2 * hidden)
        self.batch_norm = nn.BatchNorm1d(particles)
        self.head = PoseHead(hidden, world.width, world.height)
        self.register_buffer("uniform", torch.tensor(1.0 / particles), persistent=False)

    # --- what subclasses define ------------------------------------------------------------

    @abstractmethod
    def encode_inputs(
        self, inputs: torch.Tensor, context: Any
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Standardised inputs (B, T, 3 + k) -> cell input e (B, T, E) and the weight model's
        per-step input (B, T, ...)."""

    @abstractmethod
    def weight_increment(self, hidden: torch.Tensor, weight_input: torch.Tensor) -> torch.Tensor:
        """Log-weight increment (B, K) or (B, 1) from the new hidden states (B, K, H) and one
        step's weight input (B, ...)."""

    def increment_weights(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The weight model's particle-dependent layers for the fused step, in the form named
        by ``increment_form``: none ("constant"), the hidden columns of one Linear ("linear"),
        or the first layer's hidden columns and the last layer ("mlp")."""
        return None, None

    def make_context(self) -> Any:
        """The per-batch constant carried in the state (None unless overridden)."""
        return None

    # --- the contract ----------------------------------------------------------------------

    @property
    def num_particles(self) -> int:
        return self.config.num_particles

    def _device(self) -> torch.device:
        return self.gates.weight.device

    def initial_state(self, batch_size: int) -> ParticleState:
        """Hidden states uniform in [0, 1) (as both references), equal weights."""
        particles, device = self.config.num_particles, self._device()
        hidden = torch.rand(
            batch_size, particles, self.hidden_size, generator=self.generator, device=device
        )
        log_weights = torch.full((batch_size, particles), -math.log(particles), device=device)
        return ParticleState(hidden, log_weights, self.make_context())

    def prepare(
        self, motions: torch.Tensor, measurements: torch.Tensor, context: Any
    ) -> StepInputs:
        """Everything of (B, T, .) inputs that is the same for all particles, for all steps.

        Time goes first in memory, so each step's slice has strides that do not depend on T:
        the compiled step, which is specialised on strides, then serves every sequence length
        (the curriculum's growing ones, the lab's single steps) without recompiling."""
        cell, weight = self.encode_inputs(self.normalize(motions, measurements), context)
        h = self.hidden_size
        input_weight = torch.cat([self.gates.weight[:, h:], self.proposal.weight[:, h:]])
        bias = torch.cat([self.gates.bias, self.proposal.bias])
        projected = F.linear(cell.transpose(0, 1), input_weight, bias).unsqueeze(2)  # (T,B,1,4H)
        gates, proposal = projected.chunk(2, -1)
        weight = weight.transpose(0, 1).contiguous()
        return StepInputs(gates.unbind(0), proposal.unbind(0), weight.unbind(0))

    def _hidden_weights(self) -> _Weights:
        h, bn = self.hidden_size, self.batch_norm
        norm = None
        if not self.training:
            scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
            norm = (scale[:, None], (bn.bias - bn.running_mean * scale)[:, None])
        return _Weights(self.gates.weight[:, :h], self.proposal.weight[:, :h], norm)

    def _cell_params(self) -> CellParams:
        """The fused step's per-sequence tensors (BatchNorm folded in eval mode)."""
        h, bn = self.hidden_size, self.batch_norm
        if self.training:
            norm_a, norm_b = bn.weight, bn.bias
        else:
            norm_a = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
            norm_b = bn.bias - bn.running_mean * norm_a
        first, second = self.increment_weights()
        return CellParams(
            self.gates.weight[:, :h],
            self.proposal.weight[:, :h],
            norm_a,
            norm_b,
            bn.running_mean,
            bn.running_var,
            first,
            second,
            self.head.linear.weight,
            self.head.linear.bias,
        )

    def _noise_keys(self, steps: int) -> torch.Tensor:
        """The counter-based noise keys of ``steps`` steps, (T, 3) int32, from the generator."""
        return torch.randint(
            0,
            2**31 - 1,
            (steps, KEYS_PER_STEP),
            generator=self.generator,
            device=self._device(),
            dtype=torch.int32,
        )

    def _advance_plain(
        self,
        state: ParticleState,
        inputs: StepInputs,
        t: int,
        w: _Weights,
        keys: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Step t of the cell and the soft resampling, unfused, op by op with torch's own
        modules: the reference the fused step is tested against (and the path with
        ``fused = False``). Returns the new hidden (B, K, H) and log-weights."""
        h = state.hidden
        batch, particles, size = h.shape
        normal = counter_normal(keys, (batch, particles, size))
        uniform = counter_uniform(keys, (batch, particles))
        z, r = torch.sigmoid(F.linear(h, w.gates) + inputs.gates[t]).chunk(2, -1)
        mu, sigma = (F.linear(r * h, w.proposal) + inputs.proposal[t]).chunk(2, -1)
        proposal = torch.addcmul(mu, F.softplus(sigma), normal)
        if w.norm is None:
            normalised = self.batch_norm(proposal)  # batch statistics, running stats updated
        else:
            normalised = torch.addcmul(w.norm[1], proposal, w.norm[0])  # running statistics
        new = torch.lerp(F.leaky_relu(normalised), h, z)  # (1 - z) * d + z * h
        logits = state.log_weights + self.weight_increment(new, inputs.weight[t])
        return self._soft_resample(new, logits, uniform)

    def _soft_resample(
        self, hidden: torch.Tensor, logits: torch.Tensor, uniform: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalise the log-weights, draw K particles per trajectory from
        q = alpha w + (1 - alpha) / K (inverse CDF of the given uniforms, one searchsorted for
        all B*K draws) and reweight them by w / q (differentiable in w). The returned
        log-weights are normalised only up to a per-trajectory constant: every use (the next
        step's softmax, the outputs' log_softmax) is invariant to it."""
        batch, particles, size = hidden.shape
        weights = torch.softmax(logits, -1)
        q = torch.lerp(weights, self.uniform, 1.0 - self.alpha)  # alpha w + (1 - alpha) / K
        cdf = torch.cumsum(q.detach(), -1)
        target = (uniform * cdf[:, -1:]).contiguous()
        index = torch.searchsorted(cdf, target, right=True).clamp_max(particles - 1)
        flat = (index + self._offsets(batch, particles, index.device)).view(-1)
        hidden = hidden.reshape(batch * particles, size).index_select(0, flat)
        # log(w / q), finite even where w underflows
        log_ratio = torch.log_softmax(logits, -1) - q.log()
        log_ratio = log_ratio.reshape(-1).index_select(0, flat).view(batch, particles)
        return hidden.view(batch, particles, size), log_ratio

    def _offsets(self, batch: int, particles: int, device: torch.device) -> torch.Tensor:
        cached = getattr(self, "_offset_cache", None)
        if cached is None or cached.shape[0] != batch or cached.device != device:
            cached = torch.arange(batch, device=device).unsqueeze(1) * particles
            self._offset_cache = cached
        return cached

    def _fused_args(
        self,
        state: ParticleState,
        inputs: StepInputs,
        t: int,
        params: CellParams,
        keys: torch.Tensor,
    ) -> tuple[object, ...]:
        return (
            state.hidden,
            state.log_weights,
            inputs.gates[t],
            inputs.proposal[t],
            inputs.weight[t],
            keys,
            params,
            self.alpha,
            self.increment_form,
            self.training,
        )

    def _keep_running_stats(self, out: CellOut) -> None:
        """BatchNorm's running statistics after a fused training step (the module's job in
        the plain cell)."""
        if self.training:
            bn = self.batch_norm
            with torch.no_grad():
                bn.running_mean.copy_(out.running_mean)
                bn.running_var.copy_(out.running_var)
                bn.num_batches_tracked.add_(1)

    def stream_args(
        self,
        hidden: torch.Tensor,
        log_weights: torch.Tensor,
        context: Any,
        motion: torch.Tensor,
        measurement: torch.Tensor,
        keys: torch.Tensor,
    ) -> tuple[object, ...]:
        """:func:`cell_step`'s arguments for one streaming step (inside the compiled stream)."""
        with self.precision_context(hidden.shape[0]):
            inputs = self.prepare(motion[:, None], measurement[:, None], context)
            state = ParticleState(hidden, log_weights, context)
            return self._fused_args(state, inputs, 0, self._cell_params(), keys)

    def step(
        self, state: ParticleState, motion: torch.Tensor, measurement: torch.Tensor
    ) -> tuple[ParticleState, StepOutput]:
        keys = self._noise_keys(1)[0]
        if self.fused:
            # contiguous: the compiled stream is specialised on strides, and the lab passes
            # slices of whole trajectories
            args = (state.hidden, state.log_weights, state.context)
            args += (motion.contiguous(), measurement.contiguous(), keys)
            out, outputs = stream_function(self, args)(self, *args)
            self._keep_running_stats(out)
            particles, log_weights, weights, estimate = outputs
            hidden = out.hidden
        else:
            inputs = self.prepare(motion[:, None], measurement[:, None], state.context)
            hidden, log_weights = self._advance_plain(
                state, inputs, 0, self._hidden_weights(), keys
            )
            particles = self.head(hidden)
            log_weights = torch.log_softmax(log_weights, -1)
            weights = log_weights.exp()
            estimate = pose_mean(particles, weights)
        return ParticleState(hidden, log_weights, state.context), StepOutput(
            estimate=estimate, particles=particles, weights=weights
        )

    def forward(
        self, motions: torch.Tensor, measurements: torch.Tensor, keep_particles: bool = False
    ) -> FilterOutput:
        state = self.initial_state(motions.shape[0])
        raws, log_weights = [], []
        with self.precision_context(motions.shape[0]):
            inputs = self.prepare(motions, measurements, state.context)
            keys = self._noise_keys(motions.shape[1]).unbind(0)
            if self.fused:
                params, cell = self._cell_params(), cell_function(motions.shape[0])
                for t in range(motions.shape[1]):
                    out = cell(*self._fused_args(state, inputs, t, params, keys[t]))
                    self._keep_running_stats(out)
                    state = ParticleState(out.hidden, out.log_weights, state.context)
                    raws.append(out.raw)
                    log_weights.append(out.log_weights)
            else:
                weights = self._hidden_weights()
                head = self.head.linear
                for t in range(motions.shape[1]):
                    hidden, logw = self._advance_plain(state, inputs, t, weights, keys[t])
                    state = ParticleState(hidden, logw, state.context)
                    raws.append(F.linear(hidden, head.weight, head.bias))
                    log_weights.append(logw)
        particles = self.head.decode(torch.stack(raws, 1).float())  # (B, T, K, 3)
        normalised = torch.softmax(torch.stack(log_weights, 1).float(), -1)  # (B, T, K)
        estimates = pose_mean(particles, normalised)
        if not keep_particles:
            return FilterOutput(estimates)
        return FilterOutput(estimates, particles, normalised)
