"""One least-recently-used cache for the package (colour images, matching features, training frames)."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator
from typing import Generic, TypeVar

__all__ = ["LRUCache"]

V = TypeVar("V")


class LRUCache(Generic[V]):
    """Mapping that keeps the ``capacity`` most recently used entries (and at most ``max_bytes``).

    ``size_of(value)`` gives an entry's size in bytes when ``max_bytes`` is set; the most recent
    entry is always kept, even when it alone is over the budget. ``get`` and ``put`` mark an entry
    as most recently used; ``in`` does not. Safe to share between threads (live mode's depth workers
    share the matching-feature cache): each call holds the cache's lock.
    """

    def __init__(self, capacity: int, max_bytes: int | None = None, size_of: Callable[[V], int] | None = None):
        if capacity < 1:
            raise ValueError(f"LRUCache capacity must be >= 1, got {capacity}")
        if max_bytes is not None and size_of is None:
            raise ValueError("LRUCache with max_bytes needs size_of")
        self.capacity = int(capacity)
        self.max_bytes = max_bytes
        self._size_of = size_of
        self._d: OrderedDict[Hashable, V] = OrderedDict()
        self.nbytes = 0
        self._lock = threading.RLock()

    def get(self, key: Hashable, default: V | None = None) -> V | None:
        """The value of ``key`` (marked most recent), or ``default``."""
        with self._lock:
            if key not in self._d:
                return default
            self._d.move_to_end(key)
            return self._d[key]

    def put(self, key: Hashable, value: V) -> V:
        """Store ``value`` as the most recent entry, evicting the oldest beyond the limits; returns it."""
        with self._lock:
            return self._put(key, value)

    def _put(self, key: Hashable, value: V) -> V:
        old = self._d.pop(key, None)
        if old is not None and self._size_of is not None:
            self.nbytes -= self._size_of(old)
        self._d[key] = value
        if self._size_of is not None:
            self.nbytes += self._size_of(value)
        while len(self._d) > 1 and (len(self._d) > self.capacity or self._over_budget()):
            _, evicted = self._d.popitem(last=False)
            if self._size_of is not None:
                self.nbytes -= self._size_of(evicted)
        return value

    def get_or_make(self, key: Hashable, make: Callable[[], V]) -> V:
        """The cached value of ``key``, or ``make()`` stored under it (``make`` runs outside the lock)."""
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                return self._d[key]
        return self.put(key, make())

    def _over_budget(self) -> bool:
        return self.max_bytes is not None and self.nbytes > self.max_bytes

    def __contains__(self, key: Hashable) -> bool:
        return key in self._d

    def __len__(self) -> int:
        return len(self._d)

    def __iter__(self) -> Iterator[Hashable]:
        return iter(self._d)

    def __getitem__(self, key: Hashable) -> V:
        return self._d[key]
