"""Small wording helpers for what the lab and the command line write: counts with the right
noun form."""

from __future__ import annotations

IRREGULAR = {"symmetry": "symmetries"}


def noun_for(n: int, noun: str) -> str:
    """The noun's form for a count of ``n``: ``twin`` for 1, ``twins`` otherwise."""
    return noun if n == 1 else IRREGULAR.get(noun, noun + "s")


def counted(n: int, noun: str) -> str:
    """``1 epoch``, ``2 epochs``, ``1 symmetry``, ``0 twins``."""
    return f"{n} {noun_for(n, noun)}"
