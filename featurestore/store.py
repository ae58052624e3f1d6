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
their data is written, then their ``committed`` flag is set. Every key write is atomic (zarr's LocalStore
writes a temporary and renames; object stores put whole objects), so a crash at any point leaves a store
whose committed episodes are complete; readers see only committed episodes. Re-planning the same episodes
(same source file and demo key) returns the same ids and offsets, which is what makes re-runs resume.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from featurestore.errors import InputError

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
SPLITS = ("base", "lifelong")
_INDEX_CHUNK = 4096
_SUCCESS_UNKNOWN = -1


class StoreError(InputError):
    """The store at a URL is missing, malformed, or incompatible with the request."""


class FingerprintMismatch(StoreError):
    """Latents from another encoder would be mixed into the store."""


#: Root attributes the store writes itself; creators' attrs may not set them.
RESERVED_ATTRS = frozenset({"schema_version", "fingerprint", "arrays", "sources", "language_dim"})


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


@dataclass(frozen=True)
class EpisodeMeta:
    """What the writer knows about an episode before encoding it."""

    task_id: int
    length: int
    source_file: str
    demo_key: str
    success: bool | None = None


@dataclass(frozen=True)
class EpisodeTable:
    """Columns of the episode index (committed episodes only unless stated), ``id`` = row in the store."""

    id: np.ndarray
    start: np.ndarray
    length: np.ndarray
    task_id: np.ndarray
    success: np.ndarray  # int8: 1, 0, or -1 when unknown
    source_file: np.ndarray
    demo_key: np.ndarray

    def __len__(self) -> int:
        return len(self.id)

    def select(self, mask: np.ndarray) -> EpisodeTable:
        return EpisodeTable(**{f.name: getattr(self, f.name)[mask] for f in dataclasses.fields(self)})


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


def _chunk_rows(spec: ArraySpec, chunk_bytes: int) -> int:
    return max(1, chunk_bytes // max(1, spec.row_bytes))


class FeatureStore:
    """A store of per-step arrays with an episode index and a task table. Build with ``create`` or ``open``."""

    def __init__(self, group: zarr.Group, url: str, mode: str) -> None:
        self._group = group
        self.url = url
        self.mode = mode
        self._cache: dict[str, np.ndarray] = {}
        attrs = dict(group.attrs)
        if attrs.get("schema_version") != SCHEMA_VERSION:
            raise StoreError(
                f"{url}: not a feature store of schema version {SCHEMA_VERSION} "
                f"(found schema_version={attrs.get('schema_version')!r}; incomplete creation?)"
            )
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
        if clash := RESERVED_ATTRS & set(attrs):
            raise InputError(f"{url_s}: attrs may not set reserved key(s) {sorted(clash)}")
        if _is_url(url_s):
            cls._build(url_s, arrays, attrs, fingerprint, language_dim, chunk_bytes, chunks_per_shard)
        else:
            from featurestore.persist import atomic_path

            with atomic_path(url_s) as tmp:
                cls._build(str(tmp), arrays, attrs, fingerprint, language_dim, chunk_bytes, chunks_per_shard)
        log.info("created feature store %s with arrays %s", url_s, sorted(arrays))
        return cls.open(url_s, mode="a")

    @staticmethod
    def _build(
        url: str,
        arrays: Mapping[str, ArraySpec],
        attrs: Mapping[str, Any],
        fingerprint: str,
        language_dim: int,
        chunk_bytes: int,
        chunks_per_shard: int,
    ) -> None:
        group = zarr.open_group(url, mode="w")
        compressor = zarr.codecs.BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
        for name, spec in arrays.items():
            rows = _chunk_rows(spec, chunk_bytes)
            group.create_array(
                name,
                shape=(0, *spec.shape_tail),
                chunks=(rows, *spec.shape_tail),
                shards=(rows * chunks_per_shard, *spec.shape_tail),
                dtype=spec.dtype,
                compressors=compressor,
                fill_value=0,
            )
        index = group.create_group("index")
        for col, dtype in _INDEX_COLUMNS.items():
            index.create_array(col, shape=(0,), chunks=(_INDEX_CHUNK,), dtype=dtype)
        index.attrs["n_planned"] = 0
        tasks = group.create_group("tasks")
        for col in _TASK_COLUMNS:
            tasks.create_array(col, shape=(0,), chunks=(1024,), dtype=str)
        tasks.create_array("language", shape=(0, language_dim), chunks=(1024, language_dim), dtype="float32")
        group.attrs.update(
            {
                **dict(attrs),
                "arrays": {
                    n: {"shape_tail": list(s.shape_tail), "dtype": s.dtype} for n, s in arrays.items()
                },
                "fingerprint": fingerprint,
                "language_dim": int(language_dim),
                "sources": {},
                "schema_version": SCHEMA_VERSION,
            }
        )

    @classmethod
    def open(cls, url: str | os.PathLike, mode: str = "r", fingerprint: str | None = None) -> FeatureStore:
        """Open an existing store, read-only (``"r"``) or for appending (``"a"``).

        With ``fingerprint``, refuse (``FingerprintMismatch``) a store made by another encoder.
        """
        url_s = str(url)
        if mode not in ("r", "a"):
            raise InputError(f"mode must be 'r' or 'a', got {mode!r}")
        if not _exists(url_s):
            raise StoreError(f"{url_s}: no feature store there")
        try:
            group = zarr.open_group(url_s, mode="r" if mode == "r" else "r+")
        except Exception as err:  # zarr raises several types for malformed metadata
            raise StoreError(f"{url_s}: cannot open as a zarr group: {err}") from err
        store = cls(group, url_s, mode)
        if fingerprint is not None:
            store.check_fingerprint(fingerprint)
        return store

    def check_fingerprint(self, fingerprint: str) -> None:
        """Raise ``FingerprintMismatch`` unless this store was made by the encoder with ``fingerprint``."""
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
        self._group.attrs["sources"] = known

    def refresh(self) -> None:
        """Re-read the episode index and the task table (after another process wrote to the store)."""
        index = self._group["index"]
        n = int(index.attrs["n_planned"])
        self._index = {col: index[col][:n] for col in _INDEX_COLUMNS}
        self._index["committed"] = self._index["committed"].astype(bool)
        tasks = self._group["tasks"]
        t = tasks["name"].shape[0]
        columns = [tasks[col][:t] for col in _TASK_COLUMNS]
        self._tasks = [TaskInfo(*(str(v) for v in row)) for row in zip(*columns, strict=True)]
        self._language = tasks["language"][:t]
        self._cache.clear()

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

    # ---------------------------------------------------------------- writing
    def _writable(self) -> None:
        if self.mode != "a":
            raise StoreError(f"{self.url}: opened read-only")

    def set_attrs(self, values: Mapping[str, Any]) -> None:
        """Add root attributes (JSON values); the reserved ones the store keeps itself are refused."""
        self._writable()
        if reserved := RESERVED_ATTRS & set(values):
            raise StoreError(f"{self.url}: attribute(s) {sorted(reserved)} are kept by the store itself")
        self._group.attrs.update(dict(values))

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
        tasks["language"].resize((t + 1, dim))
        tasks["language"][t] = language
        for col in (*_TASK_COLUMNS[1:], _TASK_COLUMNS[0]):  # name last: a task exists once it is written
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
        known = {(f, k): i for i, (f, k) in enumerate(zip(idx["source_file"], idx["demo_key"], strict=True))}
        ids = np.empty(len(episodes), dtype=np.int64)
        new: list[EpisodeMeta] = []
        for j, ep in enumerate(episodes):
            if ep.length <= 0:
                raise InputError(f"{ep.source_file}:{ep.demo_key}: empty episode (length {ep.length})")
            if not 0 <= ep.task_id < len(self._tasks):
                raise InputError(f"{ep.source_file}:{ep.demo_key}: unknown task id {ep.task_id}")
            key = (ep.source_file, ep.demo_key)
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
                [_SUCCESS_UNKNOWN if e.success is None else int(e.success) for e in new], dtype=np.int8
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
        index.attrs["n_planned"] = n1  # the commit point of the plan
        self.refresh()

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
            checked[name] = value.astype(spec.dtype, copy=False)
        for name, value in checked.items():
            self._group[name][start : start + length] = value
        committed = self._group["index"]["committed"]
        committed[episode_id] = True
        self._index["committed"][episode_id] = True
        self._cache.clear()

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
        eps = eps.select(mask)
        if not len(eps):
            return np.zeros(0, dtype=np.int64)
        return np.concatenate(
            [np.arange(s, s + n, dtype=np.int64) for s, n in zip(eps.start, eps.length, strict=True)]
        )

    def episode_of(self, steps: np.ndarray) -> np.ndarray:
        """Episode id of each global step; a step outside every committed episode is an ``InputError``."""
        steps = np.asarray(steps, dtype=np.int64)
        eps = self.episodes()
        order = np.argsort(eps.start)
        starts, lengths, ids = eps.start[order], eps.length[order], eps.id[order]
        pos = np.searchsorted(starts, steps, side="right") - 1
        ok = np.zeros(steps.shape, dtype=bool)
        if len(eps):
            safe = np.maximum(pos, 0)
            ok = (pos >= 0) & (steps < starts[safe] + lengths[safe])
        if not np.all(ok):
            raise InputError(f"{self.url}: step(s) {steps[~ok][:5].tolist()} are in no committed episode")
        return ids[pos]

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
        """The underlying zarr array (for chunk-level access)."""
        if name not in self.specs:
            raise InputError(f"{self.url}: no array {name!r} (has {sorted(self.specs)})")
        return self._group[name]

    def load(self, name: str) -> np.ndarray:
        """Read a whole array into RAM and serve later ``read`` calls from it (right for CPU-scale stores)."""
        if name not in self._cache:
            self._cache[name] = self.array(name)[:]
        return self._cache[name]

    def read(self, name: str, index: np.ndarray) -> np.ndarray:
        """Rows ``index`` (any shape of global step indices) of array ``name``: shape [*index.shape, ...]."""
        index = np.asarray(index, dtype=np.int64)
        arr = self.array(name)
        if index.size and (index.min() < 0 or index.max() >= arr.shape[0]):
            raise InputError(f"{self.url}: index out of range [0, {arr.shape[0]}) for array {name!r}")
        flat = index.reshape(-1)
        if name in self._cache:
            out = self._cache[name][flat]
        else:
            unique, inverse = np.unique(flat, return_inverse=True)
            out = arr.get_orthogonal_selection((unique,))[inverse] if unique.size else arr[0:0]
        return out.reshape(*index.shape, *self.specs[name].shape_tail)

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


_INDEX_COLUMNS = {
    "start": "int64",
    "length": "int64",
    "task_id": "int32",
    "success": "int8",
    "committed": "bool",
    "source_file": str,
    "demo_key": str,
}
_TASK_COLUMNS = ("name", "suite", "instruction", "split")


def valid_steps(windows: np.ndarray) -> np.ndarray:
    """[B, L] bool: False at the repeated-first-step padding of windows that start before their episode."""
    valid = np.ones(windows.shape, dtype=bool)
    valid[:, :-1] = windows[:, :-1] != windows[:, 1:]
    return valid


def target_steps(windows: np.ndarray, loss_steps: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Rows whose actions a BC loss over ``windows`` [B, L] targets, and their validity mask.

    ``"last"``: the last step of each window ([B], no mask); ``"all"``: every step ([B, L], ``valid_steps``).
    """
    if loss_steps == "all":
        return windows, valid_steps(windows)
    return windows[:, -1], None
