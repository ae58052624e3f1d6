"""``mlr_ifa``: MLR plus Incremental Feature Adjustment, the IFA hinge on the selected (old, new) task pairs
(``train.lifelong.ifa``: the settings, the term and its references; ``train.lifelong.ifa_pairs``: the pair
selection; ``train.lifelong.ifa_tables``: the report's pair and similarity tables)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from train.lifelong.algorithms.base import Batch, Stage, StagePlan
from train.lifelong.algorithms.mlr import LatentReplay
from train.lifelong.algorithms.registry import register
from train.lifelong.ifa import IFAConfig, IFATerm

if TYPE_CHECKING:
    import torch

    from train.lifelong.rundir import LifelongRunDir


@register
class LatentReplayIFA(LatentReplay):
    name = "mlr_ifa"
    table_position = 40
    loss_terms = {"ifa": "IFA hinge"}
    config_type = IFAConfig
    config_key = "ifa"
    config_in_every_run = True
    config_aliases = {
        "--alpha": "alpha",
        "--lam": "lam",
        "--distance": "distance",
        "--reference": "reference",
        "--pair-proportion": "pair_proportion",
        "--modalities": "modalities",
    }

    def start_stage(self, stage: Stage) -> StagePlan:
        plan = super().start_stage(stage)
        self.term = IFATerm.for_stage(stage)
        stage.summary.ifa_pairs = [
            [stage.task_names[old], stage.task_names[new]] for new, old in self.term.pairs
        ]
        return plan

    def start_epoch(self, stage: Stage) -> None:
        self.term.start_epoch()

    def extra_loss(self, batch: Batch) -> dict[str, tuple[torch.Tensor, float]]:
        loss = self.term.loss(batch.g, batch.tasks)
        return {} if loss is None else {"ifa": (loss, self.term.weight)}

    def run_tables(
        self, run: LifelongRunDir, summaries: list[tuple[int, dict[str, Any]]]
    ) -> dict[str, list[dict[str, Any]]]:
        from train.lifelong.ifa_tables import ifa_tables

        return ifa_tables(run, summaries)
