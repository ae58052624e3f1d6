"""Summaries, consistency and integrity checks of a feature store (``pipeline store info|verify|repair``).

``verify`` lists every problem: index vs arrays vs attributes, attributes that differ from the digests the
store recorded, and (``check_data``) every damaged committed episode, by id, task and source file: a chunk
that does not decode, a missing shard, data that differs from its checksum, or none recorded, non-finite values.
``scan`` is the episode-by-episode pass behind it (it also computes the checksums ``featurestore.migrate``
records for the episodes a version-1 store committed without them).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from featurestore import integrity
from featurestore.episodes import source_key
from featurestore.persist import file_sha256
from featurestore.schema import SPLITS
from featurestore.store import FeatureStore

#: Uncompressed bytes read per block of consecutive episodes by ``scan``.
BLOCK_BYTES = 64 << 20


@dataclass(frozen=True)
class Damage:
    """One damaged (episode, array): why its rows cannot be trusted."""

    episode_id: int
    array: str
    reason: str


@dataclass
class Scan:
    """What ``scan`` found: the damage, and the checksum of every committed episode it read intact
    ([n_planned, n_arrays] in ``store.specs`` order, -1 where not computed)."""

    damage: list[Damage]
    sums: np.ndarray

    @property
    def episode_ids(self) -> list[int]:
        return sorted({d.episode_id for d in self.damage})


def scan(
    store: FeatureStore,
    decode: bool = True,
    block_bytes: int = BLOCK_BYTES,
    *,
    unhashed_is_damage: bool = True,
) -> Scan:
    """Check every committed episode of every array: its shards exist, and (``decode``) its rows decode, are
    finite and match the checksum recorded at commit; one without a checksum is damaged unless
    ``unhashed_is_damage`` is false (a version-1 store being upgraded). Reads blocks of consecutive episodes, and
    an episode on its own only where its block does not decode."""
    eps = store.episodes()
    recorded = store.checksums
    sums = np.full((len(store.committed), len(store.specs)), integrity.NO_CHECKSUM, dtype=np.int64)
    damage: list[Damage] = []
    order = np.argsort(eps.start, kind="stable")
    for column, (name, spec) in enumerate(store.specs.items()):
        arr = store.array(name)
        rows = integrity.shard_rows(arr)
        missing = set(store.missing_shards(name))
        for block in _blocks(eps.start[order], eps.length[order], spec.row_bytes, block_bytes):
            ids, starts, lengths = eps.id[order][block], eps.start[order][block], eps.length[order][block]
            lo, hi = int(starts[0]), int(starts[-1] + lengths[-1])
            data = None
            if decode:
                try:
                    data = arr[lo:hi]
                except Exception:  # some chunk of the block is damaged: read its episodes one by one
                    data = None
            for i, s, n in zip(ids.tolist(), starts.tolist(), lengths.tolist(), strict=True):
                gone = [m for m in integrity.shards_of([s], [n], rows).tolist() if m in missing]
                if gone:
                    key = integrity.shard_key(arr, gone[0])
                    damage.append(Damage(i, name, f"shard {key} is missing (its rows read back as zeros)"))
                    continue
                if not decode:
                    continue
                if data is not None:
                    values = data[s - lo : s - lo + n]
                else:
                    try:
                        values = arr[s : s + n]
                    except Exception as err:
                        damage.append(Damage(i, name, f"does not decode ({integrity.describe_error(err)})"))
                        continue
                if values.dtype.kind == "f" and not (finite := integrity.finite(values)).all():
                    step = int(np.argwhere(~finite)[0][0])
                    damage.append(Damage(i, name, f"holds non-finite values (first at step {step})"))
                    continue
                sums[i, column] = integrity.checksum(values)
                want = recorded[i, column]
                if want != integrity.NO_CHECKSUM and sums[i, column] != want:
                    damage.append(Damage(i, name, "differs from the checksum recorded at commit"))
                elif want == integrity.NO_CHECKSUM and unhashed_is_damage:
                    damage.append(Damage(i, name, "has no checksum (the index's checksum table is damaged?)"))
    damage.sort(key=lambda d: (d.episode_id, list(store.specs).index(d.array)))
    return Scan(damage, sums)


def _blocks(starts: np.ndarray, lengths: np.ndarray, row_bytes: int, block_bytes: int) -> Iterator[slice]:
    """Slices of consecutive episodes (sorted by start) spanning at most ``block_bytes`` (one episode at
    least)."""
    first = 0
    for j in range(1, len(starts) + 1):
        if j == len(starts) or (starts[j] + lengths[j] - starts[first]) * row_bytes > block_bytes:
            yield slice(first, j)
            first = j


def summary(store: FeatureStore) -> dict[str, Any]:
    """Episodes, steps, tasks and sizes of a store, JSON-able."""
    eps = store.episodes()
    stored = store.stored_bytes()
    steps = int(eps.length.sum()) if len(eps) else 0
    tasks = []
    for i, task in enumerate(store.tasks):
        mask = eps.task_id == i
        tasks.append(
            {
                "id": i,
                "name": task.name,
                "suite": task.suite,
                "split": task.split,
                "instruction": task.instruction,
                "episodes": int(mask.sum()),
                "steps": int(eps.length[mask].sum()),
            }
        )
    return {
        "url": store.url,
        "kind": store.attrs.get("kind"),
        "fingerprint": store.fingerprint,
        "episodes": len(eps),
        "episodes_planned": len(store.committed),
        "complete": store.complete,
        "steps": steps,
        "arrays": {
            name: {"shape_tail": list(spec.shape_tail), "dtype": spec.dtype, "stored_bytes": stored[name]}
            for name, spec in store.specs.items()
        },
        "bytes_per_step": store.row_bytes(),
        "stored_bytes_per_step": sum(stored.values()) / max(1, store.n_steps),
        "total_stored_bytes": sum(stored.values()),
        "tasks": tasks,
    }


def verify(
    store: FeatureStore, check_data: bool = True, check_sources: bool = False, block: int = BLOCK_BYTES
) -> list[str]:
    """Problems found (empty list: consistent): index vs arrays vs attributes, attribute digests, checksum
    coverage, damaged episodes (``check_data``: every episode decoded and hashed; without it, only missing
    shards), optionally the source files' hashes."""
    problems: list[str] = []
    eps = store.episodes(committed_only=False)
    attrs = store.attrs
    if len(eps):
        expected_starts = np.concatenate([[0], np.cumsum(eps.length)[:-1]])
        if not np.array_equal(eps.start, expected_starts):
            problems.append("episode index: starts are not contiguous from 0 in planning order")
        if (eps.length <= 0).any():
            problems.append(
                f"episode index: non-positive lengths at episodes {np.flatnonzero(eps.length <= 0)[:5]}"
            )
        bad_tasks = (eps.task_id < 0) | (eps.task_id >= len(store.tasks))
        if bad_tasks.any():
            problems.append(
                f"episode index: unknown task ids at episodes {np.flatnonzero(bad_tasks)[:5].tolist()}"
            )
        keys = [
            source_key(f, k) for f, k in zip(eps.source_file.tolist(), eps.demo_key.tolist(), strict=True)
        ]
        if len(set(keys)) != len(keys):
            problems.append("episode index: duplicate (source file, demo key) rows")
        if missing := set(eps.source_file.tolist()) - set(store.sources):
            problems.append(f"attributes: source file(s) without a hash: {sorted(missing)[:3]}")
    uncommitted = np.flatnonzero(~store.committed)
    if len(uncommitted):
        problems.append(
            f"{len(uncommitted)} planned episode(s) not committed (interrupted encode? re-run it): "
            f"ids {uncommitted[:5].tolist()}"
        )
    for name, spec in store.specs.items():
        arr = store.array(name)
        if tuple(arr.shape[1:]) != spec.shape_tail or np.dtype(arr.dtype) != np.dtype(spec.dtype):
            problems.append(
                f"array {name!r}: shape {arr.shape} dtype {arr.dtype} differ from attributes {spec}"
            )
        if arr.shape[0] != store.n_steps:
            problems.append(f"array {name!r}: {arr.shape[0]} rows, the index covers {store.n_steps}")
    language = store.task_language
    if language.shape != (len(store.tasks), int(attrs["language_dim"])):
        problems.append(
            f"task table: language embeddings {language.shape}, expected ({len(store.tasks)}, "
            f"{attrs['language_dim']})"
        )
    for task in store.tasks:
        if task.split not in SPLITS:
            problems.append(f"task table: task {task.name!r} has split {task.split!r}")
    if "token_layout" in attrs and "latents" in store.specs:
        m, e = store.specs["latents"].shape_tail
        if len(attrs["token_layout"]) != m or attrs.get("M") != m or attrs.get("E") != e:
            problems.append(
                f"attributes: M/E/token_layout {attrs.get('M')}/{attrs.get('E')}/{attrs['token_layout']} "
                f"disagree with latents {store.specs['latents'].shape_tail}"
            )
    problems += _integrity_problems(store)
    found = scan(store, decode=check_data, block_bytes=block)
    for d in found.damage:
        problems.append(f"{store.describe(d.episode_id)}: array {d.array!r} {d.reason}")
    if found.damage:
        ids = found.episode_ids
        problems.append(
            f"{len(ids)} damaged episode(s), ids {ids[:20]}{' ...' if len(ids) > 20 else ''}: "
            f"`pipeline store repair {store.url}` re-encodes exactly them"
        )
    if check_sources:
        for path, digest in store.sources.items():
            if not Path(path).is_file():
                problems.append(f"source file {path} is missing")
            elif file_sha256(path) != digest:
                problems.append(f"source file {path} changed since encoding (sha256 differs)")
    return problems


def _integrity_problems(store: FeatureStore) -> list[str]:
    """Attributes that differ from their digests or have none (committed episodes without a checksum are
    ``scan``'s: damaged)."""
    attrs = store.attrs
    if not isinstance(attrs.get(integrity.ATTR), dict):
        return ["attributes: the integrity record (attribute digests) is missing: removed or edited by hand?"]
    changed, unsealed = integrity.attr_problems(attrs)
    problems = [f"attributes: {p}" for p in changed]
    if unsealed:
        problems.append(
            f"attributes: no digest recorded for {unsealed}: written outside the store, not by it (edited by hand?)"
        )
    return problems
