"""A least-recently-used cache of values built on demand (open files, simulator envs), closing what it evicts."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator
from typing import Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


class LRUCache(Generic[K, V]):
    """At most ``capacity`` values; the least recently used goes first, to ``on_evict`` (e.g. its ``close``)."""

    def __init__(self, capacity: int, on_evict: Callable[[V], None] | None = None) -> None:
        if capacity < 1:
            raise ValueError(f"an LRU cache needs a capacity >= 1, got {capacity}")
        self.capacity = capacity
        self.on_evict = on_evict
        self._items: OrderedDict[K, V] = OrderedDict()

    def get(
        self,
        key: K,
        build: Callable[[], V],
        within: Callable[[K], bool] | None = None,
        capacity: int | None = None,
    ) -> V:
        """The value of ``key``, marked most recently used; built by ``build()`` when absent, after evicting the
        least recently used of the keys ``within`` accepts (default: all) down to ``capacity`` - 1 (default:
        the cache's): a group of keys may share a smaller budget, and never evicts another group's values."""
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        limit = self.capacity if capacity is None else capacity
        rivals = [k for k in self._items if within is None or within(k)]
        for old in rivals[: max(0, len(rivals) - limit + 1)]:
            self._evict(old)
        value = build()
        self._items[key] = value
        return value

    def clear(self) -> None:
        """Evict everything, least recently used first."""
        for key in list(self._items):
            self._evict(key)

    def _evict(self, key: K) -> None:
        value = self._items.pop(key)
        if self.on_evict is not None:
            self.on_evict(value)

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: object) -> bool:
        return key in self._items

    def __iter__(self) -> Iterator[K]:
        return iter(self._items)
