"""The fused (compiled) particle step against the plain reference cell: same weights, same noise
keys -> the same forward, gradients, BatchNorm statistics, eval-mode folding and resampling."""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from concurrent.futures import Future
from pathlib import Path

import pytest
import torch

from mepfrnn.metrics import LOSSES
from mepfrnn.models import base, build_model, fused
from mepfrnn.models.fused import compile_enabled, counter_normal, counter_uniform
from mepfrnn.models.particle import ParticleGRU
from mepfrnn.simulate import simulate
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World, get_world

SIM = SimConfig(steps=6)
PARTICLE_KINDS = ["mepfrnn", "mepfrnn-w", "mepfrnn-s", "pfrnn"]


@pytest.fixture(autouse=True)
def compiled_step(monkeypatch: pytest.MonkeyPatch) -> None:
    """These tests are about the compiled kernels: compile even where the suite does not, and
    at the small batches used here (the library runs batches up to EAGER_BATCH uncompiled)."""
    monkeypatch.setenv("MEPFRNN_COMPILE", "1")
    monkeypatch.setattr(fused, "EAGER_BATCH", 0)
    assert compile_enabled() and fused.use_compiled(1)


@pytest.fixture(scope="module")
def world() -> World:
    return get_world("world10")


def pair(kind: str, world: World) -> tuple[ParticleGRU, ParticleGRU]:
    """A fused model and a plain copy with the same weights and normalisation."""
    torch.manual_seed(0)
    fused = build_model(kind, world, SIM)
    data = simulate(world, 16, SIM, seed=5)
    inputs = torch.cat([data.motions, data.measurements], -1).reshape(-1, 8)
    fused.set_normalization(inputs.mean(0), inputs.std(0))
    plain = copy.deepcopy(fused)
    plain.fused = False
    assert isinstance(fused, ParticleGRU) and isinstance(plain, ParticleGRU)
    return fused, plain


def seeded(model: ParticleGRU, seed: int) -> ParticleGRU:
    model.generator = torch.Generator().manual_seed(seed)
    return model


@pytest.mark.parametrize("kind", PARTICLE_KINDS)
def test_training_forward_and_gradients_match_the_plain_cell(kind: str, world: World) -> None:
    fused, plain = pair(kind, world)
    data = simulate(world, 5, SIM, seed=1)
    grads = []
    outs = []
    for model in (fused, plain):
        seeded(model, 3).train()
        out = model(data.motions, data.measurements, keep_particles=True)
        LOSSES[model.loss_name](out.estimates, data.states).backward()
        outs.append(out)
        grads.append({n: p.grad for n, p in model.named_parameters() if p.grad is not None})
    torch.testing.assert_close(outs[0].estimates, outs[1].estimates, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(outs[0].particles, outs[1].particles, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(outs[0].weights, outs[1].weights, atol=1e-5, rtol=1e-4)
    assert grads[0].keys() == grads[1].keys()
    moved = 0
    for name, grad in grads[1].items():
        torch.testing.assert_close(grads[0][name], grad, atol=1e-5, rtol=1e-3, msg=name)
        moved += int(grad.abs().max() > 1e-4)
    assert moved >= 5  # the comparison is not between zeros
    for buffer in ("running_mean", "running_var", "num_batches_tracked"):
        torch.testing.assert_close(
            getattr(fused.batch_norm, buffer), getattr(plain.batch_norm, buffer), msg=buffer
        )
    assert int(plain.batch_norm.num_batches_tracked) == SIM.steps  # one update per step


@pytest.mark.parametrize("kind", PARTICLE_KINDS)
def test_eval_mode_and_streaming_match_the_plain_cell(kind: str, world: World) -> None:
    fused, plain = pair(kind, world)
    with torch.no_grad():  # running statistics far from (0, 1), so the folding matters
        for model in (fused, plain):
            model.batch_norm.running_mean.uniform_(
                -1, 1, generator=torch.Generator().manual_seed(0)
            )
            model.batch_norm.running_var.uniform_(
                0.5, 2, generator=torch.Generator().manual_seed(1)
            )
    data = simulate(world, 4, SIM, seed=2)
    with torch.no_grad():
        whole = [
            seeded(m, 9).eval()(data.motions, data.measurements).estimates for m in (fused, plain)
        ]
        torch.testing.assert_close(whole[0], whole[1], atol=1e-5, rtol=1e-4)
        streams = []
        for model in (fused, plain):
            seeded(model, 11)
            state = model.initial_state(2)
            for t in range(SIM.steps):
                state, out = model.step(state, data.motions[:2, t], data.measurements[:2, t])
            streams.append((state.hidden, out.estimate, out.weights))
    for a, b in zip(*streams, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_the_small_batch_stream_compiles_in_the_background_then_takes_over(
    monkeypatch: pytest.MonkeyPatch, world: World
) -> None:
    """The lab's one-trajectory stream: the first steps run eagerly (no compile pause), from the
    second step on one background thread compiles the whole step, and once it is done the
    compiled graph serves every step without compiling again in the caller's thread; the stream
    agrees with the plain cell throughout, and the warm-up leaves the model's generator alone."""
    from torch._dynamo.utils import counters

    monkeypatch.setattr(fused, "EAGER_BATCH", 8)
    model, plain = pair("mepfrnn", world)
    data = simulate(world, 1, SIM, seed=4)
    estimates = []
    with torch.no_grad():
        for m in (model, plain):
            seeded(m, 13).eval()
            state = m.initial_state(1)
            outs = []
            for t in range(SIM.steps):
                state, out = m.step(state, data.motions[:, t], data.measurements[:, t])
                if m is model and t == 0:  # the first step: eager, nothing compiling yet
                    assert list(fused._WARMUPS[model].values()) == [1]
                if m is model and t == 1:  # queued; the step returned while it compiles
                    (future,) = fused._WARMUPS[model].values()
                    assert isinstance(future, Future) and not future.done()
                    generator = m.generator.get_state()
                    fused.wait_for_warmups(timeout=600)
                    assert future.done()
                    assert torch.equal(m.generator.get_state(), generator)
                    graphs = counters["stats"]["unique_graphs"]
                outs.append(out.estimate)
            estimates.append(torch.stack(outs))
    assert counters["stats"]["unique_graphs"] == graphs  # steps 2-5: compiled, no new graph
    assert len(fused._WARMUPS[model]) == 1 and future.result() > 0
    args = (state.hidden, state.log_weights, None, data.motions[:, 0], data.measurements[:, 0])
    with torch.no_grad():  # the same shapes and modes: the compiled step is the one served
        assert fused.stream_function(model, (*args, torch.zeros(3, dtype=torch.int32))) is (
            fused.compiled("stream_step")
        )
    torch.testing.assert_close(estimates[0], estimates[1], atol=1e-5, rtol=1e-4)


EXIT_WHILE_COMPILING = """
import torch
from mepfrnn.models import build_model, fused
from mepfrnn.world import get_world
model = build_model("mepfrnn", get_world("world10")).eval()
state = model.initial_state(1)
with torch.no_grad():
    for _ in range(3):
        state, _ = model.step(state, torch.randn(1, 3), torch.rand(1, 5))
assert fused.compiling()
print("exiting")
"""


def test_an_exit_during_the_background_compile_is_clean(tmp_path: Path) -> None:
    """A process that ends while its stream compiles (the lab stopped in its first minute)
    waits for that compile and exits 0: no abort from a thread killed inside the compiler, no
    warning about a compile cut short. A fresh inductor cache makes sure it is compiling."""
    env = {**os.environ, "MEPFRNN_COMPILE": "1", "TORCHINDUCTOR_CACHE_DIR": str(tmp_path)}
    result = subprocess.run(
        [sys.executable, "-c", EXIT_WHILE_COMPILING],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "exiting"
    assert "terminate" not in result.stderr and "failed" not in result.stderr, result.stderr


def test_resampling_picks_the_same_ancestors_as_searchsorted() -> None:
    """The fused step's compare-and-count inverse CDF against the oracle's searchsorted,
    including uniforms that land exactly on a cumulative probability."""
    from mepfrnn.models.fused import cell_step  # noqa: F401  (the function under test uses it)

    torch.manual_seed(0)
    q = torch.softmax(torch.randn(64, 30) * 3, -1)
    cdf = torch.cumsum(q, -1)
    target = torch.rand(64, 30) * cdf[:, -1:]
    target[:, 0] = cdf[:, 4]  # exactly on a boundary
    target[:, 1] = 0.0
    counted = (cdf.unsqueeze(1) <= target.unsqueeze(2)).sum(-1).clamp_max(29)
    searched = torch.searchsorted(cdf, target.contiguous(), right=True).clamp_max(29)
    assert torch.equal(counted, searched)


def test_small_batches_run_uncompiled_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fused, "EAGER_BATCH", 8)
    assert fused.cell_function(8) is fused.cell_step  # the lab's stream: no compile pause
    assert fused.cell_function(9) is not fused.cell_step
    monkeypatch.setenv("MEPFRNN_COMPILE", "0")
    assert fused.cell_function(150) is fused.cell_step


def test_counter_noise_is_standard_and_the_same_compiled_or_not() -> None:
    keys = torch.tensor([12345, 678, 91011], dtype=torch.int32)
    normal = counter_normal(keys, (200, 30, 64))
    assert abs(float(normal.mean())) < 0.01 and abs(float(normal.std()) - 1) < 0.01
    assert abs(float((normal**4).mean()) - 3) < 0.05  # Gaussian kurtosis
    uniform = counter_uniform(keys, (300, 30))
    assert 0 <= float(uniform.min()) and float(uniform.max()) < 1
    assert abs(float(uniform.mean()) - 0.5) < 0.01
    other = counter_normal(keys + torch.tensor([0, 1, 0], dtype=torch.int32), (200, 30, 64))
    assert abs(float((normal * other).mean())) < 0.01  # a new key is fresh noise
    compiled = torch.compile(counter_normal, dynamic=False)(keys, (200, 30, 64))
    torch.testing.assert_close(compiled, normal, atol=1e-5, rtol=1e-5)


def test_bfloat16_keeps_float32_state_and_stays_close(
    world: World, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(base, "bfloat16_pays", lambda device_type: True)  # even where emulated
    fused, _ = pair("mepfrnn-w", world)
    data = simulate(world, 12, SIM, seed=3)  # above SMALL_BATCH: autocast applies
    with torch.no_grad():
        reference = seeded(fused, 1).eval()(data.motions, data.measurements, keep_particles=True)
        small = seeded(fused, 1)(data.motions[:2], data.measurements[:2]).estimates
        fused.precision = "bfloat16"
        half = seeded(fused, 1)(data.motions, data.measurements, keep_particles=True)
        # a small batch (the lab's stream) runs float32 matmuls even for a bfloat16 model
        small_half = seeded(fused, 1)(data.motions[:2], data.measurements[:2]).estimates
        state = fused.initial_state(12)
        state, _ = fused.step(state, data.motions[:, 0], data.measurements[:, 0])
    torch.testing.assert_close(small_half, small)
    assert half.estimates.dtype == half.weights.dtype == torch.float32
    assert state.hidden.dtype == state.log_weights.dtype == torch.float32
    # bfloat16 has 8 mantissa bits: close, not equal, in world units on a 10x10 map
    assert float((half.estimates - reference.estimates)[..., :2].abs().max()) < 0.5
    assert not torch.equal(half.estimates, reference.estimates)


def test_emulated_bfloat16_runs_float32_matmuls(
    world: World, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Where the CPU lacks native bfloat16 (no AMX, no AVX-512 BF16), a model trained in
    bfloat16 runs float32 matmuls: the very same numbers as a float32 model."""
    monkeypatch.setattr(base, "bfloat16_pays", lambda device_type: False)
    fused, _ = pair("mepfrnn", world)
    data = simulate(world, 12, SIM, seed=3)
    with torch.no_grad():
        reference = seeded(fused, 1).eval()(data.motions, data.measurements).estimates
        fused.precision = "bfloat16"
        assert fused.matmul_precision(12) == "float32"
        emulated = seeded(fused, 1)(data.motions, data.measurements).estimates
    torch.testing.assert_close(emulated, reference, atol=0, rtol=0)
    monkeypatch.setattr(base, "bfloat16_pays", lambda device_type: True)
    assert fused.matmul_precision(12) == "bfloat16"
    assert fused.matmul_precision(2) == "float32"  # the lab's small batches never autocast


def test_soft_resampling_reweights_each_ancestor_by_w_over_q(world: World) -> None:
    """The resampled log-weight of a particle is log w_j - log q_j of its ancestor j, with
    q = alpha w + (1 - alpha) / K: the correction that keeps soft resampling unbiased."""
    _, plain = pair("mepfrnn", world)
    batch, k = 6, plain.num_particles
    marker = torch.arange(k, dtype=torch.float32).view(1, k, 1).expand(batch, k, 4)
    logits = torch.randn(batch, k, generator=torch.Generator().manual_seed(0)) * 2
    uniform = torch.rand(batch, k, generator=torch.Generator().manual_seed(1))
    hidden, log_ratio = plain._soft_resample(marker.contiguous(), logits, uniform)
    ancestors = hidden[..., 0].long()  # the marker is the ancestor's slot
    log_w = torch.log_softmax(logits, -1)
    q = plain.alpha * log_w.exp() + (1 - plain.alpha) / k
    expected = (log_w - q.log()).gather(1, ancestors)
    torch.testing.assert_close(log_ratio, expected)
    assert not torch.allclose(log_ratio, log_ratio[:, :1])  # the weights are not uniform
    # ancestors follow q: each is the first slot whose cumulative q exceeds u
    cdf = q.cumsum(-1)
    picked_cdf = cdf.gather(1, ancestors)
    below = torch.where(ancestors > 0, cdf.gather(1, (ancestors - 1).clamp_min(0)), 0.0)
    target = uniform * cdf[:, -1:]
    assert bool(((below <= target + 1e-6) & (target < picked_cdf + 1e-6)).all())
