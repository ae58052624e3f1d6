"""Summaries and consistency checks of a feature store (``pipeline store info|verify``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from featurestore.persist import file_sha256
from featurestore.store import SPLITS, FeatureStore


def summary(store: FeatureStore) -> dict[str, Any]:
    """Episodes, steps, tasks and sizes of a store, JSON-able."""
    eps = store.episodes()
    stored = store.stored_bytes()
    steps = int(eps.length.sum()) if len(eps) else 0
    tasks = []
    for i, task in enumerate(store.tasks):
        mask = eps.task_id == i
        tasks.append(
            {
                "id": i,
                "name": task.name,
                "suite": task.suite,
                "split": task.split,
                "instruction": task.instruction,
                "episodes": int(mask.sum()),
                "steps": int(eps.length[mask].sum()),
            }
        )
    return {
        "url": store.url,
        "kind": store.attrs.get("kind"),
        "fingerprint": store.fingerprint,
        "episodes": len(eps),
        "episodes_planned": len(store.committed),
        "complete": store.complete,
        "steps": steps,
        "arrays": {
            name: {"shape_tail": list(spec.shape_tail), "dtype": spec.dtype, "stored_bytes": stored[name]}
            for name, spec in store.specs.items()
        },
        "bytes_per_step": store.row_bytes(),
        "stored_bytes_per_step": sum(stored.values()) / max(1, store.n_steps),
        "total_stored_bytes": sum(stored.values()),
        "tasks": tasks,
    }


def verify(
    store: FeatureStore, check_data: bool = True, check_sources: bool = False, block: int = 4096
) -> list[str]:
    """Problems found (empty list: consistent): index vs arrays vs attributes, optionally data and sources."""
    problems: list[str] = []
    eps = store.episodes(committed_only=False)
    attrs = store.attrs
    if len(eps):
        expected_starts = np.concatenate([[0], np.cumsum(eps.length)[:-1]])
        if not np.array_equal(eps.start, expected_starts):
            problems.append("episode index: starts are not contiguous from 0 in planning order")
        if (eps.length <= 0).any():
            problems.append(
                f"episode index: non-positive lengths at episodes {np.flatnonzero(eps.length <= 0)[:5]}"
            )
        bad_tasks = (eps.task_id < 0) | (eps.task_id >= len(store.tasks))
        if bad_tasks.any():
            problems.append(
                f"episode index: unknown task ids at episodes {np.flatnonzero(bad_tasks)[:5].tolist()}"
            )
        keys = list(zip(eps.source_file.tolist(), eps.demo_key.tolist(), strict=True))
        if len(set(keys)) != len(keys):
            problems.append("episode index: duplicate (source file, demo key) rows")
        if missing := set(eps.source_file.tolist()) - set(store.sources):
            problems.append(f"attributes: source file(s) without a hash: {sorted(missing)[:3]}")
    uncommitted = np.flatnonzero(~store.committed)
    if len(uncommitted):
        problems.append(
            f"{len(uncommitted)} planned episode(s) not committed (interrupted encode? re-run it): "
            f"ids {uncommitted[:5].tolist()}"
        )
    for name, spec in store.specs.items():
        arr = store.array(name)
        if tuple(arr.shape[1:]) != spec.shape_tail or np.dtype(arr.dtype) != np.dtype(spec.dtype):
            problems.append(
                f"array {name!r}: shape {arr.shape} dtype {arr.dtype} differ from attributes {spec}"
            )
        if arr.shape[0] != store.n_steps:
            problems.append(f"array {name!r}: {arr.shape[0]} rows, the index covers {store.n_steps}")
    language = store.task_language
    if language.shape != (len(store.tasks), int(attrs["language_dim"])):
        problems.append(
            f"task table: language embeddings {language.shape}, expected ({len(store.tasks)}, "
            f"{attrs['language_dim']})"
        )
    for task in store.tasks:
        if task.split not in SPLITS:
            problems.append(f"task table: task {task.name!r} has split {task.split!r}")
    if "token_layout" in attrs and "latents" in store.specs:
        m, e = store.specs["latents"].shape_tail
        if len(attrs["token_layout"]) != m or attrs.get("M") != m or attrs.get("E") != e:
            problems.append(
                f"attributes: M/E/token_layout {attrs.get('M')}/{attrs.get('E')}/{attrs['token_layout']} "
                f"disagree with latents {store.specs['latents'].shape_tail}"
            )
    if check_data:
        steps = store.steps_of()
        for name in store.specs:
            for lo in range(0, len(steps), block):
                if not np.isfinite(store.read(name, steps[lo : lo + block])).all():
                    problems.append(
                        f"array {name!r}: non-finite values in committed steps {lo}..{lo + block}"
                    )
                    break
    if check_sources:
        for path, digest in store.sources.items():
            if not Path(path).is_file():
                problems.append(f"source file {path} is missing")
            elif file_sha256(path) != digest:
                problems.append(f"source file {path} changed since encoding (sha256 differs)")
    return problems
