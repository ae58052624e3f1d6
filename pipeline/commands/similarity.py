"""Task x task similarity matrices per modality from a latent store, and the IFA pair selection.

Sim_e(T_i, T_j) = mean cosine over all pairs of steps of token e (exact, blockwise). With --new-tasks, also
the IFA pairs: off-diagonal pairs ranked by similarity (ties by ids), in the top --proportion of EVERY modality,
with one new and one old task (old: --old-tasks, default every task stored before the first new one).
--parquet DIR writes DIR/similarity.parquet (and with --new-tasks DIR/ifa_pairs.parquet), docs/tables.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

    from featurestore.store import FeatureStore


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", required=True, help="latent store path or URL")
    parser.add_argument("--modalities", default="agentview,language", help="comma list of token names")
    parser.add_argument("--tasks", default="", help="comma list of task names or ids (default: all)")
    parser.add_argument(
        "--new-tasks", default="", help="comma list of new task names or ids: select IFA pairs"
    )
    parser.add_argument(
        "--old-tasks", default="", help="comma list of old tasks (default: ids before the new)"
    )
    parser.add_argument("--proportion", type=float, default=0.5, help="top proportion of pairs per modality")
    parser.add_argument("--replay", help="replay buffer file: old tasks use its steps (as the paper)")
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--png", help="write heatmaps to this PNG")
    parser.add_argument("--parquet", metavar="DIR", help="write the similarity (and pair) tables into DIR")


def main(args: argparse.Namespace) -> int:
    import json

    from featurestore.errors import InputError, require
    from featurestore.similarity import similarity_matrix
    from featurestore.store import FeatureStore
    from train.lifelong.ifa_pairs import select_ifa_pairs

    # Before the store is read (select_ifa_pairs checks it too, for its other callers).
    require(0.0 < args.proportion <= 1.0, "--proportion", "in (0, 1]", args.proportion)
    store = FeatureStore.open(args.store)
    modalities = [m for m in args.modalities.split(",") if m]
    new = _task_ids(store, args.new_tasks)
    if args.tasks:
        ids = _task_ids(store, args.tasks)
    elif new:
        old = _task_ids(store, args.old_tasks) if args.old_tasks else list(range(min(new)))
        ids = old + [t for t in new if t not in old]
    else:
        ids = list(range(len(store.tasks)))
    if not ids:
        raise InputError(f"--store {args.store}: no tasks")
    steps = {t: store.steps_of(task_ids=[t]) for t in ids}
    if args.replay:
        from featurestore.replay import ReplayBuffer

        replay = ReplayBuffer.load(args.replay, store)
        steps.update({t: s for t, s in replay.steps_by_task().items() if t in steps and t not in new})
    sims = {m: similarity_matrix(store, m, ids, steps) for m in modalities}
    pairs = select_ifa_pairs(sims, ids, new, args.proportion) if new else []
    names = [store.tasks[t].name for t in ids]
    if args.json:
        print(
            json.dumps(
                {
                    "tasks": ids,
                    "names": names,
                    "similarity": {m: s.tolist() for m, s in sims.items()},
                    "new_tasks": new,
                    "proportion": args.proportion,
                    "pairs": pairs,
                },
                indent=2,
            )
        )
    else:
        _print(ids, names, sims, new, pairs)
    if args.png:
        _plot(args.png, ids, sims)
    if args.parquet:
        _write_tables(Path(args.parquet), store, ids, sims, new, pairs)
    return 0


def _write_tables(
    out: Path,
    store: FeatureStore,
    ids: list[int],
    sims: dict[str, np.ndarray],
    new: list[int],
    pairs: list[tuple[int, int]],
) -> None:
    """The similarity table (stage and run columns null) and, with new tasks, the pair table."""
    from eval.tables import RunKey, write_table
    from featurestore.similarity import similarity_rows

    key = RunKey(None)
    write_table(
        out / "similarity.parquet",
        "similarity",
        similarity_rows(key.row(stage=None, store=store.url), store, ids, sims),
    )
    if new:
        rows = [
            key.row(stage=None, old_task=store.tasks[o].name, new_task=store.tasks[n].name) for o, n in pairs
        ]
        write_table(out / "ifa_pairs.parquet", "ifa_pairs", rows)


def _task_ids(store, text: str) -> list[int]:
    out = []
    for item in (s.strip() for s in text.split(",") if s.strip()):
        if item.isdigit():
            if int(item) >= len(store.tasks):
                from featurestore.errors import InputError

                raise InputError(f"task id {item} out of range (store has {len(store.tasks)} tasks)")
            out.append(int(item))
        else:
            out.append(store.task_id(item))
    return out


def _print(ids, names, sims, new, pairs) -> None:
    from rich.console import Console
    from rich.table import Table

    # Wide enough for every column (a redirected console defaults to 80 and would elide the values).
    console = Console(width=max(Console().width, 8 * len(ids) + 12))
    for i, name in zip(ids, names, strict=True):
        console.print(f"{i:3d}  {name}")
    for modality, sim in sims.items():
        table = Table("", *map(str, ids), title=f"Sim_{modality}")
        for i, row in zip(ids, sim, strict=True):
            table.add_row(str(i), *(f"{v:.3f}" for v in row))
        console.print(table)
    if new:
        console.print(f"IFA pairs (old, new) for new tasks {new}: {pairs or 'none'}")


def _plot(path: str, ids, sims) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from featurestore.persist import save_figure_png

    fig, axes = plt.subplots(1, len(sims), figsize=(4.5 * len(sims), 4), squeeze=False)
    for ax, (modality, sim) in zip(axes[0], sims.items(), strict=True):
        im = ax.imshow(sim, cmap="viridis")
        ax.set_title(f"Sim_{modality}")
        ax.set_xticks(range(len(ids)), ids)
        ax.set_yticks(range(len(ids)), ids)
        fig.colorbar(im, ax=ax, fraction=0.046)
    save_figure_png(fig, path, dpi=120)
