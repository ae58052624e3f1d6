"""The version 1 -> 2 upgrade of a store `pipeline encode` made: ``featurestore.migrate`` (checksums, attribute
digests, the version) plus the records the encode job keeps in its stores, each given the value the code of
version 1 assumed where a store lacked it:

- ``demos`` (demonstrations per base / lifelong task): every demo of each file, "all" / "all" (the job encoded
  every demo before it selected and recorded counts);
- ``demo_format`` and ``proprio_parts``: HDF5 demonstrations holding every proprio part (``PROPRIO_PARTS``; the
  only source before LeRobot's);
- ``render_lod``: ``full`` (every frame was rendered at full detail before render LODs existed).

So the readers find every record in every store of a ``kind``; a store that `pipeline encode` did not make (no
``kind`` attribute, e.g. one a user built with ``FeatureStore.create``) gets none.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from featurestore.migrate import StoreUpgrade, migrate_store
from featurestore.persist import to_dict
from train.config import PROPRIO_PARTS
from train.protocols import DemoCounts

#: The records a version-1 store of a ``kind`` lacked when it was made before them, and the values assumed then.
ASSUMED_RECORDS: dict[str, Any] = {
    "demos": to_dict(DemoCounts(base=None, lifelong=None)),
    "demo_format": {"format": "hdf5"},
    "proprio_parts": list(PROPRIO_PARTS),
    "render_lod": "full",
}


def encode_records(attrs: Mapping[str, Any]) -> dict[str, Any]:
    """The records ``attrs`` (a version-1 store's root attributes) lacks, with the values assumed for them."""
    if "kind" not in attrs:
        return {}
    return {key: value for key, value in ASSUMED_RECORDS.items() if key not in attrs}


def migrate_encoded_store(url: str | os.PathLike) -> StoreUpgrade | None:
    """Upgrade the store at ``url`` in place; None when it is already current."""
    return migrate_store(url, encode_records)
