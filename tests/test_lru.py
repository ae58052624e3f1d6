"""featurestore.lru.LRUCache: least recently used first out, evicted values handed to on_evict, group budgets."""

import pytest

from featurestore.lru import LRUCache


def test_evicts_the_least_recently_used_and_hands_it_to_on_evict():
    evicted = []
    cache = LRUCache(2, on_evict=evicted.append)
    built = []

    def build(value):
        built.append(value)
        return value

    assert cache.get("a", lambda: build("A")) == "A"
    cache.get("b", lambda: build("B"))
    assert cache.get("a", lambda: build("never")) == "A"  # a hit: not rebuilt, now the most recent
    cache.get("c", lambda: build("C"))
    assert built == ["A", "B", "C"] and evicted == ["B"] and list(cache) == ["a", "c"]
    cache.clear()
    assert evicted == ["B", "A", "C"] and len(cache) == 0


def test_a_group_of_keys_shares_its_own_budget():
    evicted = []
    cache = LRUCache(4, on_evict=evicted.append)
    for key in [(0, "a"), (1, "a"), (0, "b")]:
        cache.get(key, lambda key=key: key, within=lambda k, slot=key[0]: k[0] == slot, capacity=1)
    # slot 0's new env evicted slot 0's old one, never slot 1's
    assert evicted == [(0, "a")] and list(cache) == [(1, "a"), (0, "b")]


def test_capacity_must_be_positive():
    with pytest.raises(ValueError, match="capacity >= 1"):
        LRUCache(0)
