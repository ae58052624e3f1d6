"""The feature store's schema: what a step array and a task row are (``ArraySpec``, ``TaskInfo``), the episode
index's and task table's columns, and the empty zarr group ``build`` lays out (``featurestore.store``'s
docstring draws it). One owner for the layout, so the store that writes it and the readers that check it agree."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import zarr

from featurestore import integrity
from featurestore.errors import InputError, StoreError, version_refusal

#: The store layout this code writes and reads (root attribute ``schema_version``). Version 2 holds a checksum of
#: every committed episode and a digest of every root attribute the store wrote; version 1 could lack both (a
#: store made before checksums, or episodes committed before them). ``pipeline migrate`` upgrades
#: (``featurestore.migrate``).
SCHEMA_VERSION = 2
SPLITS = ("base", "lifelong")
#: Root attributes the store writes itself; creators' attrs may not set them.
RESERVED_ATTRS = frozenset(
    {"schema_version", "fingerprint", "arrays", "sources", "language_dim", integrity.ATTR}
)
#: Columns of the episode index (group ``index``) and their dtypes.
INDEX_COLUMNS = {
    "start": "int64",
    "length": "int64",
    "task_id": "int32",
    "success": "int8",
    "committed": "bool",
    "source_file": str,
    "demo_key": str,
}
#: String columns of the task table (group ``tasks``; ``tasks/language`` holds the embeddings).
TASK_COLUMNS = ("name", "suite", "instruction", "split")
#: ``index/success`` of an episode whose outcome is not known.
SUCCESS_UNKNOWN = -1
#: Array path (in ``index``) of the per-episode checksums [n_planned, n_arrays] int64 (-1: none recorded).
CHECKSUM_PATH = "checksum"
_INDEX_CHUNK = 4096
#: Codecs after the serializer of every index and task-table array (checksummed like the data arrays).
_TABLE_COMPRESSORS = (zarr.codecs.ZstdCodec(level=0), zarr.codecs.Crc32cCodec())


@dataclass(frozen=True)
class ArraySpec:
    """A per-step array: each step holds an array of ``shape_tail`` and ``dtype``."""

    shape_tail: tuple[int, ...]
    dtype: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "shape_tail", tuple(int(s) for s in self.shape_tail))
        object.__setattr__(self, "dtype", np.dtype(self.dtype).name)

    @property
    def row_bytes(self) -> int:
        """Uncompressed bytes of one step."""
        return int(np.prod(self.shape_tail, dtype=np.int64)) * np.dtype(self.dtype).itemsize


@dataclass(frozen=True)
class TaskInfo:
    """A row of the task table (the language embedding is kept beside it, in ``tasks/language``)."""

    name: str
    suite: str
    instruction: str
    split: str

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise InputError(f"task {self.name!r}: split must be one of {SPLITS}, got {self.split!r}")


def build(
    url: str,
    arrays: Mapping[str, ArraySpec],
    attrs: Mapping[str, Any],
    fingerprint: str,
    language_dim: int,
    chunk_bytes: int,
    chunks_per_shard: int,
) -> None:
    """Write an empty store at ``url``: the arrays, index and task table with no rows, the root attributes last."""
    group = zarr.open_group(url, mode="w")
    # crc32c after blosc: every inner chunk is checked when it is decoded (the shard index has its own)
    compressors = (
        zarr.codecs.BloscCodec(cname="zstd", clevel=3, shuffle="shuffle"),
        zarr.codecs.Crc32cCodec(),
    )
    for name, spec in arrays.items():
        rows = max(1, chunk_bytes // max(1, spec.row_bytes))
        group.create_array(
            name,
            shape=(0, *spec.shape_tail),
            chunks=(rows, *spec.shape_tail),
            shards=(rows * chunks_per_shard, *spec.shape_tail),
            dtype=spec.dtype,
            compressors=compressors,
            fill_value=0,
        )
    index = group.create_group("index")
    for col, dtype in INDEX_COLUMNS.items():
        index.create_array(
            col, shape=(0,), chunks=(_INDEX_CHUNK,), dtype=dtype, compressors=_TABLE_COMPRESSORS
        )
    create_checksum_array(index, list(arrays))
    index.attrs["n_planned"] = 0
    tasks = group.create_group("tasks")
    for col in TASK_COLUMNS:
        tasks.create_array(col, shape=(0,), chunks=(1024,), dtype=str, compressors=_TABLE_COMPRESSORS)
    tasks.create_array(
        "language",
        shape=(0, language_dim),
        chunks=(1024, language_dim),
        dtype="float32",
        compressors=_TABLE_COMPRESSORS,
    )
    root = {
        **dict(attrs),
        "arrays": {n: {"shape_tail": list(s.shape_tail), "dtype": s.dtype} for n, s in arrays.items()},
        "fingerprint": fingerprint,
        "language_dim": int(language_dim),
        "sources": {},
        "schema_version": SCHEMA_VERSION,
    }
    group.attrs.update({**root, integrity.ATTR: integrity.new_record(root)})


def check_version(url: str, version: Any) -> None:
    """``StoreError`` naming ``url`` unless ``version`` (the root's ``schema_version``) is ``SCHEMA_VERSION``: an
    older one says how to upgrade the store, a newer one that a newer version of this code made it."""
    if version is None:
        raise StoreError(
            f"{url}: not a feature store (no schema_version attribute; an interrupted creation?)"
        )
    if why := version_refusal(url, url, "feature store of schema version", version, SCHEMA_VERSION):
        raise StoreError(why)


def create_checksum_array(index: zarr.Group, names: list[str]) -> zarr.Array:
    """``index/checksum`` with no rows, one column per array of ``names`` (recorded in its attributes)."""
    table = index.create_array(
        CHECKSUM_PATH,
        shape=(0, len(names)),
        chunks=(_INDEX_CHUNK, len(names)),
        dtype="int64",
        fill_value=integrity.NO_CHECKSUM,
        compressors=_TABLE_COMPRESSORS,
    )
    table.attrs.update({"arrays": list(names), "algorithm": integrity.ALGORITHM})
    return table
