"""Parallel episodes: worker processes (or a dask cluster) each owning their envs and policies, and the driver
that skips recorded episodes, dispatches the rest and appends each record as it arrives.

A job is one episode. Workers keep per-process caches: one env per task (LRU, reused across episodes and
stages) and one policy per source (a lifelong run's stages share the frozen front, so a stage switch only loads
that stage's decoder + head). The driver is the only writer of the episode log.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import logging
import multiprocessing
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

from tqdm import tqdm

from eval.records import EpisodeLog, EpisodeRecord, EpisodeSpec
from featurestore.errors import InputError

log = logging.getLogger(__name__)

ACTOR_KINDS = ("checkpoint", "run", "expert", "zero")


@dataclasses.dataclass(frozen=True)
class ActorSource:
    """Where a worker gets its actor: a pretrain ``checkpoint`` file, a lifelong ``run`` directory (the
    episode's stage picks the checkpoint), the scripted ``expert`` or ``zero`` actions."""

    kind: str
    path: str = ""
    mode: str = "mean"

    def __post_init__(self) -> None:
        if self.kind not in ACTOR_KINDS:
            raise InputError(f"actor source: kind {self.kind!r} is not one of {ACTOR_KINDS}")


@dataclasses.dataclass(frozen=True)
class EpisodeJob:
    """Everything a worker needs to run one episode."""

    spec: EpisodeSpec
    source: ActorSource
    env_config: Any  # eval.envs.EnvConfig
    max_steps: int
    env_cache: int = 4


# ---- worker side: per-process caches ------------------------------------------------------------------------


@dataclasses.dataclass
class _LoadedPolicy:
    policy: Any
    window: int
    stage: int | None  # for a run: the stage whose decoder + head are loaded


_ENVS: OrderedDict[tuple[str, str, str], Any] = OrderedDict()
_POLICIES: dict[ActorSource, _LoadedPolicy] = {}


def init_worker() -> None:
    """Process initialiser: one torch thread (rendering and the policy share 2 cores with other workers)."""
    import torch

    torch.set_num_threads(1)


def _env_for(job: EpisodeJob) -> Any:
    from eval.envs import make_env

    key = (job.spec.suite, job.spec.task, repr(job.env_config))
    if key in _ENVS:
        _ENVS.move_to_end(key)
        return _ENVS[key]
    while len(_ENVS) >= max(1, job.env_cache):
        _, old = _ENVS.popitem(last=False)
        old.close()
    log.info("building env %s/%s", job.spec.suite, job.spec.task)
    env = make_env(job.spec.suite, job.spec.task, job.env_config)
    _ENVS[key] = env
    return env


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
        log.info("loading decoder + head of stage %d from %s", stage + 1, run.path)
        loaded.policy.back.load_state_dict(run.stage_state(stage)["back"])
        loaded.policy.eval()
        loaded.stage = stage
    return loaded.policy, loaded.window


def _actor_for(job: EpisodeJob) -> Any:
    from eval.rollout import PolicyRunner, ZeroActor

    kind = job.source.kind
    if kind == "zero":
        return ZeroActor()
    if kind == "expert":
        return ExpertActor(job.spec.seed)
    policy, window = _policy_for(job.source, job.spec.stage)
    return PolicyRunner(policy, window, mode=job.source.mode)


class ExpertActor:
    """Adapter from a scripted expert (``pipeline.experts``) to the ``Actor`` protocol: a fresh expert per
    episode, its perturbations drawn from ``seed``; it reads privileged state from the env."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.env: Any = None
        self.expert: Any = None

    def begin(self, env: Any, obs: Any) -> None:
        from pipeline.experts import make_expert

        self.env = env
        self.expert = make_expert(env.task, self.seed)
        self.expert.reset(env)

    def act(self, obs: Any) -> Any:
        return self.expert.act(self.env)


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


def close_cached_envs() -> None:
    """Close this process's cached envs (the driver calls it after inline runs)."""
    while _ENVS:
        _, env = _ENVS.popitem(last=False)
        env.close()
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
) -> list[EpisodeRecord]:
    """Run every job not yet recorded, appending each record to ``episode_log`` as it finishes.

    ``workers <= 1`` runs in this process; otherwise a spawn-context process pool of ``workers``; a dask
    ``scheduler`` address runs them on that cluster instead. Returns the records written by this call.
    """
    todo = pending(jobs, episode_log)
    skipped = len(jobs) - len(todo)
    if skipped:
        log.info(
            "%s: %d of %d episodes already recorded, skipping them", episode_log.path, skipped, len(jobs)
        )
    written: list[EpisodeRecord] = []
    if not todo:
        return written
    bar = tqdm(total=len(todo), desc="episodes", unit="ep", disable=not progress, dynamic_ncols=True)

    def record(rec: EpisodeRecord) -> None:
        episode_log.append(rec)
        written.append(rec)
        bar.update(1)
        bar.set_postfix(success=f"{sum(r.success for r in written)}/{len(written)}")

    try:
        if scheduler:
            _run_on_dask(todo, scheduler, record)
        elif workers <= 1:
            init_worker()
            try:
                for job in todo:
                    record(run_job(job))
            finally:
                close_cached_envs()
        else:
            _run_on_pool(todo, workers, record)
    finally:
        bar.close()
    return written


def _run_on_pool(todo: Sequence[EpisodeJob], workers: int, record: Any) -> None:
    context = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=init_worker) as pool:
        futures = [pool.submit(run_job, job) for job in todo]
        try:
            for future in cf.as_completed(futures):
                record(future.result())
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _run_on_dask(todo: Sequence[EpisodeJob], address: str, record: Any) -> None:
    from distributed import Client, as_completed

    with Client(address) as client:
        client.run(init_worker)
        futures = [
            client.submit(
                run_job,
                job,
                pure=False,
                priority=-i,
                key=f"episode-{job.spec.stage}-{job.spec.task}-{job.spec.episode}-{i}",
            )
            for i, job in enumerate(todo)
        ]
        try:
            for future in as_completed(futures):
                record(future.result())
        except BaseException:
            client.cancel(futures)
            raise
