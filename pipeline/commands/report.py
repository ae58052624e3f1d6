"""Write a report over evaluated lifelong runs: heatmaps, the Table-1 layout (FWT/NBT/AUC mean ± std over
seeds per algorithm and suite) and a UMAP of the global latents per task.

Each RUN must have been evaluated (`pipeline eval --run RUN`). Writes OUT/report.md, OUT/report.json and PNGs.
The UMAP uses the store recorded in the run (or --umap-store) and one stage's decoder (default: the last
finished stage of the first run whose front is frozen: a run that trains the front has no latent store for its
stages; --no-umap to skip).
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs", nargs="+", metavar="RUN", help="evaluated lifelong run directories")
    parser.add_argument("--out", default="report", help="output directory (default ./report)")
    parser.add_argument("--no-umap", action="store_true", help="skip the UMAP plot")
    parser.add_argument(
        "--umap-run",
        help="run whose decoder embeds the latents (default: the first RUN whose front is frozen)",
    )
    parser.add_argument(
        "--umap-stage", type=int, help="stage (1-based) whose decoder is used (default: last)"
    )
    parser.add_argument("--umap-store", help="latent store (default: the store recorded in the run)")
    parser.add_argument(
        "--umap-per-task", type=int, default=200, help="windows sampled per task (default 200)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the UMAP sampling and embedding")
    parser.add_argument(
        "--video",
        action="append",
        metavar="STAGE:TASK:EPISODE",
        help="re-run a recorded episode of the first RUN and save it as a GIF (stage 1-based; TASK a name or "
        "T<j> for lifelong task j); repeatable",
    )


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from eval.report import write_report
    from featurestore.errors import InputError, require

    if args.umap_stage is not None and args.umap_stage < 1:
        raise InputError(f"--umap-stage is 1-based, got {args.umap_stage}")
    require(args.umap_per_task >= 1, "--umap-per-task", ">= 1", args.umap_per_task)
    require(args.seed >= 0, "--seed", ">= 0", args.seed)
    umap = None
    umap_run = None if args.no_umap else args.umap_run or _first_frozen_front_run(args.runs)
    if umap_run is not None:
        umap = {
            "run": umap_run,
            "stage": None if args.umap_stage is None else args.umap_stage - 1,
            "store": args.umap_store,
            "per_task": args.umap_per_task,
            "seed": args.seed,
        }
    videos = [_parse_video(v) for v in args.video or []]
    doc = write_report([Path(r) for r in args.runs], Path(args.out), umap, videos)
    print(doc["table_markdown"])
    print(f"\nreport written to {Path(args.out) / 'report.md'}")
    return 0


def _first_frozen_front_run(runs: list[str]) -> str | None:
    """The first run whose stages kept the front frozen (their windows are the store's latents); None (no
    UMAP, said in the log) when every run trains its front."""
    import logging

    from featurestore.errors import InputError
    from train.lifelong.rundir import LifelongRunDir

    for run in runs:
        try:
            if not LifelongRunDir(run).trains_front:
                return run
        except InputError:  # not a run directory: the UMAP says so by name
            return run
    logging.getLogger(__name__).info("every run trains its front: no UMAP of store latents (--umap-run)")
    return None


def _parse_video(text: str) -> tuple[int, str, int]:
    from featurestore.errors import InputError

    parts = text.split(":")
    if len(parts) != 3 or not parts[0].isdigit() or not parts[2].isdigit() or int(parts[0]) < 1:
        raise InputError(f"--video {text!r}: expected STAGE:TASK:EPISODE, e.g. 2:T1:0")
    return int(parts[0]) - 1, parts[1], int(parts[2])
