"""The demonstrations a store is built from: the job's tasks and their demo files (``resolve_tasks``), the
demos used of each (``select_demos``: the first N in key order, NaN/inf inputs refused), and the checks that
keep a store to one render LOD, one demo format and one selection of demos (``check_render_lod``,
``check_demo_format``, ``check_demos``). Every store builder runs them before it writes anything.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from featurestore.episodes import source_key
from featurestore.errors import InputError
from featurestore.persist import to_dict
from featurestore.schema import TaskInfo
from featurestore.store import FeatureStore
from sim.render_lod import recorded_identity
from train.config import PROPRIO_PARTS
from train.protocols import DemoCounts

log = logging.getLogger(__name__)


def _natural_key(key: str) -> tuple:
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", key))


@dataclass(frozen=True)
class SourceTask:
    """A task of the job: its table row and demo file."""

    info: TaskInfo
    path: Path


def render_lod_of(tasks: Sequence[SourceTask]) -> str:
    """The one render LOD the tasks' demo files were made at; a mix is refused, naming a file of each."""
    from pipeline.demos.sources import open_demo_file

    lods: dict[str, Path] = {}
    for task in tasks:
        lods.setdefault(open_demo_file(task.path).render_lod, task.path)
    if len(lods) > 1:
        raise InputError(
            "demo files rendered at different levels of detail: "
            + ", ".join(f"{lod} ({path})" for lod, path in lods.items())
            + "; regenerate them with one --render-lod"
        )
    return next(iter(lods), "full")


def check_render_lod(store: FeatureStore, lod: str) -> None:
    """Record ``lod`` in a new store's attributes; refuse to add data of another LOD to an existing one (its
    record read as every recorded LOD is, ``recorded_identity``)."""
    recorded = store.attrs.get("render_lod")
    if recorded is None:  # a new store (or one whose creation was stopped before its records were written)
        store.set_attrs({"render_lod": lod})
    elif recorded_identity(recorded) != lod:
        raise InputError(f"{store.url}: holds frames rendered at LOD {recorded!r}, these demos at {lod!r}")


def demo_format_of(tasks: Sequence[SourceTask]) -> dict[str, Any]:
    """The one ``source_record`` of the tasks' demo sources (format, real proprio parts, frame orientation);
    HDF5 and LeRobot sources mixed in one job are refused, naming a source of each."""
    from pipeline.demos.sources import source_record

    records: dict[str, tuple[dict[str, Any], Path]] = {}
    for task in tasks:
        record = source_record(task.path)
        records.setdefault(json.dumps(record, sort_keys=True), (record, task.path))
    if len(records) > 1:
        raise InputError(
            "demonstrations of different formats in one job: "
            + "; ".join(f"{_describe_format(r)} ({path})" for r, path in records.values())
            + "; a store holds one kind (LeRobot LIBERO has no joint angles): encode them into separate stores"
        )
    return next(iter(records.values()))[0] if records else source_record("")


def _describe_format(record: Mapping[str, Any]) -> str:
    extra = f", frames assumed {record['orientation']}" if "orientation" in record else ""
    return f"{record['format']} (proprio parts {', '.join(record['proprio_parts'])}{extra})"


def check_demo_format(store: FeatureStore, record: Mapping[str, Any]) -> None:
    """Record the demonstrations' format in a new store (attributes ``demo_format`` and ``proprio_parts``, sealed
    by the store's attribute digests); refuse to add demonstrations of another format (HDF5 and LeRobot mixed,
    or LeRobot frames read under another orientation) to an existing one."""
    fmt = {k: v for k, v in record.items() if k != "proprio_parts"}
    recorded = store.attrs.get("demo_format")
    if recorded is None:  # a new store (or one whose creation was stopped before its records were written)
        store.set_attrs({"demo_format": fmt, "proprio_parts": list(record["proprio_parts"])})
        return
    held = store.record("proprio_parts")
    if recorded != fmt or list(held) != list(record["proprio_parts"]):
        raise InputError(
            f"--store {store.url}: holds {_describe_format({**recorded, 'proprio_parts': held})} demonstrations, "
            f"these are {_describe_format(record)}; HDF5 and LeRobot sources are not mixed in one store: use a "
            "new --store"
        )


def refuse_missing_parts(inputs: Sequence[str], held: Sequence[str], checkpoint: str | None) -> None:
    """Refuse to encode latents with a front whose state token reads proprio parts the demonstrations lack
    (their columns are zeros): ``InputError`` naming the parts and the option that pretrains without them."""
    missing = [p for p in inputs if p not in held]
    if missing:
        raise InputError(
            f"--checkpoint {checkpoint}: its state token reads {', '.join(missing)}, which these demonstrations "
            f"do not have (they hold {', '.join(held)}); pretrain it with --state-inputs {','.join(held)}"
        )


def _refuse_unknown_tasks(suite: str, found: dict[str, Path]) -> None:
    """``InputError`` naming the demo files of ``DIR/<suite>/`` whose task the suite does not have (a misnamed
    file, or one of another suite), which would otherwise be left out without a word."""
    from pipeline.demos.schema import DEMO_FILE_SUFFIX
    from sim.envs import suite_tasks

    known = [t.name for t in suite_tasks(suite)]
    unknown = [(name, path) for name, path in found.items() if name not in known]
    if not unknown:
        return
    name, path = unknown[0]
    others = f" (and {', '.join(p.name for _, p in unknown[1:])})" if len(unknown) > 1 else ""
    shown = ", ".join(known[:10]) + (f", ... ({len(known)} in all)" if len(known) > 10 else "")
    raise InputError(
        f"{path}{others}: {suite} has no task {name!r}; its tasks are {shown}. Rename the file to "
        f"<task>{DEMO_FILE_SUFFIX} or move it out of {path.parent}"
    )


def resolve_tasks(data_dir: str, suite: str, wanted: Sequence[str]) -> list[SourceTask]:
    """Tasks of protocol ``suite`` that have demo files under ``data_dir``, in protocol order (base first).

    ``wanted`` narrows them by task name or by position in the protocol (``0``.. base, then lifelong).
    """
    from pipeline.demos import DemoFormatError, find_demo_files, open_demo_file
    from train.protocols import get_protocol, task_name

    protocol = get_protocol(suite)
    refs = [(ref, "base") for ref in protocol.base] + [(ref, "lifelong") for ref in protocol.lifelong]
    files: dict[str, dict[str, Path]] = {}
    for s in protocol.suites:
        try:
            files[s] = {name: Path(p) for name, p in find_demo_files(data_dir, s).items()}
        except DemoFormatError:  # a malformed LeRobot dataset: its error names the file or feature
            raise
        except (FileNotFoundError, InputError):  # no demos of this suite
            continue
    for s, found in files.items():
        _refuse_unknown_tasks(s, found)
    if not any(files.values()):
        raise InputError(f"--data {data_dir}: no demo files for suite(s) {list(protocol.suites)}")
    named = [(task_name(ref), ref, split) for ref, split in refs]
    if wanted:
        names = {n for n, _, _ in named}
        picked = set()
        for w in wanted:
            if w.isdigit() and int(w) < len(named):
                picked.add(named[int(w)][0])
            elif w in names:
                picked.add(w)
            else:
                raise InputError(
                    f"--tasks: {w!r} is neither a task of {suite} nor a position 0..{len(named) - 1}"
                )
        named = [t for t in named if t[0] in picked]
    tasks = []
    for name, ref, split in named:
        path = files.get(ref.suite, {}).get(name)
        if path is None:
            if wanted:
                raise InputError(f"--data {data_dir}: no demo file for task {name!r} ({ref.suite})")
            log.warning("no demo file for %s task %s; skipped", ref.suite, name)
            continue
        instruction = open_demo_file(path).instruction
        tasks.append(SourceTask(TaskInfo(name, ref.suite, instruction, split), path))
    return tasks


def demo_lengths(path: Path) -> list[tuple[str, int]]:
    """(demo key, length) of each demo of a file, in natural key order."""
    from pipeline.demos import open_demo_file

    lengths = dict(open_demo_file(path).lengths)
    return [(k, int(lengths[k])) for k in sorted(lengths, key=_natural_key)]


def check_finite_inputs(tasks: Sequence[SourceTask], selected: Sequence[Sequence[tuple[str, int]]]) -> None:
    """Refuse (``DemoFormatError`` naming file, demo and key) selected demos whose actions or proprio hold NaN
    or inf: the float inputs that enter a store, checked before anything is written."""
    from pipeline.demos import open_demo_file

    datasets = ("actions", *(f"obs/{k}" for k in PROPRIO_PARTS))
    for task, keys in zip(tasks, selected, strict=True):
        open_demo_file(task.path).check_finite([key for key, _ in keys], datasets)


def select_demos(
    tasks: Sequence[SourceTask], demos: DemoCounts, check_values: bool = True
) -> list[list[tuple[str, int]]]:
    """Per task, (demo key, length) of the demos used: the first ``demos.of(split)`` in natural key order.

    A file holding fewer demos than asked is an InputError naming the option; with ``check_values``, a selected
    demo whose actions or proprio hold NaN/inf is a ``DemoFormatError`` naming file, demo and key
    (``check_finite_inputs``): every store builder selects its demos here before writing anything.
    """
    selected = []
    for task in tasks:
        keys = demo_lengths(task.path)
        n = demos.of(task.info.split)
        if n is not None and len(keys) < n:
            raise InputError(
                f"--demos-{task.info.split} {n}: {task.path} holds only {len(keys)} demonstrations of task "
                f"{task.info.name!r}"
            )
        selected.append(keys if n is None else keys[:n])
    if check_values:
        check_finite_inputs(tasks, selected)
    return selected


def _count(n: int | None) -> str:
    return "all" if n is None else str(n)


def check_demos(
    store: FeatureStore,
    demos: DemoCounts,
    tasks: Sequence[SourceTask],
    selected: Sequence[Sequence[tuple[str, int]]],
) -> None:
    """Refuse (before writing anything) to add demos selected with other counts than the store's (its ``demos``
    attribute, absent only in a new store), or other demos: a task it holds must hold exactly the demos this job
    selects, from the same files.
    """
    recorded = store.attrs.get("demos")
    if recorded is not None and recorded != to_dict(demos):
        raise InputError(
            f"--store {store.url}: holds {_count(recorded['base'])} / {_count(recorded['lifelong'])} "
            f"demonstrations per base / lifelong task, this job selects {_count(demos.base)} / "
            f"{_count(demos.lifelong)} (--demos-base / --demos-lifelong); use the same counts or a new store"
        )
    names = {t.name: i for i, t in enumerate(store.tasks)}
    episodes = store.episodes(committed_only=False)
    for task, keys in zip(tasks, selected, strict=True):
        if task.info.name not in names:
            continue
        mine = episodes.task_id == names[task.info.name]
        sources = zip(episodes.source_file[mine], episodes.demo_key[mine], strict=True)
        held = {source_key(f, k) for f, k in sources}
        wanted = {source_key(str(task.path), key) for key, _ in keys}
        if held and held != wanted:
            other = sorted({f for f, _ in held} - {f for f, _ in wanted})
            raise InputError(
                f"--store {store.url}: holds {len(held)} demonstrations of task {task.info.name!r}"
                + (f" from {', '.join(other)}" if other else "")
                + f", --demos-{task.info.split} {_count(demos.of(task.info.split))} selects {len(wanted)} of "
                f"{task.path}; use the same count and files or a new store"
            )
