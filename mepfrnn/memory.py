"""Memory estimates checked before large allocations: a run that would not fit is refused in
one line, instead of swapping the machine or dying deep inside torch."""

from __future__ import annotations

import ctypes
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


def _libc() -> ctypes.CDLL | None:
    """glibc, where the process runs on it (None elsewhere: the calls below become no-ops)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        return libc if hasattr(libc, "malloc_trim") and hasattr(libc, "mallopt") else None
    except OSError:
        return None


#: glibc's mallopt parameters: the number of malloc arenas, the size from which a block gets
#: its own mapping (returned to the system the moment it is freed).
_M_ARENA_MAX = -8
_M_MMAP_THRESHOLD = -3
#: Fixed (glibc otherwise raises it up to 32 MiB as big blocks are freed, after which tensors
#: of a closed tab come from the heap and fragment it).
MMAP_THRESHOLD = 256 * 1024


def limit_malloc_arenas(arenas: int = 2) -> None:
    """Use at most ``arenas`` malloc arenas in this process. glibc gives threads their own
    arenas (up to 8 per core); a long-lived server whose tabs each start threads then keeps
    the freed memory of closed tabs scattered over many arenas, and its resident memory only
    grows (measured: benchmarks/soak_app.py). Call before starting threads."""
    libc = _libc()
    if libc is not None:
        libc.mallopt(_M_ARENA_MAX, arenas)
        libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)


def release_free_memory() -> None:
    """Hand memory that Python and torch have freed back to the system (glibc's malloc_trim),
    e.g. after a browser tab closed."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)
