"""Where a `pipeline run` keeps everything below its OUT: one object owns the run's paths.

The planned stages' inputs and outputs (demos, pretraining runs, stores, lifelong runs, the report) and the
run's own records (its settings, its finished stages, each stage's config tree and log) are all named here, so
the plan (``pipeline.run``), its record (``pipeline.run_progress``) and `pipeline migrate` agree on them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.stage_runner import log_name

#: The run's record of its finished stages, in OUT.
PROGRESS_FILE = "progress.json"


@dataclass(frozen=True)
class RunLayout:
    """The paths below one run's output directory ``out``. A front's paths take the pretraining seed it was
    made with, or None for the one front every seed shares (``pretrain``, ``latents.zarr``)."""

    out: Path

    @property
    def settings(self) -> Path:
        """The run's ``RunConfig``, as `pipeline run --config` reads it back."""
        return self.out / "run_config.json"

    @property
    def progress(self) -> Path:
        return self.out / PROGRESS_FILE

    def stage_config(self, stage: str) -> Path:
        """The config tree the stage's command runs (``lifelong:mlr:seed0`` -> configs/lifelong_mlr_seed0.yaml)."""
        return (self.out / "configs" / log_name(stage)).with_suffix(".yaml")

    @property
    def logs(self) -> Path:
        """Each stage's log (``pipeline.stage_runner`` writes them there)."""
        return self.out / "logs"

    def log(self, stage: str) -> Path:
        return self.logs / log_name(stage)

    @property
    def demos(self) -> Path:
        """Generated demonstrations (a run with ``--data`` reads those instead)."""
        return self.out / "demos"

    def pretrain(self, seed: int | None) -> Path:
        return self.out / f"pretrain{_seed_suffix(seed)}"

    def checkpoint(self, seed: int | None) -> Path:
        return self.pretrain(seed) / "policy.pt"

    def latents(self, seed: int | None) -> Path:
        return self.out / f"latents{_seed_suffix(seed)}.zarr"

    def base_step_store(self, kind: str) -> Path:
        """The base tasks' step store that every seed's pretraining reads, when each seed has its own front."""
        return self.out / f"base_{kind}.zarr"

    def lifelong_inputs(self, kind: str) -> Path:
        """The lifelong tasks' store of the front's inputs, for the algorithms that train the front."""
        return self.out / f"lifelong_{kind}.zarr"

    def lifelong_run(self, algo: str, seed: int) -> Path:
        return self.out / "lifelong" / f"{algo}_seed{seed}"

    @property
    def report(self) -> Path:
        return self.out / "report"

    @property
    def report_markdown(self) -> Path:
        return self.report / "report.md"


def _seed_suffix(seed: int | None) -> str:
    return "" if seed is None else f"_seed{seed}"
