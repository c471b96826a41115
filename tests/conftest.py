"""Shared fixtures: the shipped worlds and the reference CSV folder (skipped when absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from mepfrnn.world import World, get_world, world_paths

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
