"""The feature store: a zarr v3 group of named per-step arrays concatenated over episodes.

Layout (``url`` is a local path or any fsspec URL zarr opens, e.g. ``memory://name``)::

    zarr.json                 root attributes: schema version, fingerprint, arrays, user attrs
                              (E, M, token layout, producing config), sources {file: sha256}
    <name>                    one array per step quantity, [N, *shape_tail], chunked along time
                              (inner chunks of ~1 MB, several per shard; blosc-zstd, shuffle)
    index/{start, length, task_id, success, committed, source_file, demo_key}
                              the episode index, one row per planned episode; ``n_planned`` attribute
    tasks/{name, suite, instruction, split}, tasks/language [T, D]
                              the task table; ``language`` is the task's reference embedding

Consistency: episodes are *planned* first (rows appended, arrays grown, ``n_planned`` written last), then
their data is written, then their checksums (``index/checksum``), then their ``committed`` flag is set. Every key write is atomic (zarr's LocalStore
writes a temporary and renames; object stores put whole objects), so a crash at any point leaves a store
whose committed episodes are complete; readers see only committed episodes. Re-planning the same episodes
(same source file and demo key) returns the same ids and offsets, which is what makes re-runs resume.

Integrity (``featurestore.integrity``): chunks carry crc32c, committed episodes a checksum per array, the
store's attributes a digest each. Readers raise ``StoreDamaged`` (naming the store and the array) on a chunk
that does not decode, a missing shard, or (``load``) an episode whose data differs from its checksum;
``featurestore.verify`` lists every damaged episode and ``invalidate`` un-commits them for re-encoding.
Non-finite values are refused by ``write_episode``: they never enter a store.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from featurestore import integrity, schema
from featurestore.damage import damaged_episodes, decoding, rebuild_shard
from featurestore.episodes import EpisodeMeta, EpisodeTable, source_key
from featurestore.errors import (
    FingerprintMismatch,
    InputError,
    StoreDamaged,
    StoreError,
    file_in_the_way,
    naming,
)
from featurestore.schema import (
    CHECKSUM_PATH,
    INDEX_COLUMNS,
    RESERVED_ATTRS,
    TASK_COLUMNS,
    ArraySpec,
    TaskInfo,
)

log = logging.getLogger(__name__)


def _is_url(url: str | os.PathLike) -> bool:
    return "://" in str(url)


def _exists(url: str | os.PathLike) -> bool:
    if _is_url(url):
        try:
            zarr.open_group(str(url), mode="r")
            return True
        except (FileNotFoundError, zarr.errors.GroupNotFoundError, KeyError):
            return False
    return (Path(url) / "zarr.json").exists()


class FeatureStore:
    """A store of per-step arrays with an episode index and a task table. Build with ``create`` or ``open``."""

    def __init__(self, group: zarr.Group, url: str, mode: str, upgrading: bool = False) -> None:
        self._group = group
        self.url = url
        self.mode = mode
        self._cache: dict[str, np.ndarray] = {}
        attrs = dict(group.attrs)
        if not upgrading:
            schema.check_version(url, attrs.get("schema_version"))
        self.specs: dict[str, ArraySpec] = {
            name: ArraySpec(tuple(s["shape_tail"]), s["dtype"]) for name, s in attrs["arrays"].items()
        }
        self.refresh()

    # ---------------------------------------------------------------- creation and opening
    @staticmethod
    def exists(url: str | os.PathLike) -> bool:
        """True when a zarr group is at ``url`` (it may still fail ``open``'s checks)."""
        return _exists(url)

    @classmethod
    def create(
        cls,
        url: str | os.PathLike,
        arrays: Mapping[str, ArraySpec],
        attrs: Mapping[str, Any],
        *,
        fingerprint: str,
        language_dim: int,
        chunk_bytes: int = 1 << 20,
        chunks_per_shard: int = 8,
        overwrite: bool = False,
    ) -> FeatureStore:
        """Create an empty store; ``attrs`` (JSON-able) hold E, M, token layout, the producing config.

        A local store is built under a temporary name and renamed into place, so it is never half-created;
        elsewhere the root attributes are written last and ``open`` refuses a store without them.
        """
        url_s = str(url)
        if not arrays:
            raise InputError(f"{url_s}: a store needs at least one array")
        if _exists(url_s) and not overwrite:
            raise StoreError(f"{url_s}: a store already exists there (open it with mode='a' to append)")
        if not _is_url(url_s) and (blocker := file_in_the_way(Path(url_s))) is not None:
            raise StoreError(
                f"{blocker}: a regular file, not a directory: a store is a directory; remove the file or "
                "choose another store path"
            )
        if clash := RESERVED_ATTRS & set(attrs):
            raise InputError(f"{url_s}: attrs may not set reserved key(s) {sorted(clash)}")
        if _is_url(url_s):
            schema.build(url_s, arrays, attrs, fingerprint, language_dim, chunk_bytes, chunks_per_shard)
        else:
            from featurestore.persist import atomic_path

            with atomic_path(url_s) as tmp:
                schema.build(
                    str(tmp), arrays, attrs, fingerprint, language_dim, chunk_bytes, chunks_per_shard
                )
        log.info("created feature store %s with arrays %s", url_s, sorted(arrays))
        return cls.open(url_s, mode="a")

    @classmethod
    def open(
        cls,
        url: str | os.PathLike,
        mode: str = "r",
        fingerprint: str | None = None,
        *,
        upgrading: bool = False,
    ) -> FeatureStore:
        """Open an existing store, read-only (``"r"``) or for appending (``"a"``).

        With ``fingerprint``, refuse (``FingerprintMismatch``) a store made by another encoder. A store of
        another schema version is refused (``schema.check_version``) unless ``upgrading``: for
        ``featurestore.migrate``, which has given it the checksum table this class reads.
        """
        url_s = str(url)
        if mode not in ("r", "a"):
            raise InputError(f"mode must be 'r' or 'a', got {mode!r}")
        if not _exists(url_s):
            if _is_url(url_s):
                what = "no zarr group at that URL"
            elif (blocker := file_in_the_way(Path(url_s))) is not None:
                what = "a regular file" if blocker == Path(url_s) else f"{blocker} is a regular file"
            else:
                what = "a directory without zarr.json" if Path(url_s).is_dir() else "no such directory"
            raise StoreError(
                f"{url_s}: no feature store there ({what}); pass the store directory `pipeline encode --store` "
                "wrote"
            )
        try:
            group = zarr.open_group(url_s, mode="r" if mode == "r" else "r+")
        except Exception as err:  # zarr raises several types for malformed metadata
            raise StoreError(f"{url_s}: cannot open as a zarr group: {err}") from err
        store = cls(group, url_s, mode, upgrading)
        if fingerprint is not None:
            store.check_fingerprint(fingerprint)
        return store

    def check_fingerprint(self, fingerprint: str) -> None:
        """Raise ``FingerprintMismatch`` unless this store was made by the encoder with ``fingerprint``, and
        ``StoreDamaged`` if the store's fingerprint attribute is not the one it recorded."""
        if integrity.attr_digest(self.fingerprint) != self._integrity_record()["attrs"].get("fingerprint"):
            raise StoreDamaged(
                f"{self.url}: the fingerprint attribute differs from the one the store recorded (edited by "
                "hand?); its latents cannot be attributed to an encoder: re-encode into a new store"
            )
        if fingerprint != self.fingerprint:
            raise FingerprintMismatch(
                f"{self.url}: encoder fingerprint {fingerprint[:16]}... differs from the store's "
                f"{self.fingerprint[:16]}...; refusing to mix latents of different encoders "
                "(write to a new store)"
            )

    # ---------------------------------------------------------------- metadata
    @property
    def attrs(self) -> dict[str, Any]:
        """All root attributes (schema version, fingerprint, arrays, sources, and the creator's attrs)."""
        return dict(self._group.attrs)

    def record(self, name: str) -> Any:
        """Root attribute ``name``, one that the command which made the store records (`pipeline encode`:
        ``render_lod``, ``proprio_parts``, ``demos``, ...); ``StoreError`` naming the store when it has none."""
        attrs = self._group.attrs
        if name not in attrs:
            raise StoreError(
                f"{self.url}: no {name!r} attribute: not a store `pipeline encode` made (kind "
                f"{attrs.get('kind')!r})"
            )
        return attrs[name]

    @property
    def fingerprint(self) -> str:
        return str(self._group.attrs["fingerprint"])

    @property
    def sources(self) -> dict[str, str]:
        """Source files and their SHA-256."""
        return dict(self._group.attrs.get("sources", {}))

    def add_sources(self, hashes: Mapping[str, str]) -> None:
        """Record source files with their SHA-256; a known file with another hash is refused."""
        self._writable()
        known = self.sources
        for path, digest in hashes.items():
            if path in known and known[path] != digest:
                raise StoreError(
                    f"{self.url}: source file {path} changed since it was encoded "
                    f"(sha256 {digest[:12]} vs {known[path][:12]}); write to a new store"
                )
            known[path] = digest
        self._write_attrs({"sources": known})

    def refresh(self) -> None:
        """Re-read the episode index and the task table (after another process wrote to the store)."""
        index = self._group["index"]
        n = int(index.attrs["n_planned"])
        with decoding(self.url, "the episode index"):
            self._index = {col: index[col][:n] for col in INDEX_COLUMNS}
            self._index["committed"] = self._index["committed"].astype(bool)
            table = index[CHECKSUM_PATH]
            order = list(table.attrs["arrays"])
            sums = table[:n]
            self._checksums = np.stack([sums[:, order.index(name)] for name in self.specs], axis=1)
        tasks = self._group["tasks"]
        t = tasks["name"].shape[0]
        with decoding(self.url, "the task table"):
            columns = [tasks[col][:t] for col in TASK_COLUMNS]
            self._language = tasks["language"][:t]
        self._tasks = [TaskInfo(*(str(v) for v in row)) for row in zip(*columns, strict=True)]
        self._cache.clear()
        self._missing: dict[str, list[int]] = {}

    @property
    def n_steps(self) -> int:
        """Rows of every per-step array (planned episodes included, committed or not)."""
        return int(self._index["start"][-1] + self._index["length"][-1]) if len(self._index["start"]) else 0

    @property
    def tasks(self) -> list[TaskInfo]:
        return list(self._tasks)

    @property
    def task_language(self) -> np.ndarray:
        """[T, D] float32 language (reference) embedding per task id."""
        return self._language.copy()

    def task_id(self, name: str) -> int:
        for i, task in enumerate(self._tasks):
            if task.name == name:
                return i
        raise InputError(f"{self.url}: no task named {name!r} (known: {[t.name for t in self._tasks]})")

    def episodes(self, committed_only: bool = True) -> EpisodeTable:
        """The episode index; by default only episodes whose data is complete."""
        idx = self._index
        table = EpisodeTable(
            id=np.arange(len(idx["start"]), dtype=np.int64),
            start=idx["start"],
            length=idx["length"],
            task_id=idx["task_id"],
            success=idx["success"],
            source_file=idx["source_file"],
            demo_key=idx["demo_key"],
        )
        return table.select(idx["committed"]) if committed_only else table

    @property
    def committed(self) -> np.ndarray:
        """Bool per planned episode: its data is written."""
        return self._index["committed"].copy()

    @property
    def complete(self) -> bool:
        """Every planned episode is committed."""
        return bool(self._index["committed"].all())

    @property
    def checksums(self) -> np.ndarray:
        """[n_planned, n_arrays] int64 checksum per planned episode and array (columns in ``specs`` order,
        -1: none recorded, an episode not committed yet)."""
        return self._checksums.copy()

    # ---------------------------------------------------------------- writing
    def _writable(self) -> None:
        if self.mode != "a":
            raise StoreError(f"{self.url}: opened read-only")

    def set_attrs(self, values: Mapping[str, Any]) -> None:
        """Add root attributes (JSON values); the reserved ones the store keeps itself are refused."""
        self._writable()
        if reserved := RESERVED_ATTRS & set(values):
            raise StoreError(f"{self.url}: attribute(s) {sorted(reserved)} are kept by the store itself")
        self._write_attrs(values)

    def _integrity_record(self) -> dict[str, Any]:
        """The root's integrity record; ``StoreDamaged`` when it was removed or is not a record."""
        record = self._group.attrs.get(integrity.ATTR)
        if not isinstance(record, dict) or not isinstance(record.get("attrs"), dict):
            raise StoreDamaged(
                f"{self.url}: the integrity record (attribute {integrity.ATTR!r}) is missing or malformed (edited by "
                "hand?); the store's attributes cannot be checked: re-encode into a new store"
            )
        return record

    def _write_attrs(self, values: Mapping[str, Any]) -> None:
        """Write root attributes together with their digests (one write of the group's metadata)."""
        record = integrity.resealed(self._integrity_record(), values)
        with self._writing("writing its attributes"):
            self._group.attrs.update({**dict(values), integrity.ATTR: record})

    def add_task(self, task: TaskInfo, language: np.ndarray) -> int:
        """Add a task (or find it: same name, instruction, suite and embedding) and return its id."""
        self._writable()
        language = np.asarray(language, dtype=np.float32)
        dim = int(self._group.attrs["language_dim"])
        if language.shape != (dim,):
            raise InputError(
                f"task {task.name!r}: language embedding shape {language.shape}, expected ({dim},)"
            )
        for i, known in enumerate(self._tasks):
            if known.name == task.name:
                if known != task or not np.array_equal(self._language[i], language):
                    raise StoreError(
                        f"{self.url}: task {task.name!r} is already stored with other metadata or embedding"
                    )
                return i
        tasks = self._group["tasks"]
        t = len(self._tasks)
        with self._writing(f"adding task {task.name!r}"):
            tasks["language"].resize((t + 1, dim))
            tasks["language"][t] = language
            for col in (*TASK_COLUMNS[1:], TASK_COLUMNS[0]):  # name last: a task exists once it is written
                arr = tasks[col]
                arr.resize((t + 1,))
                arr[t] = getattr(task, col)
        self.refresh()
        return t

    def plan(self, episodes: Sequence[EpisodeMeta]) -> np.ndarray:
        """Reserve rows for ``episodes`` (in order) and return their ids.

        An episode already planned (same source file and demo key) keeps its id and offset; new ones are laid
        out after the current end. Same input, same layout: this is what lets a re-run resume.
        """
        self._writable()
        idx = self._index
        pairs = zip(idx["source_file"], idx["demo_key"], strict=True)
        known = {source_key(f, k): i for i, (f, k) in enumerate(pairs)}
        ids = np.empty(len(episodes), dtype=np.int64)
        new: list[EpisodeMeta] = []
        for j, ep in enumerate(episodes):
            if ep.length <= 0:
                raise InputError(f"{ep.source_file}:{ep.demo_key}: empty episode (length {ep.length})")
            if not 0 <= ep.task_id < len(self._tasks):
                raise InputError(f"{ep.source_file}:{ep.demo_key}: unknown task id {ep.task_id}")
            key = source_key(ep.source_file, ep.demo_key)
            if key in known:
                i = known[key]
                if idx["length"][i] != ep.length or idx["task_id"][i] != ep.task_id:
                    raise StoreError(
                        f"{self.url}: episode {ep.source_file}:{ep.demo_key} was planned with length "
                        f"{idx['length'][i]} task {idx['task_id'][i]}, now {ep.length} task {ep.task_id}"
                    )
                ids[j] = i
            else:
                known[key] = len(idx["start"]) + len(new)
                ids[j] = known[key]
                new.append(ep)
        if new:
            with self._writing(f"planning {len(new)} episode(s) in the index"):
                self._append_rows(new)
        return ids

    def _append_rows(self, new: list[EpisodeMeta]) -> None:
        n0, end = len(self._index["start"]), self.n_steps
        lengths = np.array([e.length for e in new], dtype=np.int64)
        starts = end + np.concatenate([[0], np.cumsum(lengths)[:-1]])
        total = int(end + lengths.sum())
        for name, spec in self.specs.items():
            self._group[name].resize((total, *spec.shape_tail))
        cols = {
            "start": starts,
            "length": lengths,
            "task_id": np.array([e.task_id for e in new], dtype=np.int32),
            "success": np.array(
                [schema.SUCCESS_UNKNOWN if e.success is None else int(e.success) for e in new], dtype=np.int8
            ),
            "committed": np.zeros(len(new), dtype=bool),
            "source_file": np.array([e.source_file for e in new], dtype=object),
            "demo_key": np.array([e.demo_key for e in new], dtype=object),
        }
        index = self._group["index"]
        n1 = n0 + len(new)
        for col, values in cols.items():
            index[col].resize((n1,))
            index[col][n0:n1] = values
        table = self._checksum_table()
        table.resize((n1, table.shape[1]))
        table[n0:n1] = integrity.NO_CHECKSUM
        index.attrs["n_planned"] = n1  # the commit point of the plan
        self.refresh()

    def _checksum_table(self) -> zarr.Array:
        """``index/checksum``: the per-episode checksums, one column per array (order in its attributes)."""
        return self._group["index"][CHECKSUM_PATH]

    def write_episode(self, episode_id: int, data: Mapping[str, np.ndarray]) -> None:
        """Write every array of a planned episode, then mark it committed."""
        self._writable()
        if not 0 <= episode_id < len(self._index["start"]):
            raise InputError(f"{self.url}: episode id {episode_id} is not planned")
        start = int(self._index["start"][episode_id])
        length = int(self._index["length"][episode_id])
        where = f"{self._index['source_file'][episode_id]}:{self._index['demo_key'][episode_id]}"
        if missing := set(self.specs) - set(data):
            raise InputError(f"{where}: missing array(s) {sorted(missing)}")
        if extra := set(data) - set(self.specs):
            raise InputError(f"{where}: array(s) {sorted(extra)} are not in the store")
        checked = {}
        for name, spec in self.specs.items():
            value = np.asarray(data[name])
            if value.shape != (length, *spec.shape_tail):
                raise InputError(
                    f"{where}: array {name!r} has shape {value.shape}, expected {(length, *spec.shape_tail)}"
                )
            if not np.can_cast(value.dtype, spec.dtype, casting="same_kind"):
                raise InputError(f"{where}: array {name!r} has dtype {value.dtype}, store holds {spec.dtype}")
            with np.errstate(over="ignore"):  # a value out of the dtype's range becomes inf: refused below
                checked[name] = value.astype(spec.dtype, copy=False)
            if checked[name].dtype.kind == "f" and not (finite := integrity.finite(checked[name])).all():
                raise InputError(
                    f"{where}: array {name!r} holds non-finite values ({_first_bad(finite)}; "
                    f"{int((~finite).sum())} value(s)); refusing to write them into {self.url}"
                )
        sums = {name: integrity.checksum(value) for name, value in checked.items()}
        with self._writing(f"writing {self.describe(episode_id)}; the episodes committed before it are kept"):
            for name, value in checked.items():
                self.array(name)[start : start + length] = value
            table = self._checksum_table()
            order = list(table.attrs["arrays"])
            table[episode_id] = [sums[name] for name in order]
            self._checksums[episode_id] = [sums[name] for name in self.specs]
            committed = self._group["index"]["committed"]
            committed[episode_id] = True
        self._index["committed"][episode_id] = True
        self._cache.clear()
        self._missing.clear()

    def append_episode(self, meta: EpisodeMeta, data: Mapping[str, np.ndarray]) -> int:
        """Plan one episode and write it; returns its id."""
        (episode_id,) = self.plan([meta])
        self.write_episode(int(episode_id), data)
        return int(episode_id)

    # ---------------------------------------------------------------- reading
    def steps_of(
        self, task_ids: Iterable[int] | None = None, episode_ids: Iterable[int] | None = None
    ) -> np.ndarray:
        """Sorted global step indices of the committed episodes of ``task_ids`` and/or ``episode_ids``.

        With neither, every committed step.
        """
        eps = self.episodes()
        mask = np.ones(len(eps), dtype=bool)
        if task_ids is not None:
            mask &= np.isin(eps.task_id, np.fromiter(task_ids, dtype=np.int64))
        if episode_ids is not None:
            wanted = np.fromiter(episode_ids, dtype=np.int64)
            if bad := set(wanted.tolist()) - set(eps.id.tolist()):
                raise InputError(f"{self.url}: episode id(s) {sorted(bad)[:5]} are not committed episodes")
            mask &= np.isin(eps.id, wanted)
        return eps.select(mask).steps()

    def task_of_steps(self) -> np.ndarray:
        """[n_steps] int64: the task id of every global step of a committed episode, -1 elsewhere."""
        task = np.full(self.n_steps, -1, dtype=np.int64)
        eps = self.episodes()
        for start, length, task_id in zip(eps.start, eps.length, eps.task_id, strict=True):
            task[start : start + length] = task_id
        return task

    def episode_of(self, steps: np.ndarray) -> np.ndarray:
        """Episode id of each global step; a step outside every committed episode is an ``InputError``."""
        steps = np.asarray(steps, dtype=np.int64)
        ids, ok = self.episodes().locate(steps)
        if not np.all(ok):
            raise InputError(f"{self.url}: step(s) {steps[~ok][:5].tolist()} are in no committed episode")
        return ids

    def window_index(self, steps: np.ndarray, length: int) -> np.ndarray:
        """[B, L] global indices of the window ending at each step: t-L+1 .. t, clamped at the episode start.

        Before the start the first step is repeated (ARCHITECTURE.md "Windows and padding").
        """
        if length < 1:
            raise InputError(f"window length must be >= 1, got {length}")
        steps = np.asarray(steps, dtype=np.int64).reshape(-1)
        first = self._index["start"][self.episode_of(steps)]
        offsets = np.arange(-length + 1, 1, dtype=np.int64)
        return np.maximum(steps[:, None] + offsets[None, :], first[:, None])

    def array(self, name: str) -> zarr.Array:
        """The underlying zarr array (for chunk-level access; writes keep chunks that equal the fill value,
        so a missing shard is always damage)."""
        if name not in self.specs:
            raise InputError(f"{self.url}: no array {name!r} (has {sorted(self.specs)})")
        return self._group[name].with_config({"write_empty_chunks": True})

    def load(self, name: str, check: bool = True) -> np.ndarray:
        """Read a whole array into RAM and serve later ``read`` calls from it (right for CPU-scale stores).

        The array's shards are checked to exist and every committed episode's rows against its checksum
        (``check``; CRC-32C at several GB/s): a damaged store raises ``StoreDamaged`` naming the episodes.
        """
        if name not in self._cache:
            self._check_shards(name)
            with decoding(self.url, f"array {name!r}"):
                data = self.array(name)[:]
            if check:
                self._check_episodes(name, data)
            self._cache[name] = data
        return self._cache[name]

    def read(self, name: str, index: np.ndarray) -> np.ndarray:
        """Rows ``index`` (any shape of global step indices) of array ``name``: shape [*index.shape, ...].

        Uncached reads decode only the chunks they touch: a chunk that does not decode (crc32c) or a missing
        shard raises ``StoreDamaged``; checksums are checked by ``load`` and ``featurestore.verify``.
        """
        index = np.asarray(index, dtype=np.int64)
        arr = self.array(name)
        if index.size and (index.min() < 0 or index.max() >= arr.shape[0]):
            raise InputError(f"{self.url}: index out of range [0, {arr.shape[0]}) for array {name!r}")
        flat = index.reshape(-1)
        if name in self._cache:
            out = self._cache[name][flat]
        else:
            unique, inverse = np.unique(flat, return_inverse=True)
            if not unique.size:
                out = arr[0:0]
            else:
                self._check_shards(name, unique)
                with decoding(self.url, f"array {name!r} (steps {unique[0]}..{unique[-1]})"):
                    out = arr.get_orthogonal_selection((unique,))[inverse]
        return out.reshape(*index.shape, *self.specs[name].shape_tail)

    @contextlib.contextmanager
    def _writing(self, what: str) -> Iterator[None]:
        """Re-raise an ``OSError`` of a write (disk full, permissions, a read-only file system) naming the store,
        not the chunk or metadata file inside it, and what was being written."""
        with naming(self.url, what):
            yield

    def check_complete(self) -> None:
        """``StoreError`` unless every planned episode is committed: a store whose ``pipeline encode`` (or the
        ``pipeline pretrain`` that built it) was stopped before it finished holds only part of its demos."""
        missing = np.flatnonzero(~self._index["committed"])
        if len(missing):
            raise StoreError(
                f"{self.url}: incomplete store: {len(missing)} of {len(self._index['committed'])} planned "
                f"episode(s) are not committed (ids {missing[:5].tolist()}{' ...' if len(missing) > 5 else ''}; "
                "an interrupted encode?); re-run the `pipeline encode` that made it to finish it "
                f"(`pipeline store verify {self.url}` lists them)"
            )

    # ---------------------------------------------------------------- integrity
    def describe(self, episode_id: int) -> str:
        """``episode ID (task 'NAME', FILE:DEMO)``: how errors and ``verify`` name an episode."""
        idx = self._index
        task = int(idx["task_id"][episode_id])
        name = self._tasks[task].name if 0 <= task < len(self._tasks) else f"#{task}"
        return f"episode {episode_id} (task {name!r}, {idx['source_file'][episode_id]}:{idx['demo_key'][episode_id]})"

    def missing_shards(self, name: str) -> list[int]:
        """Shards of array ``name`` that hold rows of committed episodes but are not stored (cached per
        array until the next write or ``refresh``; one listing of the array's keys)."""
        if name not in self._missing:
            arr = self.array(name)
            eps = self.episodes()
            needed = integrity.shards_of(eps.start, eps.length, integrity.shard_rows(arr))
            self._missing[name] = integrity.missing_shards(arr, needed.tolist()) if len(needed) else []
        return self._missing[name]

    def _check_shards(self, name: str, steps: np.ndarray | None = None) -> None:
        """``StoreDamaged`` if a shard holding committed rows (of ``steps``, default any) is missing (every shard
        is written with ``write_empty_chunks``, so none is missing for being all zeros)."""
        missing = self.missing_shards(name)
        if not missing:
            return
        rows = integrity.shard_rows(self.array(name))
        if steps is not None:
            missing = sorted(set(missing) & set(np.unique(steps // rows).tolist()))
            if not missing:
                return
        hit = self.episodes().overlapping(np.array(missing) * rows, (np.array(missing) + 1) * rows)
        raise damaged_episodes(
            self.url,
            name,
            f"shard(s) {[integrity.shard_key(self.array(name), m) for m in missing[:3]]} are missing (steps "
            f"{missing[0] * rows}..{(missing[-1] + 1) * rows - 1}); damaged",
            hit,
            self.describe,
        )

    def _check_episodes(self, name: str, data: np.ndarray) -> None:
        """``StoreDamaged`` if a committed episode's rows of ``data`` (array ``name``) differ from its checksum."""
        column = list(self.specs).index(name)
        eps = self.episodes()
        bad = [
            int(i)
            for i, s, n in zip(eps.id, eps.start, eps.length, strict=True)
            if (want := self._checksums[i, column]) != integrity.NO_CHECKSUM
            and integrity.checksum(data[s : s + n]) != want
        ]
        if bad:
            raise damaged_episodes(
                self.url,
                name,
                f"the data of {len(bad)} episode(s) differs from the checksum recorded at commit",
                bad,
                self.describe,
            )

    def invalidate(self, episode_ids: Iterable[int]) -> list[int]:
        """Un-commit damaged episodes so that re-running the job that wrote them re-writes exactly them.

        Their ``committed`` flags are cleared first (a crash after that leaves them to be re-written), then
        every shard holding their rows that has chunks which do not decode is rebuilt from its chunks that do
        (those chunks hold only rows of damaged episodes: reading any row of a chunk decodes it), so that
        partial writes into it work again. Returns the sorted ids.
        """
        self._writable()
        ids = sorted({int(i) for i in episode_ids})
        if not ids:
            return ids
        index = self._group["index"]
        with self._writing(f"un-committing damaged episode(s) {ids}"):
            index["committed"].set_coordinate_selection((np.array(ids),), np.zeros(len(ids), dtype=bool))
            self._index["committed"][ids] = False
            starts, lengths = self._index["start"][ids], self._index["length"][ids]
            for name in self.specs:
                arr = self.array(name)
                for shard in integrity.shards_of(starts, lengths, integrity.shard_rows(arr)).tolist():
                    rebuild_shard(arr, shard)
        self.refresh()
        return ids

    def record_checksums(self, episode_ids: Sequence[int], sums: np.ndarray) -> None:
        """Record checksums ([len(episode_ids), n_arrays], ``specs`` order) of committed episodes hashed from their
        data as it reads now (``featurestore.migrate``: episodes a version-1 store committed without them)."""
        self._writable()
        table = self._checksum_table()
        order = [list(self.specs).index(name) for name in table.attrs["arrays"]]
        sums = np.asarray(sums, dtype=np.int64).reshape(len(episode_ids), len(self.specs))
        if len(episode_ids):
            with self._writing("recording checksums"):
                table.set_orthogonal_selection((np.asarray(episode_ids, dtype=np.int64),), sums[:, order])
        self.refresh()

    def read_windows(self, name: str, steps: np.ndarray, length: int) -> np.ndarray:
        """[B, L, ...] windows of array ``name`` ending at ``steps`` (padding rule of ``window_index``)."""
        return self.read(name, self.window_index(steps, length))

    # ---------------------------------------------------------------- sizes
    def row_bytes(self, names: Iterable[str] | None = None) -> int:
        """Uncompressed bytes of one step over ``names`` (default: every array)."""
        return sum(self.specs[n].row_bytes for n in (names or self.specs))

    def stored_bytes(self) -> dict[str, int]:
        """Bytes on storage per array (compressed, shard indexes included)."""
        return {name: int(self._group[name].nbytes_stored()) for name in self.specs}


def _first_bad(finite: np.ndarray) -> str:
    """Where the first False of a finiteness mask [T, ...] is, for an error message."""
    where = np.argwhere(~finite)[0]
    return f"first at step {where[0]}" + (f", element {tuple(where[1:].tolist())}" if len(where) > 1 else "")
