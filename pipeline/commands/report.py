"""Write a report over evaluated lifelong runs: heatmaps, the Table-1 layout (FWT/NBT/AUC mean ± std over
seeds per algorithm and suite) and a UMAP of the global latents per task.

Each RUN must have been evaluated (`pipeline eval --run RUN`). Writes OUT/report.md, OUT/report.json and PNGs.
The UMAP uses the store recorded in the run (or --umap-store) and one stage's decoder (default: the last
finished stage of the first run whose front is frozen: a run that trains the front has no latent store for its
stages; --no-umap to skip). It also films one failing and one succeeding episode of each method's last stage
(mp4, linked from report.md; --no-video to skip).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pipeline.configs import ReportStage


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.configs import STAGE_COMMANDS

    STAGE_COMMANDS["report"].add_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from pipeline.configs import STAGE_COMMANDS

    run_report(STAGE_COMMANDS["report"].from_args(args))
    return 0


def run_report(stage: ReportStage) -> Path:
    """Write the report of ``stage.runs`` to ``stage.out`` (report.md, JSON, PNGs, tables) and its resolved
    config to OUT/config.yaml; returns report.md's path."""
    from eval.report import write_report
    from pipeline.config_layers import CONFIG_FILE, write_config

    umap = None
    umap_run = None if stage.no_umap else stage.umap_run or _first_frozen_front_run(list(stage.runs))
    if umap_run is not None:
        umap = {
            "run": umap_run,
            "stage": None if stage.umap_stage is None else stage.umap_stage - 1,
            "store": stage.umap_store,
            "per_task": stage.umap_per_task,
            "seed": stage.seed,
        }
    videos = [_parse_video(v) for v in stage.video]
    doc = write_report([Path(r) for r in stage.runs], Path(stage.out), umap, videos, films=not stage.no_video)
    write_config(stage, Path(stage.out) / CONFIG_FILE)
    print(doc["table_markdown"])
    print(f"\nreport written to {Path(stage.out) / 'report.md'}")
    return Path(stage.out) / "report.md"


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
