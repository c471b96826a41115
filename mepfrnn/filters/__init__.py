"""Filters: the one interface every filter implements, the classical filters and their
registry. (A spec string, classical or a checkpoint, becomes a filter in :mod:`mepfrnn.specs`.)"""

from mepfrnn.filters.base import Filter, FilterOutput
from mepfrnn.filters.registry import register_filter

__all__ = ["Filter", "FilterOutput", "register_filter"]
