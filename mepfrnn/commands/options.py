"""Argument types shared by the commands: values bounded where they are parsed, so a huge or
negative number is a usage error (exit 2, one line), never a crash deep in torch."""

from __future__ import annotations

import argparse

MAX_SEED = 2**63 - 1  # torch.Generator.manual_seed takes a signed 64-bit integer


def seed_value(text: str) -> int:
    """A seed: an integer in 0..2**63-1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not an integer") from None
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"{value} is outside 0..{MAX_SEED}")
    return value
