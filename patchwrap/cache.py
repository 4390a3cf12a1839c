"""A thread-safe LRU cache whose keys hold float arrays matched within a tolerance.

Layouts (and the per-layout geometry built from them) depend on an image size, settings, the model's
constraints (all exact, hashable) and a camera matrix K (floats). Two Ks that differ only by float
noise, a K read back from JSON or rebuilt from fx, fy, cx, cy, must find the same entry. Rounding K
into buckets would miss at every bucket edge, so entries are grouped by the exact part and the float
part is compared with a tolerance: |a - b| <= rtol * max(1, max |b|) element-wise (for K: relative to
the focal; the default 1e-7 moves a point 600 px off axis by under 1e-4 px, float32's own precision).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from typing import Generic, Optional, TypeVar

import numpy as np

__all__ = ["ToleranceCache", "DEFAULT_RTOL"]

V = TypeVar("V")

#: Default relative tolerance of the float part of a key.
DEFAULT_RTOL = 1e-7


class ToleranceCache(Generic[V]):
    """``get(exact, arrays, build)``: the value stored under ``exact`` whose arrays match, else ``build()``.

    At most ``maxsize`` values are kept (least recently used leave first), and with ``max_bytes`` at most that
    many bytes of values that have an ``nbytes`` (the newest value always stays). One lock guards every
    read and write; ``build`` runs outside it, and when two threads build the same key at once the
    first stored value is the one both get, so every caller of a key shares one object.
    """

    def __init__(self, maxsize: int = 32, rtol: float = DEFAULT_RTOL, *, max_bytes: Optional[int] = None) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        if not rtol >= 0:
            raise ValueError(f"rtol must be >= 0, got {rtol}")
        if max_bytes is not None and max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0 or None, got {max_bytes}")
        self.maxsize, self.rtol, self.max_bytes = int(maxsize), float(rtol), max_bytes
        self._lock = threading.Lock()
        self._entries: OrderedDict[int, tuple[Hashable, tuple[np.ndarray, ...], V]] = OrderedDict()
        self._next_id = 0
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def _matches(self, a: Sequence[np.ndarray], b: Sequence[np.ndarray]) -> bool:
        if len(a) != len(b):
            return False
        for x, y in zip(a, b):
            if x.shape != y.shape:
                return False
            scale = max(1.0, float(np.max(np.abs(y))) if y.size else 1.0)
            if not np.all(np.abs(x - y) <= self.rtol * scale):
                return False
        return True

    def _find(self, exact: Hashable, arrays: tuple[np.ndarray, ...]) -> tuple[bool, V]:
        for entry_id, (key, stored, value) in reversed(self._entries.items()):
            if key == exact and self._matches(arrays, stored):
                self._entries.move_to_end(entry_id)
                return True, value
        return False, None  # type: ignore[return-value]

    def get(self, exact: Hashable, arrays: Sequence[np.ndarray], build: Callable[[], V]) -> V:
        """The cached value for (``exact``, ``arrays``), built and stored on a miss."""
        floats = tuple(np.asarray(a, dtype=np.float64) for a in arrays)
        with self._lock:
            found, value = self._find(exact, floats)
            if found:
                self.hits += 1
                return value
            self.misses += 1
        built = build()
        with self._lock:
            found, value = self._find(exact, floats)
            if found:
                return value
            self._entries[self._next_id] = (exact, floats, built)
            self._next_id += 1
            while len(self._entries) > self.maxsize or (len(self._entries) > 1 and self._over_budget()):
                self._entries.popitem(last=False)
        return built

    def _over_budget(self) -> bool:
        if self.max_bytes is None:
            return False
        return sum(getattr(value, "nbytes", 0) for _, _, value in self._entries.values()) > self.max_bytes

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored values that report ``nbytes``."""
        with self._lock:
            return sum(getattr(value, "nbytes", 0) for _, _, value in self._entries.values())

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
