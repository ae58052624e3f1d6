"""UMAP of the global latents g per task: windows of store latents through one stage's decoder (``back(H).g``),
embedded in 2-D with umap-learn and drawn one colour per task (base tasks as dots, lifelong tasks as crosses).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eval.labels import distinct_colours, short_task_names
from featurestore.errors import InputError
from featurestore.persist import atomic_path, save_figure_png

log = logging.getLogger(__name__)


def stage_back(run: Any, stage: int) -> tuple[Any, int]:
    """The decoder + head of ``stage`` of a ``LifelongRunDir`` (no frozen encoders loaded) and its window L."""
    from train.checkpoint import read_checkpoint
    from train.config import policy_config_from_dict
    from train.policy import Back

    if run.trains_front:
        raise InputError(
            f"{run.path}: --algo {run.algo} trains the front, so the store's latents are not its stages' "
            "tokens; the UMAP of store latents is for frozen-front runs (--umap-run)"
        )
    config = policy_config_from_dict(read_checkpoint(run.meta["pretrain_checkpoint"])["config"])
    back = Back(config)
    back.load_state_dict(run.stage_state(stage)["back"])
    return back.eval(), config.window


def global_latents(
    store: Any, back: Any, window: int, per_task: int, seed: int, batch: int = 256
) -> tuple[np.ndarray, np.ndarray]:
    """g [N, E] for up to ``per_task`` random steps of every task in ``store``, and each row's task id."""
    rng = np.random.default_rng(seed)
    gs, labels = [], []
    for task_id in range(len(store.tasks)):
        steps = store.steps_of(task_ids=[task_id])
        if not len(steps):
            continue
        chosen = np.sort(rng.choice(steps, size=min(per_task, len(steps)), replace=False))
        for start in range(0, len(chosen), batch):
            H = torch.from_numpy(
                store.read_windows("latents", chosen[start : start + batch], window).astype(np.float32)
            )
            with torch.inference_mode():
                gs.append(back(H).g.numpy())
        labels.append(np.full(len(chosen), task_id))
    if not gs:
        raise InputError(f"{store.url}: no committed episodes to embed")
    return np.concatenate(gs), np.concatenate(labels)


def embed_2d(g: np.ndarray, seed: int, neighbours: int = 15) -> np.ndarray:
    """UMAP to 2-D (cosine metric, ``random_state=seed`` for reproducibility)."""
    import umap

    reducer = umap.UMAP(
        n_components=2, n_neighbors=min(neighbours, len(g) - 1), metric="cosine", random_state=seed
    )
    return reducer.fit_transform(g)


def plot_umap(
    xy: np.ndarray, labels: np.ndarray, names: list[str], splits: list[str], title: str, path: Path
) -> Path:
    """Scatter of the 2-D embedding, one colour per task; written atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 6.5), layout="constrained")
    present = np.unique(labels)
    colours = distinct_colours(len(present))
    short = short_task_names(names)
    for k, task_id in enumerate(present):
        sel = labels == task_id
        lifelong = splits[task_id] == "lifelong"
        label = f"{short[task_id]} ({'lifelong' if lifelong else 'base'})"
        ax.scatter(
            xy[sel, 0], xy[sel, 1], s=10, marker="x" if lifelong else ".", color=colours[k], label=label
        )
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.0, 0.5), markerscale=2)
    return save_figure_png(fig, path)


def umap_of_run(
    run_dir: str | Path,
    stage: int | None,
    out: Path,
    store_url: str | None = None,
    per_task: int = 200,
    seed: int = 0,
) -> dict[str, Any]:
    """UMAP PNG (+ the points as .npz) of g per task for ``stage`` (0-based; default the last finished)."""
    from featurestore.store import FeatureStore
    from train.lifelong.rundir import LifelongRunDir

    run = LifelongRunDir(run_dir)
    finished = [s.index for s in run.stages]
    if not finished:
        raise InputError(f"{run.path}: no finished stage for the UMAP plot")
    stage = finished[-1] if stage is None else stage
    if stage not in finished:
        raise InputError(f"--umap-stage {stage + 1}: {run.path} has finished stages 1..{len(finished)}")
    url = store_url or run.meta.get("store")
    if not url:
        raise InputError(f"{run.path}: run.json names no store; pass --umap-store")
    store = FeatureStore.open(url, mode="r")
    back, window = stage_back(run, stage)
    if store.fingerprint != run.meta.get("store_fingerprint", store.fingerprint):
        raise InputError(f"{url}: not the store run {run.path} was trained on (fingerprint differs)")
    g, labels = global_latents(store, back, window, per_task, seed)
    log.info("UMAP of %d global latents (%d tasks) from stage %d", len(g), len(np.unique(labels)), stage + 1)
    xy = embed_2d(g, seed)
    names = [t.name for t in store.tasks]
    splits = [t.split for t in store.tasks]
    stem = f"umap_{run.algo}_{run.suite}_seed{run.seed}_stage{stage + 1}"
    png = plot_umap(
        xy,
        labels,
        names,
        splits,
        f"g per task, {run.algo} {run.suite} seed {run.seed}, stage {stage + 1}",
        out / f"{stem}.png",
    )
    with atomic_path(out / f"{stem}.npz") as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, xy=xy, task_id=labels, task_names=np.array(names))
    return {
        "png": str(png),
        "points": str(out / f"{stem}.npz"),
        "stage": stage,
        "n": len(g),
        "store": str(url),
    }
