"""Integrity of a feature store: per-episode checksums, attribute digests, chunk keys (used by ``store``).

Three layers, each catching what the one before cannot:

- every inner chunk of a data array (and every index and task-table chunk) carries zarr v3's ``crc32c`` codec,
  so a flipped byte or a truncated shard fails at decode time, and the shard index has its own crc32c;
- every committed episode records one CRC-32C per array of its rows as written (``index/checksum``
  [n_planned, n_arrays] int64, -1 = none recorded), so data that decodes but is not what was written (a deleted
  shard reads back as the fill value) is caught when the episode is hashed (``store verify``, ``load``);
- the root attributes the store writes are recorded with a digest each (root attribute ``integrity``), so an
  attribute edited by hand (the encoder fingerprint, say) is reported by ``store verify``.

Data arrays are written with ``write_empty_chunks``, so in a store with checksums every shard holding
committed rows exists: a missing shard is damage, found by listing the array's keys (cheap, done once per
array by readers).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from typing import Any

import google_crc32c  # a dependency of zarr (its crc32c codec)
import numpy as np
import zarr
from zarr.core.sync import sync

#: Algorithm of the per-episode checksums (recorded in ``index/checksum``'s attributes).
ALGORITHM = "crc32c"
#: Checksum value of an episode with none recorded (planned, not yet committed).
NO_CHECKSUM = -1
#: Root attribute holding the integrity record (reserved: only the store writes it).
ATTR = "integrity"
#: Version 2: the record of a schema-2 store, whose every committed episode has checksums (no ``complete`` flag).
VERSION = 2


def checksum(values: np.ndarray) -> int:
    """CRC-32C of an array's bytes, C order, little-endian (what the store holds for those rows)."""
    data = np.ascontiguousarray(values)
    if data.dtype.byteorder == ">":
        data = data.astype(data.dtype.newbyteorder("<"))
    return int(google_crc32c.value(data.view(np.uint8).reshape(-1))) if data.size else 0


def finite(values: np.ndarray) -> np.ndarray:
    """Bool mask of the finite values of a float array (float16 by its exponent bits: 3x faster than
    ``np.isfinite``, which emulates half precision)."""
    if values.dtype == np.float16:
        return (np.ascontiguousarray(values).view(np.uint16) & 0x7C00) != 0x7C00
    return np.isfinite(values)


def attr_digest(value: Any) -> str:
    """Digest of a JSON attribute value as stored (key order and tuples vs lists do not matter)."""
    text = json.dumps(json.loads(json.dumps(value)), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def new_record(attrs: Mapping[str, Any]) -> dict[str, Any]:
    """An integrity record sealing every attribute of ``attrs``."""
    return {
        "version": VERSION,
        "episode_checksum": ALGORITHM,
        "attrs": {k: attr_digest(v) for k, v in attrs.items() if k != ATTR},
    }


def resealed(record: Mapping[str, Any], values: Mapping[str, Any]) -> dict[str, Any]:
    """``record`` with the digests of ``values`` (attributes the store is writing) updated."""
    return {
        **record,
        "attrs": {**record["attrs"], **{k: attr_digest(v) for k, v in values.items() if k != ATTR}},
    }


def attr_problems(attrs: Mapping[str, Any]) -> tuple[list[str], list[str]]:
    """(attributes that differ from the digest the store recorded when it wrote them or were removed, as
    messages; attributes without a digest)."""
    digests = attrs[ATTR]["attrs"]
    changed = []
    for key in sorted(digests):
        if key not in attrs:
            changed.append(f"attribute {key!r} was removed after the store wrote it")
        elif attr_digest(attrs[key]) != digests[key]:
            changed.append(f"attribute {key!r} differs from the value the store wrote (edited by hand?)")
    unsealed = sorted(k for k in attrs if k != ATTR and k not in digests)
    return changed, unsealed


def describe_error(err: BaseException, limit: int = 160) -> str:
    """A codec failure in a few words (zarr's crc32c mismatch message carries raw bytes)."""
    text = str(err)
    if "checksum do not match" in text:
        return "crc32c mismatch: the bytes are not the ones written"
    text = f"{type(err).__name__}: {text}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ------------------------------------------------------------------------------------------- chunk keys
def shard_rows(arr: zarr.Array) -> int:
    """Rows per shard (per chunk for an unsharded array) along the step axis."""
    return int((arr.shards or arr.chunks)[0])


def chunk_rows(arr: zarr.Array) -> int:
    """Rows per inner chunk along the step axis."""
    return int(arr.chunks[0])


def shard_key(arr: zarr.Array, shard: int) -> str:
    """Store key of shard ``shard`` (along the step axis) of ``arr``."""
    coords = (int(shard),) + (0,) * (arr.ndim - 1)
    return f"{arr.store_path.path}/{arr.metadata.encode_chunk_key(coords)}"


def stored_keys(arr: zarr.Array) -> set[str]:
    """Every key stored under ``arr`` (one listing of the store)."""
    prefix = f"{arr.store_path.path}/"

    async def collect() -> list[str]:
        return [k async for k in arr.store_path.store.list_prefix(prefix)]

    return set(sync(collect()))


def missing_shards(arr: zarr.Array, shards: Iterable[int]) -> list[int]:
    """Those of ``shards`` that are not stored."""
    keys = stored_keys(arr)
    return sorted(s for s in set(shards) if shard_key(arr, s) not in keys)


def delete_shard(arr: zarr.Array, shard: int) -> None:
    sync(arr.store_path.store.delete(shard_key(arr, shard)))


def shards_of(starts: np.ndarray, lengths: np.ndarray, rows: int) -> np.ndarray:
    """Sorted unique shard indices covering the row ranges [start, start + length)."""
    if not len(starts):
        return np.zeros(0, dtype=np.int64)
    first = np.asarray(starts, dtype=np.int64) // rows
    last = (np.asarray(starts, dtype=np.int64) + np.asarray(lengths, dtype=np.int64) - 1) // rows
    return np.unique(np.concatenate([np.arange(a, b + 1) for a, b in zip(first, last, strict=True)]))
