"""The encode job: demonstrations -> a feature store, each frame through the frozen encoder exactly once.

Plan, then compute, then write:
1. the driver lists the episodes (tasks in protocol order; per task the first N demos in demo-key order, N from
   ``EncodeConfig.demos``: by default the protocol's, every base demo and 10 per lifelong task), hashes the
   source files, creates or opens the store (refusing another encoder's fingerprint or other demo counts) and
   *plans* the layout: same inputs, same offsets, so a re-run finds its episodes where it left them and skips
   the committed ones; the demos' actions and proprio are checked for NaN/inf before anything is written
   (``select_demos``, which the pretraining frames store uses too), and
   an existing store is scanned for damage (``featurestore.verify.scan``): damaged episodes are un-committed,
   so they are re-encoded like any other pending episode (``pipeline store repair`` runs exactly this);
2. dask workers (a ``LocalCluster`` of single-threaded processes by default, or the scheduler at
   ``--scheduler``) each read one episode from its HDF5 file and encode it in fixed batches of frames; with
   ``--workers`` 0 or 1 the driver does it itself (a one-process cluster would only add its start-up: the
   driver has loaded the encoder already);
3. the driver alone writes each returned episode, then commits it in the index (no two writers on a chunk).

An episode's encoding depends only on that episode (fixed batch boundaries, a fixed thread count), so a job
killed at any point and re-run yields the same bytes as an uninterrupted run.

The encoders (one per ``--kind``) are ``pipeline.encoders``; the tasks, demos and their checks
``pipeline.source_tasks``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from featurestore.episodes import EpisodeMeta
from featurestore.errors import InputError, require
from featurestore.persist import to_dict
from featurestore.store import FeatureStore
from pipeline.cached_backbone import CachedEpisode, FeatureReader, describe, find_cached, open_backbone_stores
from pipeline.encoders import EncoderSpec, LatentEncoder, StepEncoder, make_encoder, read_episode
from pipeline.source_tasks import (
    SourceTask,
    check_demo_format,
    check_demos,
    check_render_lod,
    demo_format_of,
    render_lod_of,
    resolve_tasks,
    select_demos,
)
from train.protocols import DemoCounts

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EncodeConfig:
    """The whole job, recorded in the store's ``encode`` attribute."""

    encoder: EncoderSpec
    data: str  # demo directory (DIR/<suite>/<task>_demo.hdf5) or a LeRobot LIBERO dataset
    store: str  # output store path or URL
    suite: str  # protocol: libero_object, libero_goal, libero_50
    tasks: tuple[str, ...] = ()  # task names or protocol positions (default: all)
    workers: int = 1  # worker processes (default: cores; 0 or 1: in this process)
    scheduler: str | None = None  # dask scheduler address (default: a LocalCluster)
    #: Demonstrations per base / lifelong task, the first N of each file (recorded in the store's ``demos``).
    demos: DemoCounts = DemoCounts()
    #: --kind latents: backbone stores of the same frozen backbone (e.g. pretraining's RUN/backbone.zarr) whose
    #: cached features are used for the demos they hold, instead of running the backbone on their frames
    #: (``pipeline.cached_backbone``)
    backbone_stores: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        require(self.workers >= 0, "--workers", ">= 0", self.workers)
        if self.backbone_stores and self.encoder.kind != "latents":
            raise InputError(f"--backbone-store: only for --kind latents, not --kind {self.encoder.kind}")


@dataclass(frozen=True)
class EncodeJob:
    """One episode to encode: where it is and what the store calls it."""

    episode_id: int
    source_file: str
    demo_key: str
    length: int
    language: np.ndarray  # [D_lang] frozen language feature of its task
    cached: CachedEpisode | None = None  # its backbone features in a backbone store, if one holds them


# ------------------------------------------------------------------------------------------- the worker task
_WORKER_ENCODERS: dict[EncoderSpec, StepEncoder] = {}


def encode_episode(spec: EncoderSpec, job: EncodeJob) -> tuple[int, dict[str, np.ndarray]]:
    """Worker task: read one episode and encode it (the encoder is built once per process)."""
    if spec not in _WORKER_ENCODERS:
        _WORKER_ENCODERS[spec] = make_encoder(spec)
    encoder = _WORKER_ENCODERS[spec]
    obs, actions = read_episode(job.source_file, job.demo_key)
    if len(actions) != job.length:
        raise InputError(f"{job.source_file}:{job.demo_key}: {len(actions)} steps, planned {job.length}")
    return job.episode_id, encoder.encode(obs, actions, job.language)


# ------------------------------------------------------------------------------------------- the job
def prepare_store(
    config: EncodeConfig,
    encoder: StepEncoder,
    tasks: Sequence[SourceTask],
    selected: Sequence[Sequence[tuple[str, int]]] | None = None,
) -> tuple[FeatureStore, list[EncodeJob]]:
    """Create/open the store, record sources, tasks and demo counts, un-commit damaged episodes, plan every
    episode; returns the pending jobs. Bad demo counts are refused before anything is written."""
    from pipeline.demos.sources import source_sha256

    fingerprint = encoder.fingerprint
    record = demo_format_of(tasks)
    encoder.check_inputs(record["proprio_parts"])
    if selected is None:
        selected = select_demos(tasks, config.demos, check_values=False)
    encoder.inspect_data(tasks, selected)
    if FeatureStore.exists(config.store):
        store = FeatureStore.open(config.store, mode="a", fingerprint=fingerprint)
        if store.specs != encoder.arrays():
            raise InputError(
                f"--store {config.store}: holds arrays {store.specs}, this job writes {encoder.arrays()} (a store "
                "of an older layout, or of another kind); delete it to re-encode"
            )
        check_demo_format(store, record)
        check_demos(store, config.demos, tasks, selected)
        recorded = tuple(store.attrs.get("encode", {}).get("backbone_stores", ()))
        if recorded != config.backbone_stores:  # cached features are float16: the latents differ slightly
            raise InputError(
                f"--store {config.store}: encoded with --backbone-store {list(recorded) or 'none'}, this job "
                f"with {list(config.backbone_stores) or 'none'}; pass the same, or delete the store to re-encode"
            )
    else:
        store = FeatureStore.create(
            config.store,
            encoder.arrays(),
            {**encoder.attrs(), "encode": _encode_attrs(config)},
            fingerprint=fingerprint,
            language_dim=encoder.reference_dim,
        )
        check_demo_format(store, record)
    store.add_sources({str(t.path): source_sha256(t.path) for t in tasks})
    check_render_lod(store, render_lod_of(tasks))
    store.set_attrs({"demos": to_dict(config.demos)})
    invalidate_damaged(store)
    feats, refs = encoder.language([t.info.instruction for t in tasks])
    metas, languages = [], []
    for task, keys, feat, ref in zip(tasks, selected, feats, refs, strict=True):
        task_id = store.add_task(task.info, ref)
        for key, length in keys:
            metas.append(EpisodeMeta(task_id, length, str(task.path), key, success=True))
            languages.append(feat)
    ids = store.plan(metas)
    committed = store.committed
    jobs = [
        EncodeJob(int(i), m.source_file, m.demo_key, m.length, lang)
        for i, m, lang in zip(ids, metas, languages, strict=True)
        if not committed[i]
    ]
    log.info("store %s: %d episodes planned, %d to encode", config.store, len(metas), len(jobs))
    return store, jobs


def invalidate_damaged(store: FeatureStore) -> list[int]:
    """Scan an open store for damaged committed episodes and un-commit them (so that they are encoded again);
    returns their ids."""
    from featurestore.verify import scan

    found = scan(store)
    for d in found.damage:
        log.warning("%s: %s: array %r %s", store.url, store.describe(d.episode_id), d.array, d.reason)
    ids = store.invalidate(found.episode_ids)
    if ids:
        log.warning("%s: %d damaged episode(s) will be re-encoded: ids %s", store.url, len(ids), ids)
    return ids


def config_of_store(store: FeatureStore, workers: int = 0, scheduler: str | None = None) -> EncodeConfig:
    """The ``EncodeConfig`` that made ``store`` (its ``encode`` attribute), run with ``workers``/``scheduler``;
    an ``InputError`` for a store that ``pipeline encode`` did not make."""
    from featurestore.persist import from_dict

    recorded = store.attrs.get("encode")
    if not isinstance(recorded, dict):
        raise InputError(f"{store.url}: not made by `pipeline encode` (no 'encode' attribute)")
    return from_dict(
        EncodeConfig,
        {**recorded, "store": store.url, "workers": workers, "scheduler": scheduler},
        where=f"{store.url} attribute 'encode'",
    )


def _encode_attrs(config: EncodeConfig) -> dict[str, Any]:
    d = to_dict(config)
    for key in ("store", "workers", "scheduler"):  # where and how it ran: does not change the bytes
        d.pop(key)
    return d


def finished_store(config: EncodeConfig) -> FeatureStore | None:
    """The store of ``config`` opened read-only where the job has nothing left to do: made by the same
    encoder, every planned episode committed and intact, each task's demo file recorded with its current hash,
    the same demo counts; else None (``run_encode`` has work). Several processes can then train from one store
    (one pretraining per seed) without any of them opening it for writing."""
    from featurestore.verify import scan
    from pipeline.demos.sources import source_sha256

    if not FeatureStore.exists(config.store):
        return None
    store = FeatureStore.open(config.store, fingerprint=make_encoder(config.encoder).fingerprint)
    if not store.complete or store.attrs.get("demos") != to_dict(config.demos):
        return None
    tasks = resolve_tasks(config.data, config.suite, config.tasks)
    held = {t.name for t in store.tasks}
    if any(t.info.name not in held or store.sources.get(str(t.path)) != source_sha256(t.path) for t in tasks):
        return None
    return None if scan(store).damage else store


def run_encode(config: EncodeConfig, tasks: Sequence[SourceTask] | None = None) -> FeatureStore:
    """Run the whole job (resumable); returns the finished store."""
    from tqdm import tqdm

    tasks = list(tasks) if tasks is not None else resolve_tasks(config.data, config.suite, config.tasks)
    if not tasks:
        raise InputError(f"--data {config.data}: no tasks to encode")
    selected = select_demos(tasks, config.demos)  # refuses NaN/inf inputs before anything is written
    driver_encoder = make_encoder(config.encoder)
    _WORKER_ENCODERS[config.encoder] = driver_encoder
    #: checked before the store is created: a refused --backbone-store leaves nothing behind
    backbone_stores: list[FeatureStore] = []
    if config.backbone_stores:  # latents only (EncodeConfig)
        assert isinstance(driver_encoder, LatentEncoder)
        front = driver_encoder.front
        backbone_stores = open_backbone_stores(
            config.backbone_stores, front.backbone_fingerprint(), front.backbone_feature_shape
        )
    store, jobs = prepare_store(config, driver_encoder, tasks, selected)
    jobs, reader = _attach_cached(config.store, backbone_stores, store, jobs)
    total = sum(j.length for j in jobs)
    first_done, steps_after_first = None, 0
    results = _results(config, jobs, driver_encoder, reader)
    with (
        tqdm(total=total, unit="step", desc="encode", disable=None if jobs else True) as bar,
        contextlib.closing(results),
    ):
        for episode_id, data in results:  # closed on any exception: the cluster stops before it propagates
            store.write_episode(episode_id, data)
            bar.update(len(data["actions"]))
            if first_done is None:
                first_done = time.perf_counter()
            else:
                steps_after_first += len(data["actions"])
    if first_done is not None and steps_after_first:
        seconds = time.perf_counter() - first_done
        log.info(
            "steady state: %d steps in %.2f s after the first episode, %.1f frames/s",
            steps_after_first,
            seconds,
            2 * steps_after_first / seconds,
        )
    if not store.complete:
        raise RuntimeError(f"{config.store}: encode finished with uncommitted episodes")
    log.info("store %s complete: %d episodes, %d steps", config.store, len(store.episodes()), store.n_steps)
    return store


def _attach_cached(
    url: str, backbone_stores: list[FeatureStore], store: FeatureStore, jobs: list[EncodeJob]
) -> tuple[list[EncodeJob], FeatureReader]:
    """The jobs, each pointed at its cached backbone features where one of ``backbone_stores`` holds them."""
    if not backbone_stores:
        return jobs, FeatureReader([])
    cached = find_cached(
        backbone_stores, store.sources, [(j.source_file, j.demo_key, j.length) for j in jobs]
    )
    log.info("store %s: %s", url, describe(cached))
    jobs = [dataclasses.replace(j, cached=c) for j, c in zip(jobs, cached, strict=True)]
    return jobs, FeatureReader(backbone_stores)


def _results(
    config: EncodeConfig, jobs: list[EncodeJob], encoder: StepEncoder, reader: FeatureReader
) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """Encoded episodes as they finish: those with cached features in the driver (only the head runs), then
    the rest in the driver (``workers`` 0 or 1) or on a dask cluster."""
    for job in jobs:
        if job.cached is not None:  # only latents jobs have cached features (EncodeConfig)
            assert isinstance(encoder, LatentEncoder)
            yield job.episode_id, encoder.encode_cached(reader.read(job.cached), job.language)
    jobs = [job for job in jobs if job.cached is None]
    if not jobs:
        return
    if config.workers <= 1 and config.scheduler is None:
        for job in jobs:
            yield encode_episode(config.encoder, job)
        return
    with _client(config) as client:
        yield from _dask_results(client, config.encoder, jobs, in_flight=2 * max(1, config.workers) + 1)


@contextlib.contextmanager
def _client(config: EncodeConfig) -> Iterator[Any]:
    from distributed import Client, LocalCluster

    from featurestore.dask_workers import run_on_every_worker
    from featurestore.processes import die_with_parent

    for name in ("distributed", "bokeh", "tornado"):  # cluster chatter stays out of the job's log
        logging.getLogger(name).setLevel(max(logging.WARNING, logging.getLogger(name).getEffectiveLevel()))
    if config.scheduler:
        with Client(config.scheduler) as client:
            yield client
        return
    cluster_kwargs = dict(
        n_workers=config.workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=logging.WARNING,
    )
    with LocalCluster(**cluster_kwargs) as cluster, Client(cluster) as client:
        # the worker processes die with this one, even if it is SIGKILLed (featurestore.processes); a worker
        # that the nanny restarts too
        run_on_every_worker(client, die_with_parent)
        yield client


def _dask_results(
    client: Any, spec: EncoderSpec, jobs: list[EncodeJob], in_flight: int
) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """Submit jobs with at most ``in_flight`` results pending, yield each as it completes."""
    from distributed import as_completed

    pending = iter(jobs)
    first = [client.submit(encode_episode, spec, job, pure=False) for job in _take(pending, in_flight)]
    queue = as_completed(first)
    for future in queue:
        yield future.result()
        future.release()
        for job in _take(pending, 1):
            queue.add(client.submit(encode_episode, spec, job, pure=False))


def _take(it: Iterator[EncodeJob], n: int) -> list[EncodeJob]:
    out = []
    for _ in range(n):
        try:
            out.append(next(it))
        except StopIteration:
            break
    return out


def default_workers() -> int:
    """One single-threaded worker process per core."""
    from eval.parallelism import usable_cores

    return usable_cores()
