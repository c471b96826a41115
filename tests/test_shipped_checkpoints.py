"""The shipped checkpoints (the equal-budget runs, checkpoints/equal-budget/<world>/<model>/ in
a clone): all 24 are there, each loads through
the Filter interface, runs 100 steps on its world, and reproduces its manifest's validation MSE_c.

Validation in training (``mepfrnn.train.validate``) seeds the model's sampling with the
training seed and runs the whole validation split in batches of ``val_batch_size``. Here the
whole split is filtered too, through the Filter interface in one batch with the same seed, so
only the sampling noise differs: the recorded mean must lie within ``3 * std / sqrt(n)`` of
ours (std over our trajectories) plus 1 % for numerical differences between machines. A
subset would be cheaper but is not a fair yardstick: the errors are heavy-tailed (a few runs
locked onto a look-alike place), so a subset's mean can lie far from the split's by more than
its own spread says (world10's mePFRNN-S at 120 CPU-minutes: 0.88 on the first 200, 1.21 on
all 1 000, 1.23 recorded). HeavyGRU is stored in float16 and was validated in float32 during
training, so this also checks that half precision evaluates the same within noise.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from mepfrnn.checkpoint import CheckpointInfo, find_checkpoints, read_manifest
from mepfrnn.data import load_or_simulate
from mepfrnn.metrics import mse_c
from mepfrnn.paths import shipped
from mepfrnn.specs import build_filter
from mepfrnn.world import get_world

REPO = Path(__file__).resolve().parents[1]
CHECKPOINTS = shipped("checkpoints")
DATA_DIR = REPO / "data"
WORLDS = ("world10", "world18", "world27", "labyrinth")
MODELS = ("mepfrnn", "mepfrnn-w", "mepfrnn-s", "pfrnn", "heavygru", "ensemblegru")
SLACK = 0.01  # relative, for BLAS / platform differences
STEPS = 100
# Only the shipped layout checkpoints/<world>/<model>/: the lab's own training jobs write
# elsewhere under checkpoints/ (checkpoints/<model>-<world>-<time>/) and are not shipped.
FOUND = [
    info
    for info in find_checkpoints(CHECKPOINTS, include_broken=True)
    if info.path.parent.parent == CHECKPOINTS and info.path.parent.name in WORLDS
]


@pytest.fixture(autouse=True)
def two_threads() -> Iterator[None]:
    """The whole validation split is the suite's largest evaluation: give it both cores of the
    CI machine, then restore the thread count for the tests after it."""
    before = torch.get_num_threads()
    torch.set_num_threads(min(2, os.cpu_count() or 1))
    yield
    torch.set_num_threads(before)


def test_every_model_is_shipped_for_every_world() -> None:
    shipped = {
        (info.world_name, info.kind)
        for info in FOUND
        if info.error is None and info.path == CHECKPOINTS / str(info.world_name) / str(info.kind)
    }
    missing = [f"{w}/{m}" for w in WORLDS for m in MODELS if (w, m) not in shipped]
    assert not missing, f"checkpoints missing under {CHECKPOINTS}: {', '.join(missing)}"


@pytest.mark.parametrize("info", FOUND, ids=[str(i.path.relative_to(CHECKPOINTS)) for i in FOUND])
def test_checkpoint_runs_and_reproduces_its_validation_mse(info: CheckpointInfo) -> None:
    assert info.error is None, info.error
    manifest = read_manifest(info.path)
    world = get_world(manifest.world_name)
    filt = build_filter(str(info.path), world, manifest.sim)
    assert filt.kind == manifest.kind
    assert filt.num_parameters == manifest.num_parameters

    val = load_or_simulate(world, "val", manifest.data.val, manifest.sim, data_dir=DATA_DIR)
    batch = val
    assert batch.motions.shape[1] >= STEPS

    # 100 streaming steps through the Filter interface on a few trajectories.
    filt.reset(4, seed=1)
    for t in range(STEPS):
        filt.step(batch.motions[:4, t], batch.measurements[:4, t])
        estimate = filt.estimate()
        assert estimate.shape == (4, 3) and torch.isfinite(estimate).all(), f"step {t}"
    particles, weights = filt.particles(), filt.weights()
    if particles is not None and weights is not None:
        assert torch.isfinite(particles).all()
        assert torch.allclose(weights.sum(-1), torch.ones(4), atol=1e-4)

    # The recorded validation MSE_c, within noise, on the first validation trajectories.
    seed = int(manifest.train_config.get("seed", 0))
    out = filt.run(batch.motions, batch.measurements, seed=seed)
    errors = mse_c(out.estimates, batch.states)
    assert torch.isfinite(errors).all()
    ours, std = float(errors.mean()), float(errors.std())
    recorded = manifest.best.val_mse_c
    tolerance = 3 * std / math.sqrt(len(errors)) + SLACK * recorded
    assert abs(ours - recorded) < tolerance, (
        f"{info.path}: MSE_c {ours:.4f} on {len(errors)} validation trajectories, manifest "
        f"{recorded:.4f} (tolerance {tolerance:.4f})"
    )
