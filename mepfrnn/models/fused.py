"""The fused particle-GRU step: one free function that ``torch.compile`` turns into a few C++
kernels (forward and backward), shared by every particle model and every model instance.

Why a free function: compiling a bound method guards on the module instance, so every new model
(each lab tab, each evaluated checkpoint) would compile again and soon hit dynamo's recompile
limit. Here the graph depends only on tensor shapes and dtypes and on three static choices (the
weight-increment form, training or eval BatchNorm, whether the head runs), so one compiled
artefact serves every instance (the streaming step takes the model as an argument, whose
parameters dynamo lifts into graph inputs: the same holds per configuration and world);
inductor's on-disk cache (``TORCHINDUCTOR_CACHE_DIR``, default under the system temp folder)
makes later processes skip most of the compile.

Randomness is counter-based: each step gets three random 31-bit keys from the model's
generator, and every noise value is a hash of (key, element index) (:func:`counter_uniform`,
:func:`counter_normal`), computed inside the fused kernel. Why: on this machine torch's
mt19937 ``randn`` costs about 4 ns per value, more than the whole fused cell, while the hash
fuses into the kernel that uses the noise. The plain cell
(:meth:`mepfrnn.models.particle.ParticleGRU._advance_plain`, the test oracle) calls the same
functions eagerly, so given the same keys both see the same noise. Resampling is multinomial
by inverse CDF: ancestor = number of cumulative probabilities at or below ``u * total``; the
oracle uses ``torch.searchsorted`` for the same draw.
"""

from __future__ import annotations

import concurrent.futures.thread
import math
import os
import threading
import time
import warnings
import weakref
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from typing import Any, Literal, NamedTuple, Protocol

import torch
import torch.nn.functional as F
from torch import nn

from mepfrnn.geometry import nearest_beacons
from mepfrnn.models.base import SMALL_BATCH
from mepfrnn.models.layers import decode_pose, pose_mean

Increment = Literal["constant", "linear", "mlp", "sensor"]
BN_EPS = 1e-5
BN_MOMENTUM = 0.1


KEYS_PER_STEP = 3  # multiplier, proposal-noise offset, resampling offset


def _mix32(v: torch.Tensor) -> torch.Tensor:
    """The "lowbias32" integer hash (Wellons) on int32, wrapping multiplies; the shifts are
    masked to act as logical (unsigned) shifts."""
    v = v ^ ((v >> 16) & 0xFFFF)
    v = v * 0x7FEB352D
    v = v ^ ((v >> 15) & 0x1FFFF)
    v = v * -0x7B935975  # 0x846CA68B as a signed 32-bit value
    return v ^ ((v >> 16) & 0xFFFF)


def counter_bits(keys: torch.Tensor, offset: torch.Tensor, count: int) -> torch.Tensor:
    """``count`` pseudo-random 32-bit words (int32) for element indices 0..count-1: the hash of
    ``index * odd multiplier + offset``, a bijection of the index for every key."""
    index = torch.arange(count, device=keys.device, dtype=torch.int32)
    return _mix32(index * (keys[0] | 1) + offset)


def counter_uniform(keys: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    """Uniforms in [0, 1) of ``shape`` (24-bit resolution) from a step's keys."""
    bits = counter_bits(keys, keys[2], math.prod(shape))
    return (((bits >> 8) & 0xFFFFFF).float() * (1.0 / 2**24)).view(shape)


def counter_normal(keys: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    """Standard normals of ``shape`` from a step's keys: Box-Muller on the two 16-bit halves of
    one hash (tails cut at 4.8 sigma, which a learned proposal never misses)."""
    bits = counter_bits(keys, keys[1], math.prod(shape))
    high = ((bits >> 16) & 0xFFFF).float()
    low = (bits & 0xFFFF).float()
    radius = high.add(0.5).mul(1.0 / 2**16).log().mul(-2.0).sqrt()
    return (radius * torch.cos(low * (2.0 * math.pi / 2**16))).view(shape)


class CellParams(NamedTuple):
    """The per-sequence tensors of the cell (see :func:`cell_step`)."""

    gates: torch.Tensor  # (2H, H) hidden columns of the z/r Linear
    proposal: torch.Tensor  # (2H, H) hidden columns of the mu/Sigma Linear
    norm_a: torch.Tensor  # (K,) BatchNorm weight (training) or folded scale (eval)
    norm_b: torch.Tensor  # (K,) BatchNorm bias (training) or folded shift (eval)
    running_mean: torch.Tensor  # (K,) BatchNorm running mean (training: updated functionally)
    running_var: torch.Tensor  # (K,)
    # linear/mlp: the hidden columns of the weight model's first layer; sensor: the beacons
    increment_1: torch.Tensor | None
    # mlp: the weight MLP's last layer; sensor: [width, height, -1 / (2 sigma^2)]
    increment_2: torch.Tensor | None
    head_weight: torch.Tensor  # (3, H)
    head_bias: torch.Tensor  # (3,)


class CellOut(NamedTuple):
    hidden: torch.Tensor  # (B, K, H) after resampling
    log_weights: torch.Tensor  # (B, K), normalised up to a per-trajectory constant
    raw: torch.Tensor  # (B, K, 3) head outputs of the resampled particles
    running_mean: torch.Tensor  # (K,) updated (training) or unchanged (eval)
    running_var: torch.Tensor


def cell_step(
    hidden: torch.Tensor,
    log_weights: torch.Tensor,
    gates_in: torch.Tensor,
    proposal_in: torch.Tensor,
    weight_in: torch.Tensor,
    keys: torch.Tensor,
    p: CellParams,
    alpha: float,
    increment: Increment,
    training: bool,
) -> CellOut:
    """One step of the particle GRU cell and its soft resampling, written for fusion.

    Under bfloat16 autocast only the matmuls run in bfloat16: each product is cast back at
    once (the cast fuses into the next kernel), so state and log-weights stay float32.

    ``gates_in``/``proposal_in`` (B, 1, 2H) are the input parts of the two Linears (bias
    included), ``weight_in`` the weight model's per-step input, ``keys`` (3,) int32 the step's
    noise keys. Training BatchNorm uses the batch statistics over
    (B, H) per particle slot and returns the updated running statistics (momentum 0.1, unbiased
    variance, as ``nn.BatchNorm1d``); eval mode applies ``norm_a * x + norm_b``.
    """
    batch, particles, size = hidden.shape
    z, r = torch.sigmoid(F.linear(hidden, p.gates).float() + gates_in).chunk(2, -1)
    mu, sigma = (F.linear(r * hidden, p.proposal).float() + proposal_in).chunk(2, -1)
    proposal = mu + F.softplus(sigma) * counter_normal(keys, mu.shape)
    running_mean, running_var = p.running_mean, p.running_var
    if training:
        # Two-stage reductions (over H, then over B) vectorise on the contiguous axis.
        mean = proposal.mean(2, keepdim=True).mean(0, keepdim=True)  # (1, K, 1)
        centred = proposal - mean
        var = (centred * centred).mean(2, keepdim=True).mean(0, keepdim=True)
        normalised = centred * torch.rsqrt(var + BN_EPS) * p.norm_a[:, None] + p.norm_b[:, None]
        count = batch * size
        unbiased = var.detach().view(-1) * (count / max(count - 1, 1))
        running_mean = torch.lerp(running_mean, mean.detach().view(-1), BN_MOMENTUM)
        running_var = torch.lerp(running_var, unbiased, BN_MOMENTUM)
    else:
        normalised = proposal * p.norm_a[:, None] + p.norm_b[:, None]
    new = torch.lerp(F.leaky_relu(normalised), hidden, z)  # (1 - z) * d + z * h
    if increment == "constant":
        logits = log_weights + weight_in  # (B, 1)
    elif increment == "linear":
        assert p.increment_1 is not None
        logits = log_weights + F.linear(new, p.increment_1).float().squeeze(-1) + weight_in
    elif increment == "mlp":
        assert p.increment_1 is not None and p.increment_2 is not None
        pre = F.linear(new, p.increment_1).float() + weight_in.unsqueeze(1)
        out = F.linear(F.leaky_relu(pre, 0.1), p.increment_2).float()
        logits = log_weights + out.squeeze(-1).square()
    else:  # "sensor": the range likelihood of each particle's decoded pose (mepfrnn-s)
        assert p.increment_1 is not None and p.increment_2 is not None
        # increment_1: the beacons (M, 2); increment_2: [width, height, -1 / (2 sigma^2)]
        raw_new = F.linear(new, p.head_weight, p.head_bias).float()
        xy = torch.sigmoid(raw_new[..., :2]) * p.increment_2[:2]  # decode_pose's x, y
        predicted, _ = nearest_beacons(xy, p.increment_1, weight_in.shape[-1])
        error = (predicted - weight_in.unsqueeze(1)).square().sum(-1)  # (B, K)
        logits = log_weights + error * p.increment_2[2]
    # Soft resampling: q = alpha w + (1 - alpha) / K, ancestors by inverse CDF of q.
    log_w = torch.log_softmax(logits, -1)
    q = alpha * log_w.exp() + (1.0 - alpha) / particles
    cdf = torch.cumsum(q.detach(), -1)
    target = counter_uniform(keys, (batch, particles)) * cdf[:, -1:]
    index = (cdf.unsqueeze(1) <= target.unsqueeze(2)).sum(-1).clamp_max(particles - 1)
    resampled = new.gather(1, index.unsqueeze(-1).expand(batch, particles, size))
    log_ratio = (log_w - q.log()).gather(1, index)  # log(w / q), finite where w underflows
    raw = F.linear(resampled, p.head_weight, p.head_bias).float()
    return CellOut(resampled, log_ratio, raw, running_mean, running_var)


def step_outputs(
    raw: torch.Tensor, log_weights: torch.Tensor, width: float, height: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Head outputs (B, K, 3) and log-weights -> particles, normalised log-weights, weights and
    the weighted mean pose (the streaming step's outputs, fused with the cell's)."""
    particles = decode_pose(raw, width, height)
    normalised = torch.log_softmax(log_weights, -1)
    weights = normalised.exp()
    return particles, normalised, weights, pose_mean(particles, weights)


class StreamModel(Protocol):
    """What :func:`stream_step` needs of a particle model (``ParticleGRU``)."""

    head: Any  # PoseHead: its width and height decode the raw outputs

    def stream_args(self, *args: Any) -> tuple[Any, ...]:
        """(hidden, log-weights, context, motion, measurement, keys) -> cell_step's arguments."""
        ...


def stream_step(
    model: StreamModel, *args: Any
) -> tuple[CellOut, tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]:
    """One whole streaming step as one graph: the inputs' preparation (normalisation, the
    embeddings, the input columns of the two Linears), :func:`cell_step` and
    :func:`step_outputs`. The lab steps one trajectory at a time, where each eager torch op
    costs microseconds of dispatch and the step is about 190 of them; compiled, the step pays
    one call's fixed overhead. The model is an argument (its parameters become graph inputs),
    so instances of one configuration on one world share the compiled graph."""
    out = cell_step(*model.stream_args(*args))
    return out, step_outputs(out.raw, out.log_weights, model.head.width, model.head.height)


def compile_enabled() -> bool:
    """Fusion is on unless ``MEPFRNN_COMPILE=0`` (then the fused code runs eagerly)."""
    return os.environ.get("MEPFRNN_COMPILE", "1") != "0"


_COMPILED: dict[str, Callable] = {}
_BROKEN: list[str] = []  # why compiling failed on this machine, once known


def compiled(name: str) -> Callable:
    """The compiled version of ``cell_step`` or ``stream_step`` (built on first use). Where
    the compiler cannot run (no C++ compiler, an unsupported platform) the first call warns
    once and every call runs the same function eagerly."""
    if name not in _COMPILED:
        import torch._dynamo

        # Batch sizes differ (training, the tail batch, validation, the lab's batch 1) and so
        # do precisions and modes: room for all of them before dynamo gives up on a frame.
        torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit, 64)
        function = {"cell_step": cell_step, "stream_step": stream_step}[name]
        # The stream's graph is small and called once per step: a C++ wrapper around its
        # kernels halves the fixed cost of a call (Python's wrapper allocates and checks every
        # buffer). Training's graph keeps the Python wrapper, which autograd runs through.
        options = {"cpp_wrapper": True} if name == "stream_step" else None
        fast = torch.compile(function, dynamic=False, options=options)

        def call(*args: object, **kwargs: object) -> object:
            if _BROKEN:
                return function(*args, **kwargs)
            try:
                return fast(*args, **kwargs)
            except torch._dynamo.exc.BackendCompilerFailed as error:
                _BROKEN.append(str(error).splitlines()[0])
                warnings.warn(
                    f"torch.compile failed ({_BROKEN[0]}); the neural filters run unfused",
                    stacklevel=2,
                )
                return function(*args, **kwargs)

        _COMPILED[name] = call
    return _COMPILED[name]


# Up to this many trajectories ``forward`` runs the fused cell uncompiled: at batch 1 a compiled
# call's fixed cost (guards, wrapper: about 0.1-0.2 ms per step) eats most of what fusion saves
# there, while the first call of each new graph compiles for 10-20 s. The streaming step, whose
# one graph holds the whole step, compiles such batches in the background instead
# (:func:`stream_function`). From about this size up compiling at the first call pays.
EAGER_BATCH = SMALL_BATCH


def use_compiled(batch: int) -> bool:
    return compile_enabled() and batch > EAGER_BATCH


def cell_function(batch: int) -> Callable[..., CellOut]:
    """The fused step for a batch of ``batch`` trajectories (compiled unless small)."""
    return compiled("cell_step") if use_compiled(batch) else cell_step


def stream_function(model: nn.Module, args: tuple[Any, ...]) -> Callable:
    """:func:`stream_step`, compiled or not, for ``args`` (its arguments after ``model``).

    Batches above ``EAGER_BATCH`` compile at the first call, like :func:`cell_function`. Small
    ones (the lab's single trajectory) would pause the caller for the compile (10-30 s cold,
    2-4 s from inductor's disk cache), so they run eagerly while a background thread
    compiles the graph for this model and these shapes (:func:`warm_up`); once that is done the
    compiled step takes over. The two agree to float tolerance, not bit for bit, so a seeded
    run that crosses the switch differs from one that does not in the last digits."""
    if not compile_enabled():
        return stream_step
    batch = args[0].shape[0]
    if batch > EAGER_BATCH or warm_up(model, args):
        return compiled("stream_step")
    return stream_step


#: Queue the compile at a model's second small-batch step: the lab draws a new tab's first step
#: before its page shows, and a compile beside it would slow that down.
WARM_AFTER_STEPS = 2
#: Per model and shapes: the steps streamed so far, then the compile's future.
_WARMUPS: weakref.WeakKeyDictionary[nn.Module, dict[tuple, int | Future]] = (
    weakref.WeakKeyDictionary()
)
_WARMUP_LOCK = threading.Lock()
#: One worker thread. Not a daemon: the interpreter would kill a daemon inside the compiler's
#: C++ code at exit, which aborts the process ("terminate called without an active
#: exception"); an executor's worker finishes the compile in progress at exit and drops the
#: queued ones.
_WORKER: list[ThreadPoolExecutor] = []


def warm_up(model: nn.Module, args: tuple[Any, ...]) -> bool:
    """Whether the compiled stream is ready for ``model`` and the shapes of ``args``; if it is
    not and nobody asked yet (from the ``WARM_AFTER_STEPS``-th step on), queue its compile for
    the one background thread (one graph at a time, so compiling takes at most one core), which
    calls it on copies of ``args`` with zero noise keys: the model's generator and state are
    left alone."""
    key = (
        tuple(tuple(a.shape) if isinstance(a, torch.Tensor) else None for a in args),
        model.training,
        torch.is_grad_enabled(),
    )
    with _WARMUP_LOCK:
        futures = _WARMUPS.setdefault(model, {})
        future = futures.get(key)
        if not isinstance(future, Future):
            steps = (future or 0) + 1
            if steps < WARM_AFTER_STEPS:
                futures[key] = steps
                return False
            if not _WORKER:
                _WORKER.append(ThreadPoolExecutor(1, thread_name_prefix="mepfrnn-compile"))
            copies = tuple(a.clone() if isinstance(a, torch.Tensor) else a for a in args)
            copies = (*copies[:-1], torch.zeros_like(args[-1]))
            futures[key] = _WORKER[0].submit(_compile_stream, model, copies, key[2])
            return False
    return future.done() and future.exception() is None


def _compile_stream(model: nn.Module, args: tuple[Any, ...], grad: bool) -> float:
    """On the worker: compile (or load from inductor's disk cache) the stream graph by calling
    it once; the seconds taken."""
    start = time.perf_counter()
    try:
        with torch.set_grad_enabled(grad):  # grad mode is per thread: the caller's here too
            compiled("stream_step")(model, *args)
    except Exception as error:  # the eager step goes on; say why once per graph
        # Unless the interpreter's exit cut it short (concurrent.futures marks its start).
        if not getattr(concurrent.futures.thread, "_shutdown", False):
            reason = str(error).splitlines()[0] if str(error) else type(error).__name__
            warnings.warn(f"compiling the stream failed ({reason}); it runs eagerly", stacklevel=1)
        raise
    return time.perf_counter() - start


def _compiles() -> list[Future]:
    """Every background compile asked for so far, done or not."""
    with _WARMUP_LOCK:
        return [f for fs in _WARMUPS.values() for f in fs.values() if isinstance(f, Future)]


def compiling() -> bool:
    """Whether a background compile is running or queued (an exit now waits for the one that
    runs)."""
    return any(not future.done() for future in _compiles())


def wait_for_warmups(timeout: float | None = None) -> float:
    """Block until every background compile asked for so far is done (benchmarks and tests
    time the compiled stream, not the eager one it starts as); the seconds waited."""
    start = time.perf_counter()
    futures_wait(_compiles(), timeout)
    return time.perf_counter() - start
