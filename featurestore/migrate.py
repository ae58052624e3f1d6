"""Upgrade a feature store in place to the schema this code writes and reads (``schema.SCHEMA_VERSION``).

Version 1 could lack what version 2 requires of every store: the checksum table (a store made before checksums),
the checksums of the episodes committed before them, and a digest of each root attribute. ``migrate_store``:

1. gives the store its checksum table (every row -1) where it has none;
2. scans every committed episode (``featurestore.verify.scan``) and un-commits those that do not read intact (a
   chunk that does not decode, a missing shard, non-finite values, data that differs from a recorded checksum),
   as `pipeline encode` does on opening a damaged store, so that re-running it re-encodes exactly them;
3. records the checksums of the others that have none, from their data as it reads now;
4. writes the root attributes last, in one write: the caller's records (``records``: what `pipeline encode`
   records in its stores, ``pipeline.store_migrate``), a digest of every attribute that has none (a digest
   already recorded is kept, so an attribute edited since the store wrote it stays reported), and the new
   ``schema_version``.

Until step 4 the store is a version-1 store, refused by every reader, which a second run upgrades (hashing only
what is still unhashed); after it, a current store that a second run leaves untouched.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr

from featurestore import integrity, schema
from featurestore.errors import StoreError
from featurestore.store import FeatureStore
from featurestore.verify import scan

#: Schema versions ``migrate_store`` upgrades from.
UPGRADABLE = (1,)

#: The records a caller adds to a store being upgraded: given its root attributes, the ones to add or replace.
Records = Callable[[Mapping[str, Any]], dict[str, Any]]


@dataclass(frozen=True)
class StoreUpgrade:
    """What an upgrade did: episodes hashed, damaged episodes un-committed, attributes the caller's records set."""

    hashed: int
    uncommitted: list[int]
    records: list[str]

    def describe(self) -> str:
        """One line for `pipeline migrate`."""
        parts = [f"checksums of {self.hashed} episode(s) recorded"]
        if self.records:
            parts.append(f"records {', '.join(self.records)} added")
        if self.uncommitted:
            parts.append(
                f"{len(self.uncommitted)} damaged episode(s) un-committed, ids {self.uncommitted[:20]}: re-run the "
                "`pipeline encode` that made the store to re-encode them"
            )
        return "; ".join(parts)


def migrate_store(url: str | os.PathLike, records: Records | None = None) -> StoreUpgrade | None:
    """Upgrade the store at ``url`` in place (steps in the module docstring); None when it is already current."""
    url = str(url)
    group = _group(url)
    version = group.attrs.get("schema_version")
    if version == schema.SCHEMA_VERSION:
        return None
    if version not in UPGRADABLE:
        schema.check_version(url, version)
    attrs = {k: v for k, v in group.attrs.items() if k != integrity.ATTR}
    added = {k: v for k, v in (records(attrs) if records else {}).items() if attrs.get(k) != v}
    if clash := schema.RESERVED_ATTRS & set(added):
        raise ValueError(f"records may not set the store's own attributes {sorted(clash)}")
    index = group["index"]
    if schema.CHECKSUM_PATH not in index:
        table = schema.create_checksum_array(index, list(attrs["arrays"]))
        table.resize((int(index.attrs["n_planned"]), table.shape[1]))
    store = FeatureStore.open(url, mode="a", upgrading=True)
    found = scan(store, unhashed_is_damage=False)
    uncommitted = store.invalidate(found.episode_ids)
    eps = store.episodes()
    todo = eps.id[(store.checksums[eps.id] == integrity.NO_CHECKSUM).any(axis=1)].tolist()
    store.record_checksums(todo, found.sums[np.asarray(todo, dtype=np.int64)])
    old = group.attrs.get(integrity.ATTR)
    kept = {k: d for k, d in (old["attrs"] if isinstance(old, dict) else {}).items() if k not in added}
    kept.pop("schema_version", None)
    upgraded = {**attrs, **added, "schema_version": schema.SCHEMA_VERSION}
    sealed = integrity.new_record({k: v for k, v in upgraded.items() if k not in kept})
    sealed["attrs"] = {**kept, **sealed["attrs"]}
    _group(url).attrs.update({**added, "schema_version": schema.SCHEMA_VERSION, integrity.ATTR: sealed})
    return StoreUpgrade(hashed=len(todo), uncommitted=uncommitted, records=sorted(added))


def _group(url: str) -> zarr.Group:
    """The zarr group of the store at ``url``, for writing; ``StoreError`` when there is none."""
    if not FeatureStore.exists(url):
        raise StoreError(f"{url}: no feature store there (no zarr.json)")
    try:
        return zarr.open_group(url, mode="r+")
    except Exception as err:  # zarr raises several types for malformed metadata
        raise StoreError(f"{url}: cannot open as a zarr group: {err}") from err
