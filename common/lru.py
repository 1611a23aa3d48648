"""A dict of bounded size that drops its least recently used entry: every per-sender table.

Ids on the wire are chosen by whoever sends, so a table keyed by them must not grow with the
number of distinct ids (a flood of 100,000 ids is one loop in an attacker's script). Entries
named in ``protected`` (e.g. the engaged leader) are never dropped.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

K = TypeVar("K")
V = TypeVar("V")


class LruDict(Generic[K, V]):
    """Thread-safe: a Zenoh callback thread fills a table while the control loop reads it (an
    eviction between another thread's membership test and its access raised KeyError in the
    loop, under a flood of ids)."""

    def __init__(self, limit: int, protected: Callable[[], object] | None = None) -> None:
        if limit < 1:
            raise ValueError("an LRU table needs room for at least one entry")
        self.limit = limit
        self.protected = protected  # returns the key that must not be dropped (or None)
        self._d: OrderedDict[K, V] = OrderedDict()
        self._lock = threading.RLock()  # reentrant: ``protected`` runs under it and may read the table
        self.dropped = 0

    def get(self, key: K, default: V | None = None) -> V | None:
        with self._lock:
            d = self._d
            if key in d:
                d.move_to_end(key)
                return d[key]
            return default

    def peek(self, key: K, default: V | None = None) -> V | None:
        """Like ``get`` without refreshing the entry."""
        return self._d.get(key, default)  # one dict operation: atomic

    def _set(self, key: K, value: V) -> bool:
        """Under the lock: store ``key``; False if there was no room for it."""
        d = self._d
        if key in d:
            d.move_to_end(key)
        elif len(d) >= self.limit:
            keep = self.protected() if self.protected is not None else None
            victim = next((k for k in d if k != keep), None)
            if victim is None:
                return False  # every slot is the protected one (limit 1): the newcomer is not kept
            del d[victim]
            self.dropped += 1
        d[key] = value
        return True

    def __setitem__(self, key: K, value: V) -> None:
        with self._lock:
            self._set(key, value)

    def swap(self, key: K, value: V) -> V | None:
        """Store ``value`` under ``key`` and return what was there (None): ``get`` then a store, in one lock."""
        with self._lock:
            old = self._d.get(key)
            self._set(key, value)
            return old

    def setdefault(self, key: K, default: V) -> V:
        with self._lock:
            d = self._d
            if key in d:
                d.move_to_end(key)
                return d[key]
            self._set(key, default)
            return default

    def __getitem__(self, key: K) -> V:
        with self._lock:
            value = self._d[key]
            self._d.move_to_end(key)
            return value

    def __contains__(self, key: object) -> bool:
        return key in self._d

    def __len__(self) -> int:
        return len(self._d)

    def __iter__(self):
        with self._lock:
            return iter(list(self._d))

    def pop(self, key: K, default: V | None = None) -> V | None:
        with self._lock:
            return self._d.pop(key, default)

    def items(self) -> list[tuple[K, V]]:
        with self._lock:
            return list(self._d.items())

    def values(self) -> list[V]:
        with self._lock:
            return list(self._d.values())

    def clear(self) -> None:
        with self._lock:
            self._d.clear()
