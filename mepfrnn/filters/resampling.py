"""Resampling of weighted particles, batched over rows (trajectories), for PF and MKF.

* ``multinomial``: K independent draws from the weights (the paper's stochastic resampling).
* ``systematic``: one uniform offset per row and K evenly spaced points (lower variance).

Both return *flat* ancestor indices (B * K,) into the particles of all rows flattened, each row's
K ancestors in its own block, so that one 1-D ``index_select`` per state row resamples. A particle
of zero weight is never chosen. Neither uses ``searchsorted`` (a binary search per draw, the
slowest op of a CPU particle filter): they count, for every particle i, the draws at or below
its cumulative weight c_i, and turn those counts into ancestors with a histogram + ``cumsum``.

* Systematic draws are (j + u) / K, so the count below c is ``ceil(K c - u)`` in closed form.
* Multinomial draws are K sorted uniforms (normalised cumulative sums of K + 1 exponentials, the
  order statistics of K uniforms), scaled to [0, K] like the c_i. Their count below c is found
  through a bucket table: K unit buckets, the number of draws before each bucket (histogram +
  ``cumsum``), and a branch-free binary search over the few draws inside c's bucket (the
  fullest bucket holds about 7 at K = 10 000: 3 probes). Exact, and O(K) elementwise work. Up to
  :data:`SMALL` particles in all, ``torch.multinomial`` is faster (its per-draw binary search
  costs less than the extra ops there).
"""

from __future__ import annotations

import math
from typing import Literal

import torch

Method = Literal["multinomial", "systematic"]
#: Up to this many particles in all, multinomial uses ``torch.multinomial`` (fewer ops).
SMALL = 2048
#: Smallest positive float32 (a multinomial draw is never exactly 0).
_TINY = torch.finfo(torch.float32).tiny


def effective_sample_size(weights: torch.Tensor) -> torch.Tensor:
    """ESS = 1 / sum(w^2) per row of normalised weights (B, K) -> (B,)."""
    return 1.0 / (weights * weights).sum(-1)


def _cumulative(weights: torch.Tensor) -> torch.Tensor:
    """Normalised cumulative weights with the last column exactly 1."""
    c = weights.cumsum(-1)
    c.div_(c[:, -1:].clone())
    c[:, -1] = 1.0
    return c


def multinomial_ancestors(weights: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """K draws per row from the categorical distribution of each row of ``weights`` (B, K)."""
    batch, k = weights.shape
    device = weights.device
    if batch * k <= SMALL:
        draws = torch.multinomial(weights, k, replacement=True, generator=generator)
        row_of = torch.arange(batch, device=device)[:, None]
        return draws.add_(row_of * k).view(-1)
    offsets = None
    if batch > 1:
        offsets = torch.arange(0, batch * k, k, dtype=torch.int32, device=device)[:, None]
    # Cumulative weights scaled to [0, K]: bucket b of the K equal buckets is [b, b + 1).
    c = weights.cumsum(-1)
    c.mul_(torch.div(float(k), c[:, -1:]))
    c[:, -1] = float(k)  # every draw is at or below the last particle's end
    # K sorted uniforms on [0, K]: partial sums of K + 1 Exp(1) draws over their total. The
    # draws are log1p(-U) = -Exp(1) (finite for U in [0, 1)); the signs cancel in the ratio.
    e = torch.rand(batch, k + 1, generator=generator, device=device).neg_().log1p_()
    e.cumsum_(-1)
    draws = torch.mul(e[:, :k], torch.div(float(k), e[:, k:]))
    # A draw of exactly 0 would pick a leading zero-weight particle; one above K (possible in
    # float32 when the last Exp(1) is absorbed into a total of millions) would pick none.
    draws.clamp_(min=_TINY, max=float(k))
    counts = _histogram(_bucket(draws, k, offsets), batch * k)
    # In c's bucket, count the draws <= c by a branch-free binary search over the next
    # 2^m - 1 >= (fullest bucket) entries from the bucket's start: they are sorted, and those
    # of later buckets and the padding are all > c.
    m = int(counts.max()).bit_length()
    width = k + (1 << m) - 1  # each row's draws, then 2^m - 1 entries of +inf
    padded = torch.full((batch, width), math.inf, device=device)
    padded[:, :k] = draws
    # Padded position of the first draw of every bucket: draws before it (in all rows, as the
    # cumulative count runs over rows), plus the padding of earlier rows.
    first = counts.cumsum(0, dtype=torch.int32).sub_(counts)  # int32 indices: no mixed types
    if offsets is not None:
        first.view(batch, k).add_(offsets // k * (width - k))
    ends = first.index_select(0, _bucket(c, k, offsets))
    # Non-negative floats compare like their int32 bit patterns, and an in-place comparison
    # of int32 (giving 0 or 1) is faster than one into a bool tensor.
    flat, bound = padded.view(-1).view(torch.int32), c.view(-1).view(torch.int32)
    probe = torch.empty_like(ends)
    value = torch.empty_like(bound)
    for step in (1 << i for i in reversed(range(m))):
        torch.index_select(flat, 0, torch.add(ends, step - 1, out=probe), out=value)
        ends.add_(value.le_(bound), alpha=step)
    # `ends` is the padded position of the first draw above each particle's end; the draw at
    # padded position p descends from the number of particles (of all rows) whose end is <= p.
    marks = _histogram(ends, batch * width + 1)
    ancestors = marks[: batch * width].cumsum(0, dtype=torch.long)
    return ancestors.view(batch, width)[:, :k].reshape(-1)


def _expand(ends: torch.Tensor, row_of: torch.Tensor) -> torch.Tensor:
    """Flat ancestors from ``ends`` (B, K): the number of draws at or below each particle's
    cumulative weight (so particle i has ends[i] - ends[i-1] copies, and ends[:, -1] = K).
    Draw j of a row descends from the number of particles whose end is <= j, which is a
    ``bincount`` of the ends and a ``cumsum`` (cheaper than ``repeat_interleave``)."""
    batch, k = ends.shape
    marks = _histogram(ends.add_(row_of * k).view(-1), batch * k + 1)
    return marks[: batch * k].cumsum(0, dtype=torch.long)


def _histogram(index: torch.Tensor, size: int) -> torch.Tensor:
    """``bincount(index, minlength=size)`` (as int32) for flat indices below ``size``, as an
    ``index_add_`` of ones (a third faster on a CPU)."""
    ones = torch.ones(1, dtype=torch.int32, device=index.device).expand(index.shape[0])
    return torch.zeros(size, dtype=torch.int32, device=index.device).index_add_(0, index, ones)


def _bucket(values: torch.Tensor, k: int, offsets: torch.Tensor | None) -> torch.Tensor:
    """Flat int32 bucket index (B * K,) row * K + floor(value) (clamped to the row) of values in
    [0, K]; ``offsets`` (B, 1) is row * K, or None for one row."""
    index = values.int().clamp_(0, k - 1)
    if offsets is not None:
        index.add_(offsets)
    return index.view(-1)


def systematic_ancestors(weights: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Systematic resampling: K stratified points with one shared uniform offset per row."""
    batch, k = weights.shape
    c = _cumulative(weights)
    offset = torch.rand(batch, 1, generator=generator, device=weights.device)
    ends = torch.mul(c, float(k)).sub_(offset).ceil_().long()  # draws (j + u) / K <= c
    # ceil(0 * K - u) = 0 before the first particle and ceil(K - u) = K after the last.
    return _expand(ends, torch.arange(batch, device=weights.device)[:, None])


def ancestors(weights: torch.Tensor, method: Method, generator: torch.Generator) -> torch.Tensor:
    """Flat ancestor indices (B * K,) by ``method``."""
    if method == "multinomial":
        return multinomial_ancestors(weights, generator)
    if method == "systematic":
        return systematic_ancestors(weights, generator)
    raise ValueError(f"unknown resampling method {method!r}")
