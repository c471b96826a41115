"""Memory estimates checked before large allocations: a run that would not fit is refused in
one line, instead of swapping the machine or dying deep inside torch."""

from __future__ import annotations

import os

from mepfrnn.errors import MepfrnnError

SHARE = 0.8  # at most this share of the memory available now


def available_bytes() -> int | None:
    """Memory available to new allocations now (None where the system does not say)."""
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


def check_fits(needed: float, what: str, hint: str = "use fewer") -> None:
    """Refuse ``what`` when its estimated ``needed`` bytes exceed the available share."""
    available = available_bytes()
    if available is not None and needed > SHARE * available:
        raise MepfrnnError(
            f"{what} needs about {needed / 2**30:.1f} GiB, more than the "
            f"{SHARE * available / 2**30:.1f} GiB this machine has free: {hint}"
        )
