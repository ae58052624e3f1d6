"""IFA's tables of a finished run (``mlr_ifa``'s ``run_tables``, written by `pipeline report`): the pairs each
stage used (``ifa_pairs``), and the similarity matrices each stage's selection ranked (``similarity``),
recomputed from the store and the replay buffers as the trainer computed them, left out when the store is gone
or was rewritten. Schemas: ``eval.tables``, docs/tables.md."""

from __future__ import annotations

import logging
from typing import Any

from featurestore.replay import ReplayBuffer
from featurestore.similarity import similarity_rows
from featurestore.store import FeatureStore
from train.lifelong.ifa_pairs import buffer_similarities, select_ifa_pairs
from train.lifelong.rundir import LifelongRunDir

log = logging.getLogger(__name__)


def ifa_tables(
    run: LifelongRunDir, summaries: list[tuple[int, dict[str, Any]]]
) -> dict[str, list[dict[str, Any]]]:
    """The run's ``ifa_pairs`` rows and, where a stage selected among old tasks, its ``similarity`` rows."""
    tables = {
        "ifa_pairs": [
            {"stage": index, "old_task": old, "new_task": new}
            for index, summary in summaries
            for old, new in summary["ifa_pairs"]
        ]
    }
    similarity = _similarity_rows(run, summaries)
    if similarity is not None:
        tables["similarity"] = similarity
    return tables


def _similarity_rows(
    run: LifelongRunDir, summaries: list[tuple[int, dict[str, Any]]]
) -> list[dict[str, Any]] | None:
    """Similarity rows of the stages that selected IFA pairs (stage >= 1, an old task in the buffer), or None
    when no such stage is finished or the run's store is not there."""
    buffers = {index: run.path / "stages" / f"buffer_{index - 1:02d}.npz" for index, _ in summaries if index}
    if not buffers:
        return None
    url = run.meta.get("store")
    if not url or not FeatureStore.exists(url):
        log.warning("%s: store %s not found, no similarity table", run.path, url)
        return None
    store = FeatureStore.open(url)
    if store.fingerprint != run.meta.get("store_fingerprint"):
        log.warning("%s: store %s was rewritten since the run, no similarity table", run.path, url)
        return None
    settings = run.config["ifa"]
    rows: list[dict[str, Any]] = []
    for index, summary in summaries:
        if index not in buffers:
            continue
        if not buffers[index].is_file():
            log.warning("%s: missing, stage %d left out of the similarity table", buffers[index], index + 1)
            continue
        buffer = ReplayBuffer.load(buffers[index], store)
        if not buffer.task_ids:
            continue
        new = [store.task_id(name) for name in summary["new_tasks"]]
        ids, sims = buffer_similarities(store, buffer, new, settings["modalities"])
        selected = select_ifa_pairs(sims, ids, new, settings["pair_proportion"])
        if [[store.tasks[o].name, store.tasks[n].name] for o, n in selected] != summary["ifa_pairs"]:
            log.warning("%s stage %d: recomputed IFA pairs differ from the stage's", run.path, index + 1)
        rows += similarity_rows({"stage": index, "store": store.url}, store, ids, sims)
    return rows
