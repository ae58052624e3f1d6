"""Every array of a zarr store as read back, and an array-by-array comparison of two stores."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr


def zarr_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every array of the zarr store at ``path``, by its path in the store."""
    found = {}

    def walk(group: zarr.Group, prefix: str) -> None:
        for name, member in group.members():
            if isinstance(member, zarr.Group):
                walk(member, f"{prefix}{name}/")
            else:
                found[f"{prefix}{name}"] = member[...]

    walk(zarr.open_group(str(path), mode="r"), "")
    return found


def assert_same_arrays(path: Path, reference: Path) -> None:
    """The same arrays, each of the same dtype and values (the data, index and checksum tables)."""
    got, want = zarr_arrays(path), zarr_arrays(reference)
    assert sorted(got) == sorted(want)
    for name, array in want.items():
        assert got[name].dtype == array.dtype and np.array_equal(got[name], array, equal_nan=True), name
