"""Upgrade a lifelong run directory in place to the format this code writes (``rundir.FORMAT_VERSION``).

Version 1 kept an algorithm's extra loss as one list, ``epoch_ifa_loss``; version 2 keeps each term under its
name. Version 2 could lack what trains (``trainable``, ``parameters`` and ``input_store`` in run.json and the
stage summaries): a run made before they were recorded, when every algorithm froze the front. Version 3 has
them: counted from the run's pretrained policy with its front frozen, as the trainer counts them, and a
``sequential`` or ``er`` run of that age, which trained the back only, becomes what that is called now
(``sequential_frozen``, ``er_frozen``).

Each step takes run.json or a stage summary from one version to the next. Every file is rewritten atomically
and carries its own version (run.json, each ``stages/stage_KK.json``, each checkpoint header's summary), so a
migration that was stopped is finished by running it again, and a current directory is left untouched. Every file is upgraded in
memory before the first is written, so a directory that cannot be upgraded is refused whole; run.json is written
last: its version says that the whole directory is done. The tensors of a checkpoint are written back unchanged.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from featurestore.errors import InputError
from featurestore.persist import write_json_atomic
from train.checkpoint import load_checkpoint
from train.lifelong.algorithms import ALGORITHMS, get_algorithm
from train.lifelong.rundir import (
    FORMAT_VERSION,
    RUN_FILE,
    LifelongRunDir,
    stage_checkpoint_path,
    stage_summary_path,
)
from train.lifelong.trainer import set_trainable, trainable_parts
from train.weights import load_weights, save_weights

#: The records of what trains that a stage summary shares with run.json (a version-2 run made before them lacks
#: both).
TRAINED_KEYS = ("trainable", "parameters")

#: The names version 2 gives the extra loss terms of each algorithm that had them when version 1 kept one list
#: ``epoch_ifa_loss`` for all of them; an algorithm not listed had none (its list holds only nulls).
V2_TERMS: dict[str, tuple[str, ...]] = {
    "mlr_ifa": ("ifa",),
    "ewc": ("ewc",),
    "m2distill": ("distill_latent", "distill_policy"),
}


def _summary_v1_to_v2(summary: dict[str, Any], algo: str, run: dict[str, Any], where: str) -> dict[str, Any]:
    """``epoch_ifa_loss`` becomes ``epoch_extra_losses``, one list per term the algorithm names."""
    upgraded = {k: v for k, v in summary.items() if k != "epoch_ifa_loss"}
    means = summary["epoch_ifa_loss"]
    names = V2_TERMS.get(algo, ())
    if any(m is not None for m in means) and len(names) != 1:
        why = (
            f"version 1 logged the sum of its terms {list(names)}, which version 2 records apart"
            if names
            else "version 2 knows no extra loss term of this algorithm"
        )
        raise InputError(
            f"{where}: --algo {algo}'s extra loss cannot be migrated ({why}); train the run anew"
        )
    upgraded["epoch_extra_losses"] = {name: list(means) for name in names}
    upgraded["schema_version"] = 2
    return upgraded


def _summary_v2_to_v3(summary: dict[str, Any], algo: str, run: dict[str, Any], where: str) -> dict[str, Any]:
    """What the stage trained, where it was not recorded: the run's (every stage trains the same parts)."""
    return {**{key: run[key] for key in TRAINED_KEYS}, **summary, "schema_version": 3}


#: version -> the step that upgrades a stage summary of that version to the next, given the run's algorithm (as
#: the directory recorded it) and its run.json in the current version.
SUMMARY_STEPS: dict[int, Callable[[dict[str, Any], str, dict[str, Any], str], dict[str, Any]]] = {
    1: _summary_v1_to_v2,
    2: _summary_v2_to_v3,
}


def upgraded_summary(summary: dict[str, Any], algo: str, run: dict[str, Any], where: str) -> dict[str, Any]:
    """``summary`` (a stage summary of any known version) in the current version."""
    version = _known_version(summary.get("schema_version", 1), where)
    while version < FORMAT_VERSION:
        summary = SUMMARY_STEPS[version](summary, algo, run, where)
        version = summary["schema_version"]
    return summary


def upgraded_run_file(meta: dict[str, Any], where: str) -> dict[str, Any]:
    """run.json (any known version) in the current version. Up to version 2 only its version changes; a run
    without the records of what trains gets them (the module docstring)."""
    version = _known_version(meta.get("schema_version", 1), where)
    if version == FORMAT_VERSION:
        return meta
    upgraded = {**meta, "schema_version": FORMAT_VERSION}
    if "trainable" in meta:
        return upgraded
    algo = meta["algo"]
    if get_algorithm(algo).trains_front:
        frozen = f"{algo}_frozen"
        if frozen not in ALGORITHMS or ALGORITHMS[frozen].trains_front:
            raise InputError(
                f"{where}: made when --algo {algo} trained only the decoder and head, which no algorithm of "
                "this code does under another name; train the run anew"
            )
        upgraded["algo"], upgraded["config"] = frozen, {**meta["config"], "algo": frozen}
    try:
        policy, _, _ = load_checkpoint(meta["pretrain_checkpoint"])
    except InputError as err:
        raise InputError(
            f"{where}: what the run trained is counted on its pretrained policy: {err}"
        ) from None
    set_trainable(policy, trains_front=False)
    trainable, parameters = trainable_parts(policy)
    return {**upgraded, "trainable": trainable, "parameters": parameters, "input_store": None}


def _known_version(version: Any, where: str) -> int:
    """``version`` when this code can read or upgrade it; ``InputError`` naming ``where`` otherwise."""
    if version != FORMAT_VERSION and version not in SUMMARY_STEPS:
        raise InputError(
            f"{where}: format version {version!r} is not one this code knows (1 to {FORMAT_VERSION}); "
            "use the code that made it"
        )
    return int(version)


def migrate_run_dir(path: str | os.PathLike) -> list[Path]:
    """Upgrade the lifelong run directory ``path`` in place; the files rewritten (none: already current)."""
    run = LifelongRunDir(path)
    meta = upgraded_run_file(run.meta, str(run.path / RUN_FILE))
    if meta is run.meta:
        return []
    summaries: dict[Path, dict[str, Any]] = {}
    checkpoints: dict[Path, tuple[dict[str, Any], dict[str, Any]]] = {}
    for index in range(len(run.planned_stages)):
        summary_file, checkpoint = stage_summary_path(run.path, index), stage_checkpoint_path(run.path, index)
        if summary_file.is_file():
            summary = _read_json(summary_file)
            summaries[summary_file] = upgraded_summary(summary, run.algo, meta, str(summary_file))
        if checkpoint.is_file():
            tensors, header = load_weights(checkpoint)
            header["summary"] = upgraded_summary(header["summary"], run.algo, meta, str(checkpoint))
            if meta["algo"] != run.algo:  # renamed: the stage's recorded config says so too
                header["config"] = {**header["config"], "algo": meta["algo"]}
            checkpoints[checkpoint] = tensors, header
    for summary_file, summary in summaries.items():
        write_json_atomic(summary_file, summary)
    for checkpoint, (tensors, header) in checkpoints.items():
        save_weights(checkpoint, tensors, header, readable_copy=False)
    write_json_atomic(run.path / RUN_FILE, meta)
    return [*summaries, *checkpoints, run.path / RUN_FILE]


def run_dirs_below(root: str | os.PathLike) -> Iterator[Path]:
    """``root`` when it is a lifelong run directory, else every lifelong run directory below it (a `pipeline run`
    output's ``lifelong/<algo>_seed<s>``), in sorted order, without walking into feature stores."""
    root = Path(root)
    if (root / RUN_FILE).is_file():
        yield root
        return
    for parent, dirs, files in os.walk(root):
        if RUN_FILE in files:
            dirs.clear()
            yield Path(parent)
            continue
        dirs[:] = sorted(d for d in dirs if not d.endswith(".zarr"))


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: not valid JSON ({err})") from None
