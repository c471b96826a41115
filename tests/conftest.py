"""Shared fixtures and test models: the shipped worlds, the reference CSV folder (skipped when
absent), the in-process lab and a headless tab on it, headless Chromium, and two tiny neural
models (a world-independent and a world-specific one) that make training and checkpoint tests
take milliseconds. Test modules import the models with ``from conftest import ...``;
subprocesses load this file to register them."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
import torch
from torch import nn

import mepfrnn.models as models
from mepfrnn.geometry import wrap_angle
from mepfrnn.models.base import ModelConfig, NeuralModel, StepOutput
from mepfrnn.ssm import SimConfig
from mepfrnn.world import World, get_world, world_paths

if TYPE_CHECKING:  # the lab's modules load only for the tests that use them
    from lab_client import Browser

    from mepfrnn.lab.server import Lab

# The fused step's compile costs seconds per new shape; the suite runs the same code eagerly and
# tests/test_fused.py checks the compiled kernels against the plain cell.
os.environ.setdefault("MEPFRNN_COMPILE", "0")

REPO = Path(__file__).resolve().parents[1]
REFERENCE_DIR = REPO.parent / "shared" / "reference"
SHIPPED = sorted(world_paths())


@pytest.fixture(scope="session")
def shipped_worlds() -> dict[str, World]:
    """Every world in worlds/, by name."""
    return {name: get_world(name) for name in SHIPPED}


@pytest.fixture(params=SHIPPED)
def shipped_world(request: pytest.FixtureRequest, shipped_worlds: dict[str, World]) -> World:
    """Each shipped world in turn (parametrised by name)."""
    return shipped_worlds[request.param]


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    """``../shared/reference`` beside the repository; tests using it skip when it is missing."""
    if not REFERENCE_DIR.is_dir():
        pytest.skip(f"reference maps not found at {REFERENCE_DIR}")
    return REFERENCE_DIR


# --- the lab --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    """One lab per module (tests/lab_client.running_lab: copied worlds, no checkpoints); a
    module that needs another defines its own ``lab``."""
    from lab_client import running_lab

    with running_lab(tmp_path_factory.mktemp("lab")) as lab:
        yield lab


@pytest.fixture
def browser(lab: Lab) -> Iterator[Browser]:
    """A headless client's tab on the module's lab, prefetcher off (lab_client.headless_tab)."""
    from lab_client import headless_tab

    with headless_tab(lab) as b:
        yield b


@pytest.fixture(scope="session")
def chromium() -> Path:
    """Headless Chromium, installed by scripts/install-browser.sh if missing; the test skips
    when it still cannot be found or Playwright is not installed."""
    from browser_support import CHROMIUM, install_chromium

    pytest.importorskip("playwright.sync_api")
    if not install_chromium():
        pytest.skip(
            f"Chromium not found at {CHROMIUM} (scripts/install-browser.sh could not "
            "install it: needs root and apt)"
        )
    return CHROMIUM


# --- tiny models --------------------------------------------------------------------------


class TinyModel(NeuralModel):
    """A GRU with K noisy 'particles' (world-independent), small enough for millisecond tests."""

    kind = "tiny"
    loss_name = "wmse"
    world_specific = False

    class Config(ModelConfig):
        hidden: int = 8
        particles: int = 2
        noise: float = 0.05

    def __init__(self, config: Config, world: World, sim: SimConfig) -> None:
        super().__init__(config, world, sim)
        self.cell = nn.GRUCell(3 + sim.num_beacons, config.hidden)
        self.head = nn.Linear(config.hidden, 4)
        self.scale = torch.tensor([world.width / 2, world.height / 2])

    @property
    def num_particles(self) -> int:
        return self.config.particles

    def _noise(self, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        noise = torch.randn(shape, generator=self.generator, device=like.device)
        return self.config.noise * noise

    def initial_state(self, batch_size: int) -> torch.Tensor:
        shape = (batch_size, self.config.particles, self.config.hidden)
        return self._noise(shape, self.input_mean)

    def step(self, state, motion, measurement):
        batch, k = state.shape[:2]
        x = self.normalize(motion, measurement)[:, None].expand(batch, k, -1)
        h = self.cell(x.reshape(batch * k, -1), state.reshape(batch * k, -1)).view(batch, k, -1)
        h = h + self._noise(tuple(h.shape), h)
        out = self.head(h)
        xy = (torch.tanh(out[..., :2]) + 1) * self.scale.to(h.device)
        particles = torch.cat([xy, torch.atan2(out[..., 2:3], out[..., 3:4])], -1)
        weights = torch.full((batch, k), 1.0 / k, device=h.device)
        heading = torch.atan2(
            torch.sin(particles[..., 2]).mean(1), torch.cos(particles[..., 2]).mean(1)
        )
        estimate = torch.cat([particles[..., :2].mean(1), wrap_angle(heading)[:, None]], -1)
        return h, StepOutput(estimate=estimate, particles=particles, weights=weights)


class TinyMapModel(TinyModel):
    """The same, with a layer whose size depends on the world's map (world-specific)."""

    kind = "tinymap"
    world_specific = True

    def __init__(self, config: TinyModel.Config, world: World, sim: SimConfig) -> None:
        super().__init__(config, world, sim)
        self.map_bias = nn.Linear(world.width * world.height, config.hidden)


TINY_CLASSES = {"tiny": TinyModel, "tinymap": TinyMapModel}


def register_tiny() -> dict:
    """Add the tiny kinds to ``mepfrnn.models.MODEL_CLASSES`` (for subprocesses)."""
    registry = dict(models.MODEL_CLASSES)
    registry.update(TINY_CLASSES)
    models.MODEL_CLASSES = registry
    return registry


def tiny_world(name: str = "tiny6", shift: float = 0.0) -> World:
    beacons = [(0.5 + shift, 0.5), (5.5, 0.5), (0.5, 5.5), (5.5, 5.5), (3.0, 3.0), (1.5, 4.0)]
    return World(
        name=name,
        width=6,
        height=6,
        grid=None,
        rects=[{"x": 2, "y": 2, "w": 1, "h": 1}],
        beacons=beacons,
    )


SIM = SimConfig(steps=12)


@pytest.fixture
def tiny_kinds(monkeypatch: pytest.MonkeyPatch) -> None:
    """The tiny kinds registered for one test."""
    registry = dict(models.MODEL_CLASSES)
    registry.update(TINY_CLASSES)
    monkeypatch.setattr(models, "MODEL_CLASSES", registry, raising=False)
