"""Parallel episodes: worker processes (or a dask cluster) each owning their envs and policies, and the driver
that skips recorded episodes, dispatches the rest and appends each record as it arrives.

A job is one episode. Workers keep per-process caches: one env per task (LRU, reused across episodes and
stages) and one policy per source (a frozen-front run's stages share the front, so a stage switch only loads
that stage's decoder + head; a run that trains the front also loads the stage's front). A task is acted on by
what the run's algorithm makes of the stage's policy for it (``task_policy``; by default the stage's policy).
The driver is the only writer of the episode log.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import importlib
import logging
import math
from collections.abc import Iterator, Sequence
from typing import Any

from tqdm import tqdm

from eval.records import EpisodeLog, EpisodeRecord, EpisodeSpec
from featurestore.errors import InputError
from featurestore.lru import LRUCache
from featurestore.processes import process_pool

log = logging.getLogger(__name__)

ACTOR_KINDS = ("checkpoint", "run", "expert", "zero")


@dataclasses.dataclass(frozen=True)
class ActorSource:
    """Where a worker gets its actor: a pretrain ``checkpoint`` file, a lifelong ``run`` directory (the
    episode's stage picks the checkpoint), ``zero`` actions, or an ``expert``: ``path`` is then the import
    path ``module:callable`` of a factory ``seed -> Actor`` (the scripted experts:
    ``sim.experts.actor.EXPERT_ACTOR``)."""

    kind: str
    path: str = ""
    mode: str = "mean"

    def __post_init__(self) -> None:
        if self.kind not in ACTOR_KINDS:
            raise InputError(f"actor source: kind {self.kind!r} is not one of {ACTOR_KINDS}")
        if self.kind == "expert" and ":" not in self.path:
            raise InputError(f"actor source 'expert': path must be 'module:callable', got {self.path!r}")


@dataclasses.dataclass(frozen=True)
class EpisodeJob:
    """Everything a worker needs to run one episode."""

    spec: EpisodeSpec
    source: ActorSource
    env_config: Any  # sim.envs.EnvConfig
    max_steps: int
    env_cache: int = 4


# ---- worker side: per-process caches ------------------------------------------------------------------------


@dataclasses.dataclass
class _LoadedPolicy:
    policy: Any
    window: int
    stage: int | None  # for a run: the stage whose decoder + head are loaded
    #: for a run whose algorithm shapes the policy per task (``task_policy``): it, holding the stage's state
    algorithm: Any = None


#: (slot, suite, task, env config) -> env; the capacity is per slot (``_env_for``).
_ENVS: LRUCache[tuple[int, str, str, str], Any] = LRUCache(capacity=1, on_evict=lambda env: env.close())
_POLICIES: dict[ActorSource, _LoadedPolicy] = {}


def init_worker() -> None:
    """Process initialiser: one torch thread (rendering and the policy share 2 cores with other workers)."""
    import torch

    torch.set_num_threads(1)


def _env_for(job: EpisodeJob, slot: int = 0) -> Any:
    """The cached env of the job's task for ``slot``. Lockstep batches give each slot its own envs, up to
    ``env_cache`` of them (so a slot keeps its tasks' envs across stages, as one env at a time does), and a
    slot only ever evicts its own (another slot's env may be mid-episode)."""
    from sim.envs import make_env

    def build() -> Any:
        log.info("building env %s/%s (slot %d)", job.spec.suite, job.spec.task, slot)
        return make_env(job.spec.suite, job.spec.task, job.env_config)

    key = (slot, job.spec.suite, job.spec.task, repr(job.env_config))
    return _ENVS.get(key, build, within=lambda k: k[0] == slot, capacity=job.env_cache)


def _policy_for(source: ActorSource, stage: int) -> tuple[Any, int]:
    """The policy for ``stage`` of ``source`` and its window length, loading as little as possible."""
    from train.checkpoint import load_checkpoint

    if source.kind == "checkpoint":
        if source not in _POLICIES:
            policy, config, _ = load_checkpoint(source.path)
            _POLICIES[source] = _LoadedPolicy(policy.eval(), config.window, None)
        loaded = _POLICIES[source]
        return loaded.policy, loaded.window
    from train.lifelong.rundir import LifelongRunDir

    run = LifelongRunDir(source.path)
    if source not in _POLICIES:
        policy, config, _ = load_checkpoint(run.meta["pretrain_checkpoint"])
        _POLICIES[source] = _LoadedPolicy(policy, config.window, None)
    loaded = _POLICIES[source]
    if loaded.stage != stage:
        what = "front + decoder + head" if run.trains_front else "decoder + head"
        log.info("loading %s of stage %d from %s", what, stage + 1, run.path)
        run.apply_stage(loaded.policy, stage)
        loaded.algorithm = _stage_algorithm(run, stage)
        loaded.stage = stage
    return loaded.policy, loaded.window


def _stage_algorithm(run: Any, stage: int) -> Any:
    """The run's algorithm holding ``stage``'s state, where it shapes the evaluated policy per task
    (``task_policy``); None where each task gets the stage's policy as it is."""
    from train.lifelong.algorithms import ALGORITHMS
    from train.lifelong.algorithms.base import LifelongAlgorithm

    cls = ALGORITHMS.get(run.algo)
    if cls is None:
        log.warning(
            "%s: algorithm %r is not registered here: its stages' policies are evaluated as they are",
            run.path,
            run.algo,
        )
        return None
    if cls.task_policy is LifelongAlgorithm.task_policy:
        return None
    algorithm = cls()
    algorithm.load_state_dict(run.stage_state(stage).get("algorithm", {}))
    return algorithm


def _task_policy(source: ActorSource, stage: int, task: str) -> tuple[Any, int]:
    """The policy that acts on ``task`` for ``stage`` of ``source`` (the run's algorithm's ``task_policy``), and
    its window length."""
    policy, window = _policy_for(source, stage)
    algorithm = _POLICIES[source].algorithm
    return (policy if algorithm is None else algorithm.task_policy(policy, task)), window


def _actor_for(job: EpisodeJob) -> Any:
    from eval.rollout import PolicyRunner, ZeroActor

    kind = job.source.kind
    if kind == "zero":
        return ZeroActor()
    if kind == "expert":
        module, name = job.source.path.split(":", 1)
        return getattr(importlib.import_module(module), name)(job.spec.seed)
    policy, window = _task_policy(job.source, job.spec.stage, job.spec.task)
    return PolicyRunner(policy, window, mode=job.source.mode)


def run_job(job: EpisodeJob, frames: list[Any] | None = None) -> EpisodeRecord:
    """Run one episode in this process (worker or driver), reusing cached envs and policies.

    ``frames``, when given, collects each step's observation (e.g. to write a video of the episode).
    """
    from eval.rollout import FrameRecorder, run_episode

    env = _env_for(job)
    actor = _actor_for(job)
    if frames is not None:
        actor = FrameRecorder(actor, frames)
    return run_episode(env, actor, job.spec, job.max_steps)


def iter_job_batch(jobs: Sequence[EpisodeJob], slots: int) -> Iterator[EpisodeRecord]:
    """Run ``jobs`` (one actor source and stage) on ``slots`` envs in lockstep with one batched policy forward
    per step (``eval.rollout.run_lockstep``); records are yielded as episodes end."""
    from eval.rollout import BatchedPolicyRunner, SlotActors, run_lockstep

    first = jobs[0]
    if any((j.source, j.spec.stage) != (first.source, first.spec.stage) for j in jobs):
        raise ValueError("a lockstep batch must share its actor source and stage")
    by_key = {j.spec.key: j for j in jobs}
    if _one_policy_for_every_task(first.source, first.spec.stage):
        policy, window = _policy_for(first.source, first.spec.stage)
        actor: Any = BatchedPolicyRunner(policy, window, mode=first.source.mode, slots=slots)
    else:
        actor = SlotActors(lambda spec: _actor_for(by_key[spec.key]), slots)
    episodes = [(j.spec, j.max_steps) for j in jobs]
    yield from run_lockstep(episodes, lambda slot, spec: _env_for(by_key[spec.key], slot), actor, slots)


def _one_policy_for_every_task(source: ActorSource, stage: int) -> bool:
    """Whether every task of ``stage`` of ``source`` is acted on by one policy (one batched forward for all
    slots): a checkpoint, or a run whose algorithm does not shape the policy per task."""
    if source.kind not in ("checkpoint", "run"):
        return False
    _policy_for(source, stage)
    return _POLICIES[source].algorithm is None


def run_job_batch(jobs: Sequence[EpisodeJob], slots: int) -> list[EpisodeRecord]:
    """``iter_job_batch`` as a list (what a worker process returns)."""
    return list(iter_job_batch(jobs, slots))


def lockstep_batches(
    jobs: Sequence[EpisodeJob], slots: int, rounds: int = 4, workers: int = 1
) -> list[list[EpisodeJob]]:
    """Consecutive jobs of one actor source and stage, in chunks of at most ``slots * rounds`` episodes: enough
    for finished episodes to hand their slot on, small enough to lose little on a crash, and at least
    ``workers`` chunks per group where it has the episodes, so no worker idles."""
    groups: list[list[EpisodeJob]] = []
    for job in jobs:
        if groups and (groups[-1][0].source, groups[-1][0].spec.stage) == (job.source, job.spec.stage):
            groups[-1].append(job)
        else:
            groups.append([job])
    chunks = []
    for group in groups:
        size = max(slots, min(slots * rounds, math.ceil(len(group) / max(1, workers))))
        chunks += [group[i : i + size] for i in range(0, len(group), size)]
    return chunks


def close_cached_envs() -> None:
    """Close this process's cached envs (the driver calls it after inline runs)."""
    _ENVS.clear()
    _POLICIES.clear()


# ---- driver side ---------------------------------------------------------------------------------------------


def pending(jobs: Sequence[EpisodeJob], episode_log: EpisodeLog) -> list[EpisodeJob]:
    """The jobs whose episode is not yet in the log (so a re-run resumes)."""
    done = episode_log.done_keys()
    return [j for j in jobs if j.spec.key not in done]


def run_episodes(
    jobs: Sequence[EpisodeJob],
    episode_log: EpisodeLog,
    workers: int = 1,
    scheduler: str | None = None,
    progress: bool = True,
    batch: int = 1,
) -> list[EpisodeRecord]:
    """Run every job not yet recorded, appending each record to ``episode_log`` as it finishes.

    ``workers <= 1`` runs in this process; otherwise a spawn-context process pool of ``workers``; a dask
    ``scheduler`` address runs them on that cluster instead. ``batch > 1`` steps that many envs per worker
    in lockstep with one batched policy forward (``lockstep_batches``: a worker returns a chunk's records
    when the chunk ends). Returns the records written by this call.
    """
    if batch < 1:
        raise InputError(f"--batch must be >= 1, got {batch}")
    todo = pending(jobs, episode_log)
    skipped = len(jobs) - len(todo)
    if skipped:
        log.info(
            "%s: %d of %d episodes already recorded, skipping them", episode_log.path, skipped, len(jobs)
        )
    written: list[EpisodeRecord] = []
    if not todo:
        return written
    bar = tqdm(
        total=len(todo), desc="episodes", unit="ep", disable=None if progress else True, dynamic_ncols=True
    )

    def record(rec: EpisodeRecord) -> None:
        episode_log.append(rec)
        written.append(rec)
        bar.update(1)
        bar.set_postfix(success=f"{sum(r.success for r in written)}/{len(written)}")

    try:
        if workers <= 1 and not scheduler:
            init_worker()
            try:
                if batch > 1:
                    for chunk in lockstep_batches(todo, batch):
                        for rec in iter_job_batch(chunk, batch):
                            record(rec)
                else:
                    for job in todo:
                        record(run_job(job))
            finally:
                close_cached_envs()
        else:
            tasks = [(run_job, (job,)) for job in todo]
            if batch > 1:
                tasks = [
                    (run_job_batch, (chunk, batch))
                    for chunk in lockstep_batches(todo, batch, workers=workers)
                ]

            def record_all(result: EpisodeRecord | list[EpisodeRecord]) -> None:
                for rec in result if isinstance(result, list) else [result]:
                    record(rec)

            if scheduler:
                _run_on_dask(tasks, scheduler, record_all)
            else:
                _run_on_pool(tasks, workers, record_all)
    finally:
        bar.close()
    return written


def _run_on_pool(tasks: Sequence[tuple[Any, tuple]], workers: int, record: Any) -> None:
    """Run ``tasks`` on a spawn process pool, recording each result as it arrives; on any exception (a failed
    episode, SIGTERM/SIGINT) the workers are terminated, not waited for (``featurestore.processes``)."""
    with process_pool(workers, initializer=init_worker) as pool:
        futures = [pool.submit(fn, *args) for fn, args in tasks]
        for future in cf.as_completed(futures):
            record(future.result())


def _run_on_dask(tasks: Sequence[tuple[Any, tuple]], address: str, record: Any) -> None:
    from distributed import Client, as_completed

    def key(i: int, args: tuple) -> str:
        first = args[0][0] if isinstance(args[0], list) else args[0]
        return f"episode-{first.spec.stage}-{first.spec.task}-{first.spec.episode}-{i}"

    from featurestore.dask_workers import run_on_every_worker

    with Client(address) as client:
        run_on_every_worker(client, init_worker)  # a worker restarted after a crash too
        futures = [
            client.submit(fn, *args, pure=False, priority=-i, key=key(i, args))
            for i, (fn, args) in enumerate(tasks)
        ]
        try:
            for future in as_completed(futures):
                record(future.result())
        except BaseException:
            client.cancel(futures)
            raise
