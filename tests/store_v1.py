"""A feature store as the code of schema version 1 left it, made from a current one, for the tests of `pipeline
migrate`: ``schema_version`` 1 and its integrity record of that time (a ``complete`` flag), and where asked, as
a store made before checksums (no checksum table, no integrity record) or before `pipeline encode`'s records
(those attributes absent)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import zarr

from featurestore import integrity


def rewrite_as_v1(path: Path, *, checksums: bool = True, without: Iterable[str] = ()) -> None:
    """Rewrite the store at ``path`` in version 1, in place; ``checksums=False``: as made before checksums;
    ``without``: root attributes it was made before."""
    group = zarr.open_group(str(path), mode="r+")
    attrs = {k: v for k, v in group.attrs.asdict().items() if k not in set(without) | {integrity.ATTR}}
    attrs["schema_version"] = 1
    if checksums:
        digests = {k: integrity.attr_digest(v) for k, v in attrs.items()}
        attrs[integrity.ATTR] = {
            "version": 1,
            "episode_checksum": "crc32c",
            "complete": True,
            "attrs": digests,
        }
    else:
        del group["index"]["checksum"]
    group.attrs.put(attrs)
