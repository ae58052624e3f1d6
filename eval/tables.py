"""Parquet tables of evaluations, training and the feature store: their schemas, writers and readers.

Each table has one explicit ``pyarrow`` schema (``SCHEMAS``; each column's meaning is its field metadata
``description``, the same text as in docs/tables.md) and is written atomically (a temporary file beside the
target, then ``os.replace``), so a reader sees the old table or the new one, never half a file.

A run's tables carry its identity as columns (``run``, ``algo``, ``suite``, ``seed``) rather than as Hive
partition directories: run directories live wherever ``pipeline run`` or ``--out`` put them, and a file that
names its run stays right when it is copied or globbed (``runs/**/eval/metrics.parquet`` in duckdb or polars).

Where they are, relative to a run (``RUN_TABLES``): ``eval/{episodes,success,metrics}.parquet``, written by
``pipeline eval`` (episodes also by a failed or interrupted eval, from the complete lines of
``episodes.jsonl``, which stays the crash-safe log) and again by ``pipeline report``;
``tables/{losses,loss_terms,stages}.parquet``, written by ``pipeline report`` from the stage files, beside the
tables the run's algorithm records (its ``run_tables``: ``mlr_ifa``'s ``similarity`` and ``ifa_pairs``). The
store's index goes to ``store_episodes.parquet`` and ``store_tasks.parquet`` (``pipeline store
export-index``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from eval.metrics import stage_of_task_from_stages
from eval.records import EpisodeLog, EpisodeRecord
from featurestore.errors import InputError
from featurestore.persist import atomic_path
from featurestore.store import FeatureStore

if TYPE_CHECKING:
    from train.lifelong.rundir import LifelongRunDir

log = logging.getLogger(__name__)


def _field(name: str, type_: pa.DataType, description: str, nullable: bool = False) -> pa.Field:
    return pa.field(name, type_, nullable=nullable, metadata={"description": description})


def _schema(name: str, fields: list[pa.Field], version: int = 1) -> pa.Schema:
    """Table ``name``'s schema; ``version`` (in its metadata, ``schema_version``) is raised when its columns
    change."""
    return pa.schema(fields, metadata={"table": name, "schema_version": str(version)})


_RUN_FIELDS = [
    _field(
        "run",
        pa.string(),
        "absolute path of the lifelong run directory (a checkpoint eval: of the checkpoint file); "
        "null from `pipeline similarity --parquet`",
        nullable=True,
    ),
    _field("algo", pa.string(), "the run's lifelong algorithm; null outside a lifelong run", nullable=True),
    _field(
        "suite",
        pa.string(),
        "the run's protocol (libero_object, libero_goal, libero_50); null outside a lifelong run",
        nullable=True,
    ),
    _field("seed", pa.int64(), "the run's training seed; null outside a lifelong run", nullable=True),
]

_STAGE_SIM = "lifelong stage (0-based) whose IFA pair selection this is; null from `pipeline similarity`"

SCHEMAS: dict[str, pa.Schema] = {
    "episodes": _schema(
        "episodes",
        [
            *_RUN_FIELDS,
            _field("stage", pa.int32(), "stage of the evaluated policy, 0-based; -1 for a checkpoint eval"),
            _field("task", pa.string(), "task name"),
            _field("task_suite", pa.string(), "LIBERO suite holding the task (`suite` in episodes.jsonl)"),
            _field("split", pa.string(), "base or lifelong"),
            _field("episode", pa.int32(), "episode number k of (stage, task), 0-based"),
            _field("init_index", pa.int32(), "fixed LIBERO init state the episode started from"),
            _field("episode_seed", pa.int64(), "the episode's seed (`seed` in episodes.jsonl)"),
            _field("steps", pa.int32(), "env steps taken"),
            _field("success", pa.bool_(), "the task was solved within the step limit"),
            _field("wall_s", pa.float64(), "wall-clock seconds of the episode"),
            _field("worker", pa.string(), "the worker that ran it"),
        ],
    ),
    "success": _schema(
        "success",
        [
            *_RUN_FIELDS,
            _field("stage", pa.int32(), "row i of the success matrix: the policy after stage i, 0-based"),
            _field("task", pa.string(), "lifelong task name"),
            _field("task_index", pa.int32(), "column j of the success matrix (the order tasks are learned)"),
            _field("learned_at", pa.int32(), "stage (0-based) that learns the task: its diagonal row"),
            _field(
                "successes",
                pa.int32(),
                "successful episodes of the cell; null where the file recorded no episode counts",
                nullable=True,
            ),
            _field(
                "episodes",
                pa.int32(),
                "episodes of the cell (0: not evaluated); null where the file recorded no episode counts",
                nullable=True,
            ),
            _field(
                "rate",
                pa.float64(),
                "success rate r[i][j] in [0, 1]; null where not evaluated",
                nullable=True,
            ),
        ],
    ),
    "metrics": _schema(
        "metrics",
        [
            *_RUN_FIELDS,
            _field("complete", pa.bool_(), "every cell the metrics need is evaluated"),
            _field("fwt", pa.float64(), "FWT as a fraction; null when incomplete", nullable=True),
            _field(
                "nbt",
                pa.float64(),
                "NBT as a fraction; null when incomplete or undefined (one task)",
                nullable=True,
            ),
            _field("auc", pa.float64(), "AUC as a fraction; null when incomplete", nullable=True),
        ],
    ),
    "losses": _schema(
        "losses",
        [
            *_RUN_FIELDS,
            _field("phase", pa.string(), "pretrain or lifelong"),
            _field("stage", pa.int32(), "lifelong stage, 0-based; null for pretraining", nullable=True),
            _field("epoch", pa.int32(), "epoch of the phase (of the stage), 1-based"),
            _field(
                "bc_loss",
                pa.float64(),
                "mean BC loss (GMM negative log-likelihood) of the epoch: over windows in pretraining, "
                "over batches in a lifelong stage",
            ),
            _field(
                "lr",
                pa.float64(),
                "learning rate of the epoch's last optimizer step; null where the run did not record it",
                nullable=True,
            ),
            _field(
                "replay_share",
                pa.float64(),
                "fraction of the epoch's windows drawn from the replay buffer; null for pretraining and for "
                "stages that did not record it",
                nullable=True,
            ),
        ],
        version=2,  # 1 had an ifa_loss column: the loss_terms table now
    ),
    "loss_terms": _schema(
        "loss_terms",
        [
            *_RUN_FIELDS,
            _field("stage", pa.int32(), "lifelong stage, 0-based"),
            _field("epoch", pa.int32(), "epoch of the stage, 1-based"),
            _field(
                "term",
                pa.string(),
                "name of the algorithm's extra loss term (its `loss_terms`: ifa, ewc, ...)",
            ),
            _field(
                "loss",
                pa.float64(),
                "mean of the term (before its weight) over the epoch's batches that had it; null when none "
                "had it",
                nullable=True,
            ),
        ],
    ),
    "stages": _schema(
        "stages",
        [
            *_RUN_FIELDS,
            _field("stage", pa.int32(), "lifelong stage, 0-based"),
            _field("wall_seconds", pa.float64(), "wall-clock seconds the stage's training took"),
            _field("optimizer_steps", pa.int64(), "optimizer steps of the stage"),
            _field("current_steps", pa.int64(), "store steps of the stage's new tasks trained on"),
            _field("replay_steps", pa.int64(), "buffer steps replayed in the stage"),
            _field(
                "buffer_steps",
                pa.int64(),
                "steps in the replay buffer after the stage; null where not recorded",
                nullable=True,
            ),
            _field(
                "buffer_bytes",
                pa.int64(),
                "bytes the replay buffer holds after the stage (latents, or raw frames + proprio for raw "
                "replay); null where not recorded",
                nullable=True,
            ),
        ],
    ),
    "similarity": _schema(
        "similarity",
        [
            *_RUN_FIELDS,
            _field("stage", pa.int32(), _STAGE_SIM, nullable=True),
            _field("store", pa.string(), "latent store the similarity was computed from"),
            _field("modality", pa.string(), "token of the store's layout (agentview, language, ...)"),
            _field("task_a_id", pa.int32(), "store task id of the row task"),
            _field("task_a", pa.string(), "row task name"),
            _field("task_b_id", pa.int32(), "store task id of the column task"),
            _field("task_b", pa.string(), "column task name"),
            _field(
                "similarity",
                pa.float64(),
                "mean cosine over all pairs of the two tasks' steps of the token (a run's old tasks, or "
                "with `--replay`: their replay buffer steps)",
            ),
        ],
    ),
    "ifa_pairs": _schema(
        "ifa_pairs",
        [
            *_RUN_FIELDS,
            _field("stage", pa.int32(), _STAGE_SIM, nullable=True),
            _field("old_task", pa.string(), "old task of the pair"),
            _field("new_task", pa.string(), "new task of the pair"),
        ],
    ),
    "store_episodes": _schema(
        "store_episodes",
        [
            _field("store", pa.string(), "the store's path or URL"),
            _field("episode_id", pa.int64(), "row of the store's episode index"),
            _field("task_id", pa.int32(), "store task id"),
            _field("task", pa.string(), "task name"),
            _field("start", pa.int64(), "global step of the episode's first step"),
            _field("length", pa.int64(), "steps"),
            _field("success", pa.bool_(), "the demonstration succeeded; null when unknown", nullable=True),
            _field("source_file", pa.string(), "demonstration file it was encoded from"),
            _field("demo_key", pa.string(), "demonstration key in that file"),
        ],
    ),
    "store_tasks": _schema(
        "store_tasks",
        [
            _field("store", pa.string(), "the store's path or URL"),
            _field("task_id", pa.int32(), "store task id"),
            _field("name", pa.string(), "task name"),
            _field("suite", pa.string(), "LIBERO suite holding the task"),
            _field("instruction", pa.string(), "language instruction"),
            _field("split", pa.string(), "base or lifelong"),
            _field("episodes", pa.int64(), "committed episodes"),
            _field("steps", pa.int64(), "steps of the committed episodes"),
        ],
    ),
}

#: Where a run's tables are, relative to the run directory.
RUN_TABLES = {
    "episodes": "eval/episodes.parquet",
    "success": "eval/success.parquet",
    "metrics": "eval/metrics.parquet",
    "losses": "tables/losses.parquet",
    "loss_terms": "tables/loss_terms.parquet",
    "stages": "tables/stages.parquet",
    "similarity": "tables/similarity.parquet",
    "ifa_pairs": "tables/ifa_pairs.parquet",
}


@dataclasses.dataclass(frozen=True)
class RunKey:
    """The identity columns of a run's rows (null where unknown, as in a checkpoint eval)."""

    run: str | None
    algo: str | None = None
    suite: str | None = None
    seed: int | None = None

    def row(self, **values: Any) -> dict[str, Any]:
        """One table row: these columns plus ``values``."""
        return {**dataclasses.asdict(self), **values}


# ---- reading and writing -------------------------------------------------------------------------------------


def write_table(path: str | os.PathLike, name: str, rows: Sequence[Mapping[str, Any]]) -> Path:
    """Write ``rows`` (dicts with exactly the schema's columns) as table ``name`` to ``path``, atomically."""
    schema = SCHEMAS[name]
    columns = set(schema.names)
    for row in rows:
        if row.keys() != columns:
            raise ValueError(f"{name} row has columns {sorted(row)}, the schema {sorted(columns)}")
    table = pa.Table.from_pylist(list(rows), schema=schema)
    with atomic_path(path, suffix=".parquet") as tmp:
        pq.write_table(table, tmp)
    return Path(path)


def check_schema(path: str | os.PathLike, name: str) -> None:
    """InputError naming ``path`` unless it is a Parquet file with table ``name``'s columns and types."""
    try:
        found = pq.read_schema(path)
    except (OSError, pa.ArrowException) as err:
        raise InputError(f"{path}: not a readable Parquet file ({err})") from None
    expected = SCHEMAS[name]
    if not found.equals(expected):
        raise InputError(
            f"{path}: columns {_describe(found)} are not those of the {name!r} table {_describe(expected)} "
            "(docs/tables.md)"
        )


def _describe(schema: pa.Schema) -> str:
    return "[" + ", ".join(f"{f.name}: {f.type}{'' if f.nullable else ' not null'}" for f in schema) + "]"


def read_table(path: str | os.PathLike, name: str) -> pa.Table:
    """Table ``name`` from ``path``, its schema checked first."""
    check_schema(path, name)
    return pq.read_table(path, schema=SCHEMAS[name])


def dataset(paths: Iterable[str | os.PathLike], name: str) -> ds.Dataset:
    """One ``pyarrow.dataset`` of table ``name`` over ``paths`` (each file's schema checked first)."""
    files = list(dict.fromkeys(str(p) for p in paths))
    for file in files:
        check_schema(file, name)
    return ds.dataset(files, schema=SCHEMAS[name], format="parquet")


def run_dataset(runs: Iterable[str | os.PathLike], name: str) -> ds.Dataset:
    """Table ``name`` of every run in ``runs`` that has it, as one dataset (``RUN_TABLES`` locations)."""
    return dataset([p for run in runs if (p := Path(run) / RUN_TABLES[name]).is_file()], name)


# ---- evaluation ----------------------------------------------------------------------------------------------


def episode_rows(records: Iterable[EpisodeRecord], key: RunKey) -> list[dict[str, Any]]:
    """Rows of ``records``; their ``suite`` and ``seed`` become ``task_suite`` and ``episode_seed``."""
    return [
        key.row(
            stage=r.stage,
            task=r.task,
            task_suite=r.suite,
            split=r.split,
            episode=r.episode,
            init_index=r.init_index,
            episode_seed=r.seed,
            steps=r.steps,
            success=r.success,
            wall_s=r.wall_s,
            worker=r.worker,
        )
        for r in records
    ]


def write_episodes_table(eval_dir: str | os.PathLike, key: RunKey) -> Path | None:
    """``episodes.parquet`` from the complete lines of ``eval_dir/episodes.jsonl``; None without a log."""
    episode_log = EpisodeLog(Path(eval_dir) / "episodes.jsonl")
    if not episode_log.path.is_file():
        return None
    return write_table(Path(eval_dir) / "episodes.parquet", "episodes", episode_rows(episode_log.read(), key))


def success_rows(key: RunKey, matrix: Mapping[str, Any], where: str) -> list[dict[str, Any]]:
    """One row per cell of a success-matrix document (``r``, ``tasks``, ``stages``, optional ``episodes``)."""
    tasks, r = matrix["tasks"], matrix["r"]
    if not isinstance(r, list) or any(not isinstance(row, list) or len(row) != len(tasks) for row in r):
        raise InputError(f"{where}: 'r' must be a list of rows of {len(tasks)} entries, one per task")
    learned_at = stage_of_task_from_stages(matrix["stages"], len(tasks), where)
    counts = matrix.get("episodes")
    rows = []
    for i, row in enumerate(r):
        for j, (task, rate) in enumerate(zip(tasks, row, strict=True)):
            if rate is not None and (isinstance(rate, bool) or not isinstance(rate, int | float)):
                raise InputError(f"{where}: r[{i}][{j}] = {rate!r} is not a success rate")
            episodes = None if counts is None else int(counts.get(f"{i}/{task}", 0))
            successes = None if episodes is None else 0 if rate is None else round(rate * episodes)
            rows.append(
                key.row(
                    stage=i,
                    task=task,
                    task_index=j,
                    learned_at=learned_at[j],
                    successes=successes,
                    episodes=episodes,
                    rate=rate,
                )
            )
    return rows


def write_matrix_tables(eval_dir: str | os.PathLike, key: RunKey, matrix: Mapping[str, Any]) -> None:
    """``success.parquet`` and ``metrics.parquet`` of a success-matrix document; its ``metrics`` ({fwt, nbt,
    auc} or None when incomplete) fill the metrics row."""
    eval_dir = Path(eval_dir)
    where = str(eval_dir / "success_matrix.json")
    metrics = matrix["metrics"]
    values = {k: None if metrics is None else metrics[k] for k in ("fwt", "nbt", "auc")}
    write_table(eval_dir / "success.parquet", "success", success_rows(key, matrix, where))
    write_table(eval_dir / "metrics.parquet", "metrics", [key.row(complete=metrics is not None, **values)])


# ---- training ------------------------------------------------------------------------------------------------


def write_training_tables(run_dir: str | os.PathLike, key: RunKey) -> None:
    """``RUN/tables/``: losses (pretraining and every finished stage), each stage's cost, and the tables of the
    run's algorithm's own (its ``run_tables``: IFA's pairs and similarity matrices). The losses also as
    TensorBoard event files in ``RUN/tensorboard`` when ``tensorboard`` is installed (``eval.loss_events``)."""
    from eval.loss_events import EVENTS_DIR, write_loss_events
    from train.lifelong.rundir import LifelongRunDir

    run = LifelongRunDir(run_dir)
    run.check_format()
    summaries = _stage_summaries(run)
    out = run.path / "tables"
    losses = write_table(out / "losses.parquet", "losses", _loss_rows(run, summaries, key))
    terms = write_table(out / "loss_terms.parquet", "loss_terms", _loss_term_rows(summaries, key))
    write_loss_events(read_table(losses, "losses"), read_table(terms, "loss_terms"), run.path / EVENTS_DIR)
    write_table(
        out / "stages.parquet", "stages", [_stage_row(index, summary, key) for index, summary in summaries]
    )
    for name, rows in _algorithm_tables(run, summaries).items():
        write_table(run.path / RUN_TABLES[name], name, [key.row(**row) for row in rows])


def _algorithm_tables(
    run: LifelongRunDir, summaries: list[tuple[int, dict[str, Any]]]
) -> dict[str, list[dict[str, Any]]]:
    """The tables of its own the run's algorithm records (``run_tables``); none, with a warning, for an algorithm
    this installation does not register (a run made with a plugin it lacks)."""
    from train.lifelong.algorithms import ALGORITHMS

    if run.algo not in ALGORITHMS:
        log.warning("%s: algorithm %r is not registered here, so none of its own tables", run.path, run.algo)
        return {}
    tables = ALGORITHMS[run.algo]().run_tables(run, summaries)
    if unknown := sorted(set(tables) - set(RUN_TABLES)):
        raise TypeError(f"{run.algo}.run_tables: {unknown} are not run tables ({sorted(RUN_TABLES)})")
    return tables


def _stage_summaries(run: LifelongRunDir) -> list[tuple[int, dict[str, Any]]]:
    """(stage index, stages/stage_KK.json) of every finished stage that has its summary."""
    from train.lifelong.rundir import stage_summary_path

    found = []
    for stage in run.stages:
        path = stage_summary_path(run.path, stage.index)
        if not path.is_file():
            log.warning("%s: missing, stage %d left out of the loss and pair tables", path, stage.index + 1)
            continue
        try:
            found.append((stage.index, json.loads(path.read_text())))
        except json.JSONDecodeError as err:
            raise InputError(f"{path}: not valid JSON ({err})") from None
    return found


def _loss_rows(
    run: LifelongRunDir, summaries: list[tuple[int, dict[str, Any]]], key: RunKey
) -> list[dict[str, Any]]:
    """Pretraining epochs (the checkpoint's ``epoch_losses``), then every summarised stage's epochs."""
    from train.checkpoint import read_checkpoint

    checkpoint = Path(run.meta["pretrain_checkpoint"])
    meta: dict[str, Any] = {}
    if checkpoint.is_file():
        meta = read_checkpoint(checkpoint)["meta"]
    else:
        log.warning("%s: no pretraining checkpoint, its losses are left out", checkpoint)
    pretrain = meta.get("epoch_losses", [])
    rows = [
        key.row(
            phase="pretrain",
            stage=None,
            epoch=e + 1,
            bc_loss=float(loss),
            lr=lr,
            replay_share=None,
        )
        for e, (loss, lr) in enumerate(
            zip(pretrain, _padded(meta.get("epoch_lr"), len(pretrain)), strict=True)
        )
    ]
    for index, summary in summaries:
        epochs = len(summary["epoch_bc_loss"])
        columns = zip(
            summary["epoch_bc_loss"],
            _padded(summary.get("epoch_lr"), epochs),
            _padded(summary.get("epoch_replay_share"), epochs),
            strict=True,
        )
        for e, (bc, lr, share) in enumerate(columns):
            rows.append(
                key.row(phase="lifelong", stage=index, epoch=e + 1, bc_loss=bc, lr=lr, replay_share=share)
            )
    return rows


def _loss_term_rows(summaries: list[tuple[int, dict[str, Any]]], key: RunKey) -> list[dict[str, Any]]:
    """Every summarised stage's extra loss terms in long form: one row per (stage, epoch, term)."""
    return [
        key.row(stage=index, epoch=e + 1, term=term, loss=loss)
        for index, summary in summaries
        for term, means in summary["epoch_extra_losses"].items()
        for e, loss in enumerate(means)
    ]


def _stage_row(index: int, summary: dict[str, Any], key: RunKey) -> dict[str, Any]:
    """A finished stage's cost: its wall time, optimizer and data steps, and the buffer it leaves."""
    return key.row(
        stage=index,
        wall_seconds=float(summary["wall_seconds"]),
        optimizer_steps=int(summary["optimizer_steps"]),
        current_steps=int(summary["current_steps"]),
        replay_steps=int(summary["replay_steps"]),
        buffer_steps=summary.get("buffer_steps"),
        buffer_bytes=summary.get("buffer_bytes"),
    )


def _padded(values: list[Any] | None, n: int) -> list[Any]:
    """``values`` (recorded per epoch), or n None for an artefact written before they were recorded."""
    return list(values) if values is not None and len(values) == n else [None] * n


# ---- feature store -------------------------------------------------------------------------------------------


def export_store_index(store: FeatureStore, out_dir: str | os.PathLike) -> dict[str, Path]:
    """``store_episodes.parquet`` (one row per committed episode) and ``store_tasks.parquet`` in ``out_dir``."""
    eps = store.episodes()
    tasks = store.tasks
    episodes = [
        {
            "store": store.url,
            "episode_id": int(eps.id[k]),
            "task_id": int(eps.task_id[k]),
            "task": tasks[int(eps.task_id[k])].name,
            "start": int(eps.start[k]),
            "length": int(eps.length[k]),
            "success": None if eps.success[k] < 0 else bool(eps.success[k]),
            "source_file": str(eps.source_file[k]),
            "demo_key": str(eps.demo_key[k]),
        }
        for k in range(len(eps))
    ]
    task_rows = [
        {
            "store": store.url,
            "task_id": i,
            "name": task.name,
            "suite": task.suite,
            "instruction": task.instruction,
            "split": task.split,
            "episodes": int((eps.task_id == i).sum()),
            "steps": int(eps.length[eps.task_id == i].sum()),
        }
        for i, task in enumerate(tasks)
    ]
    out_dir = Path(out_dir)
    return {
        "store_episodes": write_table(out_dir / "store_episodes.parquet", "store_episodes", episodes),
        "store_tasks": write_table(out_dir / "store_tasks.parquet", "store_tasks", task_rows),
    }
