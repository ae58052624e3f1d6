"""What an eval runs and what it writes: the eval config, the episode plan for a pretrain checkpoint or a
lifelong run, and the results derived from the episode records.

Layout of an eval directory (``RUN/eval`` for a run, ``--out`` for a checkpoint):

    eval_config.json     the settings that affect results; a resumed eval must match them
    episodes.jsonl       one record per finished episode (eval.records), append-only
    episodes.parquet     the log's complete records as a table (eval.tables, docs/tables.md)
    success_matrix.json  (runs) {"r": [[...]], "tasks": [...], "stages": [[...]], "metrics": {...}, ...}
    success.parquet      (runs) the success matrix, one row per (stage, task) cell
    metrics.parquet      (runs) FWT, NBT, AUC
    summary.json         success per (stage, task), base and lifelong, with episode counts
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from eval.metrics import compute_metrics
from eval.records import (
    CHECKPOINT_STAGE,
    EpisodeLog,
    EpisodeRecord,
    EpisodeSpec,
    success_matrix,
    success_rates,
)
from eval.tables import RunKey, write_episodes_table, write_matrix_tables
from eval.workers import ActorSource, EpisodeJob
from featurestore.errors import InputError, require
from featurestore.persist import to_dict, write_json_atomic
from sim.render_lod import lod_identity
from train.config import ACT_MODES

log = logging.getLogger(__name__)

#: Max env steps per evaluation episode: LIBERO's lifelong evaluation allows 600 in every suite, and LOTUS and the
#: paper evaluate with LIBERO's code. ``sim.envs.DEFAULT_MAX_STEPS`` holds the shorter limits of later work
#: (OpenVLA's LIBERO eval and followers: 280 OBJECT, 300 GOAL, ...), which `pipeline run --scale hour` passes to
#: stay within the hour; what the shorter one costs in success: docs/lifelong.md ("Horizon").
LIBERO_MAX_STEPS = 600
TASK_CHOICES = ("base", "lifelong", "all")
# which (stage, task) cells of a run: every one, each task at the stage that learned it (the cells FWT reads),
# or the last stage only (what a multitask upper bound is judged by)
CELL_CHOICES = ("all", "own", "last")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Eval settings (``max_steps`` None: LIBERO's horizon, ``LIBERO_MAX_STEPS``). ``workers``, ``batch`` and
    ``cells`` say how episodes run and which, not what they record: none of them is a setting of an episode's
    record."""

    episodes: int = 20  # episodes per task and stage (default: 20)
    max_steps: int | None = None  # max env steps per episode (default: LIBERO's 600 in every suite)
    seed: int = 0  # eval seed (per-episode seeds derive from it; default: 0)
    #: GMM action, of train.config.ACT_MODES: the most likely mode's mean (mean, the default), a sample, the
    #: mean of a mode drawn by the mixture weights (mode_sample, robomimic's low-noise evaluation), or the most
    #: likely mode's mean on the gripper side (open/close) whose modes weigh more in total (gripper_vote)
    mode: str = "mean"
    #: which tasks, of base, lifelong, all (default: lifelong for --run, base for --checkpoint)
    tasks: str = "lifelong"
    #: parallel worker processes (default: one per idle core, at most one per episode, fewer where memory is
    #: short; eval.parallelism)
    workers: int | None = None
    #: envs kept per lockstep slot, one per task (default: 4; a worker at --batch N keeps up to 4N)
    env_cache: int = 4
    #: envs each worker steps in lockstep, with one batched policy forward per step (default: 4 where each
    #: worker has at least 8 episodes and the memory for them, else 1)
    batch: int | None = None
    #: for --run, of all, own, last: every (stage, task) cell (default), each task at the stage that learned it
    #: only (own: the cells FWT reads), or the last stage only (last); records are shared, so a later --cells
    #: all evaluates only what is missing
    cells: str = "all"

    def __post_init__(self) -> None:
        """The range checks, naming the `pipeline eval` option that sets each field."""
        require(self.episodes >= 1, "--episodes", ">= 1", self.episodes)
        require(self.max_steps is None or self.max_steps >= 1, "--max-steps", ">= 1", self.max_steps)
        require(self.seed >= 0, "--seed", ">= 0", self.seed)
        require(self.tasks in TASK_CHOICES, "--tasks", f"one of {TASK_CHOICES}", self.tasks)
        require(self.mode in ACT_MODES, "--mode", f"one of {ACT_MODES}", self.mode)
        require(self.workers is None or self.workers >= 1, "--workers", ">= 1", self.workers)
        require(self.env_cache >= 1, "--env-cache", ">= 1", self.env_cache)
        require(self.batch is None or self.batch >= 1, "--batch", ">= 1", self.batch)
        require(self.cells in CELL_CHOICES, "--cells", f"one of {CELL_CHOICES}", self.cells)

    def steps_for(self, suite: str) -> int:
        """The horizon of an episode of ``suite``: ``max_steps``, else LIBERO's (every suite alike)."""
        return self.max_steps if self.max_steps is not None else LIBERO_MAX_STEPS


def episode_seed(seed: int, stage: int, task: str, episode: int, stream: int | None = None) -> int:
    """A reproducible per-episode seed from the eval seed, stage, task name and episode number; ``stream``, a
    leading entropy word, keeps another kind of episode's seeds apart (``eval.validation``)."""
    entropy = [*([] if stream is None else [stream]), seed, stage + 1, zlib.crc32(task.encode()), episode]
    return int(np.random.SeedSequence(entropy).generate_state(1, dtype=np.uint32)[0])


def episode_specs(
    stage: int,
    tasks: list[tuple[str, str]],
    split: str,
    config: EvalConfig,
    init_states: Callable[[str, str], int] | None = None,
) -> list[EpisodeSpec]:
    """``config.episodes`` specs for each (suite, task) under ``stage``: episode k starts from fixed init state
    k mod (the task's number of init states, ``init_states(suite, task)``; LIBERO ships 50)."""
    init_states = init_states or init_state_count
    return [
        EpisodeSpec(
            stage=stage,
            suite=suite,
            task=task,
            split=split,
            episode=k,
            init_index=k % init_states(suite, task),
            seed=episode_seed(config.seed, stage, task, k),
        )
        for suite, task in tasks
        for k in range(config.episodes)
    ]


@functools.cache
def init_state_count(suite: str, task: str) -> int:
    """How many fixed init states the installed LIBERO package has for ``task``."""
    from sim.envs import resolve_task

    return len(resolve_task(suite, task).init_states())


def task_suites(protocol_name: str) -> dict[str, str]:
    """Task name -> LIBERO suite holding it, for every base and lifelong task of a protocol."""
    from train.protocols import get_protocol, task_name

    protocol = get_protocol(protocol_name)
    return {task_name(ref): ref.suite for ref in protocol.base + protocol.lifelong}


def _with_suites(names: list[str], suites: dict[str, str], where: str) -> list[tuple[str, str]]:
    missing = [n for n in names if n not in suites]
    if missing:
        raise InputError(f"{where}: tasks {missing} are not in the protocol's task list")
    return [(suites[n], n) for n in names]


# ---- plans ---------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class EvalPlan:
    """The jobs of one eval and where its files go."""

    out: Path
    jobs: list[EpisodeJob]
    settings: dict[str, Any]  # the result-affecting settings, saved as eval_config.json
    run_dir: Path | None = None  # the lifelong run, when evaluating one

    @property
    def episode_log(self) -> EpisodeLog:
        return EpisodeLog(self.out / "episodes.jsonl")

    def restricted(self, tasks: list[str]) -> EvalPlan:
        """The same plan limited to ``tasks`` (names); an unknown name is an InputError."""
        planned = {j.spec.task for j in self.jobs}
        unknown = sorted(set(tasks) - planned)
        if unknown:
            raise InputError(f"--only: {unknown} not among the planned tasks {sorted(planned)}")
        return dataclasses.replace(self, jobs=[j for j in self.jobs if j.spec.task in tasks])

    def records(self) -> list[EpisodeRecord]:
        """The recorded episodes of this plan's jobs (other records in the log are left out)."""
        keys = {j.spec.key for j in self.jobs}
        return [r for r in self.episode_log.read() if r.key in keys]

    @property
    def key(self) -> RunKey:
        """Identity columns of this eval's tables: the run's, or only the checkpoint's path."""
        path = self.settings["source"]["path"]
        if self.run_dir is None:
            return RunKey(path)
        from train.lifelong.rundir import LifelongRunDir

        run = LifelongRunDir(self.run_dir)
        return RunKey(path, run.algo, run.suite, run.seed)

    def write_episodes_table(self) -> None:
        """``episodes.parquet`` from the log as it is (also after a failed or interrupted eval)."""
        write_episodes_table(self.out, self.key)

    def write_results(self, records: list[EpisodeRecord]) -> dict[str, Any]:
        """Write ``summary.json`` (and, for a run, ``success_matrix.json`` with its success and metrics
        tables); returns the summary."""
        summary = write_summary(self.out, records)
        if self.run_dir is not None:
            summary["matrix"] = write_success_matrix(self.run_dir, self.out, records)
            write_matrix_tables(self.out, self.key, summary["matrix"])
        return summary


def make_plan(
    out: str | Path, specs: list[EpisodeSpec], source: ActorSource, env_config: Any, config: EvalConfig
) -> EvalPlan:
    """Jobs for ``specs`` (ordered by stage, lifelong before base, task, episode) and the settings to record."""
    specs = sorted(specs, key=lambda s: (s.stage, s.split != "lifelong", s.task, s.episode))
    jobs = [
        EpisodeJob(spec, source, env_config, config.steps_for(spec.suite), config.env_cache) for spec in specs
    ]
    settings = {
        "source": dataclasses.asdict(source),
        "seed": config.seed,
        "mode": config.mode,
        "max_steps": config.max_steps,
        "max_steps_per_suite": {s: config.steps_for(s) for s in sorted({j.spec.suite for j in jobs})},
        "env": to_dict(env_config) if dataclasses.is_dataclass(env_config) else repr(env_config),
    }
    render = getattr(env_config, "render", None)
    if render is not None:  # the level and its revision: a resumed eval must render as its records did
        settings["render_lod"] = lod_identity(render.lod)
    return EvalPlan(Path(out), jobs, settings)


def checkpoint_plan(
    checkpoint: str | Path, protocol_name: str, config: EvalConfig, env_config: Any, out: str | Path
) -> EvalPlan:
    """Roll out a policy checkpoint (stage label -1) on the protocol's base / lifelong / all tasks."""
    from train.protocols import get_protocol, task_name

    if not Path(checkpoint).is_file():
        raise InputError(f"--checkpoint: no such file {checkpoint}")
    if config.cells != "all":
        raise InputError("--cells is for --run: a checkpoint has no stages")
    protocol = get_protocol(protocol_name)
    groups = {"base": protocol.base, "lifelong": protocol.lifelong}
    chosen = ["base", "lifelong"] if config.tasks == "all" else [config.tasks]
    specs = []
    for split in chosen:
        tasks = [(ref.suite, task_name(ref)) for ref in groups[split]]
        specs += episode_specs(CHECKPOINT_STAGE, tasks, split, config)
    source = ActorSource("checkpoint", str(Path(checkpoint).resolve()), config.mode)
    return make_plan(out, specs, source, env_config, config)


def run_plan(
    run_dir: str | Path, config: EvalConfig, env_config: Any, out: str | Path | None = None
) -> EvalPlan:
    """Roll out every finished stage of a lifelong run on the lifelong tasks learned so far (and the base
    tasks with ``tasks="all"``); ``config.cells`` narrows this to each task's own stage or the last stage."""
    from train.lifelong.rundir import LifelongRunDir

    run = LifelongRunDir(run_dir)
    if config.tasks == "base":
        raise InputError("--tasks base is for --checkpoint; a run is evaluated on 'lifelong' or 'all' tasks")
    if config.cells == "own" and config.tasks == "all":
        raise InputError("--cells own: the base tasks have no stage of their own; use --tasks lifelong")
    stages = run.stages
    if not stages:
        raise InputError(f"{run.path}: no finished stage to evaluate")
    if config.cells == "last":
        stages = stages[-1:]
    suites = task_suites(run.suite)
    specs = []
    for stage in stages:
        tasks = stage.new_tasks if config.cells == "own" else run.tasks_learned_by(stage.index)
        learned = _with_suites(tasks, suites, str(run.path))
        specs += episode_specs(stage.index, learned, "lifelong", config)
        if config.tasks == "all":
            base = _with_suites(run.base_tasks, suites, str(run.path))
            specs += episode_specs(stage.index, base, "base", config)
    source = ActorSource("run", str(run.path.resolve()), config.mode)
    plan = make_plan(out if out is not None else run.path / "eval", specs, source, env_config, config)
    return dataclasses.replace(plan, run_dir=run.path)


def check_settings(plan: EvalPlan) -> None:
    """Write ``eval_config.json`` on first use; refuse to resume records made with other settings."""
    path = plan.out / "eval_config.json"
    current = json.loads(json.dumps(plan.settings))
    if path.exists():
        saved = json.loads(path.read_text())
        if saved != current:
            diff = sorted(k for k in set(saved) | set(current) if saved.get(k) != current.get(k))
            raise InputError(
                f"{path}: the recorded episodes were made with other settings (differ in {diff}); "
                f"use another --out or remove {plan.out}"
            )
        return
    write_json_atomic(path, current)


# ---- results -------------------------------------------------------------------------------------------------


def write_summary(out: Path, records: list[EpisodeRecord]) -> dict[str, Any]:
    """``summary.json``: success, episodes and mean steps per (stage, split, task)."""
    rows = []
    splits = {(r.stage, r.task): r.split for r in records}
    steps: dict[tuple[int, str], list[int]] = {}
    for r in records:
        steps.setdefault((r.stage, r.task), []).append(r.steps)
    for (stage, task), (s, n) in sorted(success_rates(records).items()):
        rows.append(
            {
                "stage": stage,
                "task": task,
                "split": splits[(stage, task)],
                "successes": s,
                "episodes": n,
                "success_rate": s / n,
                "mean_steps": float(np.mean(steps[(stage, task)])),
            }
        )
    summary = {
        "cells": rows,
        "episodes": len(records),
        "success_rate": float(np.mean([r.success for r in records])) if records else None,
        "episode_wall_s_mean": float(np.mean([r.wall_s for r in records])) if records else None,
    }
    write_json_atomic(out / "summary.json", summary)
    return summary


def write_success_matrix(run_dir: str | Path, out: Path, records: list[EpisodeRecord]) -> dict[str, Any]:
    """``success_matrix.json`` over the run's finished stages and the lifelong tasks they learned."""
    from train.lifelong.rundir import LifelongRunDir

    run = LifelongRunDir(run_dir)
    stages = run.stages
    tasks = run.tasks_learned_by(stages[-1].index)
    lifelong = [r for r in records if r.split == "lifelong"]
    r = success_matrix(lifelong, [s.index for s in stages], tasks)
    column = {t: j for j, t in enumerate(tasks)}
    stage_columns = [[column[t] for t in s.new_tasks] for s in stages]
    doc: dict[str, Any] = {
        "r": r,
        "tasks": tasks,
        "stages": stage_columns,
        "suite": run.suite,
        "algo": run.algo,
        "seed": run.seed,
        "episodes": {f"{i}/{t}": n for (i, t), (_, n) in sorted(success_rates(lifelong).items())},
    }
    stage_of_task = [0] * len(tasks)
    for s, cols in enumerate(stage_columns):
        for j in cols:
            stage_of_task[j] = s
    missing = [
        (i, tasks[j]) for j, s in enumerate(stage_of_task) for i in range(s, len(stages)) if r[i][j] is None
    ]
    if missing:
        log.warning("success matrix incomplete: %d needed (stage, task) cells not evaluated", len(missing))
        doc["metrics"] = None
    else:
        doc["metrics"] = compute_metrics(r, stage_of_task, where=str(out / "success_matrix.json")).summary()
    write_json_atomic(out / "success_matrix.json", doc)
    return doc
