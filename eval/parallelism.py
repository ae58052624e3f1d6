"""How an evaluation spreads its episodes when not told: worker processes and lockstep envs from the machine.

One single-threaded worker per idle core (usable cores less those other work keeps busy, sampled for half a
second, at least one), never more workers than episodes; each worker steps ``LOCKSTEP`` envs together unless
its share of the episodes is too small to keep them busy; where the memory available would not hold every
worker's envs (each slot keeps up to ``env_cache``), fewer slots, then fewer workers. Neither changes what an
episode records (docs/eval.md).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os

import psutil

log = logging.getLogger(__name__)

#: Envs a worker steps in lockstep when free to choose: the fastest setting measured on 2 cores
#: (bench/results/eval_throughput.md).
LOCKSTEP = 4
#: Resident memory of one worker with its first env (torch, the policy, LIBERO, the GL context) and of each
#: further cached env at each render LOD, in GiB, rounded up from measured RSS (docs/eval.md).
WORKER_GIB = 2.0
ENV_GIB = {"fast": 0.3, "full": 0.8}


@dataclasses.dataclass(frozen=True)
class Parallelism:
    """Worker processes, and envs each steps in lockstep, with what they were chosen from."""

    workers: int
    batch: int
    chosen: bool  # True where either was chosen here rather than given
    idle_cores: int | None = None  # the idle cores counted; None where the workers were given
    memory_gib: float | None = None  # the memory available then


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask, not the machine's count)."""
    return max(1, len(os.sched_getaffinity(0)))


def idle_cores(sample_s: float = 0.5) -> int:
    """Usable cores that other work is not keeping busy over ``sample_s`` seconds (this process sleeps through
    them), at least one: a second worker on a core another job holds made an eval slower, not faster
    (docs/eval.md). The load average would still count a command that ended a minute ago."""
    busy = psutil.cpu_percent(interval=sample_s) / 100 * (psutil.cpu_count() or 1)
    return max(1, min(usable_cores(), round(usable_cores() - busy)))


def available_gib() -> float:
    """Memory the kernel could hand out now without swapping (``MemAvailable``), in GiB."""
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 2**20
    raise OSError("/proc/meminfo: no MemAvailable line")


def choose(
    episodes: int,
    env_cache: int,
    lod: str,
    workers: int | None = None,
    batch: int | None = None,
    cores: int | None = None,
    memory_gib: float | None = None,
) -> Parallelism:
    """The workers and lockstep batch for ``episodes`` pending episodes rendered at ``lod``; a given
    ``workers`` or ``batch`` is kept as given (a warning where the memory looks short), the other chosen around
    it. ``cores`` (the idle ones, counted only where ``workers`` is to be chosen) and ``memory_gib`` default to
    this machine's."""
    memory_gib = available_gib() if memory_gib is None else memory_gib

    def needs(w: int, b: int) -> float:
        return w * (WORKER_GIB + b * env_cache * ENV_GIB[lod])

    if workers is not None and batch is not None:
        if needs(workers, batch) > memory_gib:
            log.warning(
                "--workers %d --batch %d --env-cache %d may need %.1f GiB, %.1f GiB available",
                workers, batch, env_cache, needs(workers, batch), memory_gib,
            )  # fmt: skip
        return Parallelism(workers, batch, chosen=False, memory_gib=memory_gib)
    if workers is None and cores is None:
        cores = idle_cores()
    chosen_workers = workers if workers is not None else max(1, min(cores, episodes))
    per_worker = math.ceil(episodes / chosen_workers)
    chosen_batch = batch if batch is not None else (LOCKSTEP if per_worker >= 2 * LOCKSTEP else 1)

    while batch is None and chosen_batch > 1 and needs(chosen_workers, chosen_batch) > memory_gib:
        chosen_batch //= 2
    while workers is None and chosen_workers > 1 and needs(chosen_workers, chosen_batch) > memory_gib:
        chosen_workers -= 1
    return Parallelism(chosen_workers, chosen_batch, chosen=True, idle_cores=cores, memory_gib=memory_gib)
