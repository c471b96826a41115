"""Small wording helpers for what the lab writes: counts with the right noun form."""

from __future__ import annotations

IRREGULAR = {"symmetry": "symmetries"}


def counted(n: int, noun: str) -> str:
    """``1 epoch``, ``2 epochs``, ``1 symmetry``, ``0 twins``."""
    if n == 1:
        return f"{n} {noun}"
    return f"{n} {IRREGULAR.get(noun, noun + 's')}"
