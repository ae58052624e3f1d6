"""Which epoch of a stage is kept: LIBERO's rule validates the policy in closed loop after chosen epochs and
keeps the trainable weights of the best one (``SelectionConfig``). The rollouts are the caller's
(``StageValidator``, from the evaluation layer); this module only decides when to call it and what to keep."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Protocol

import torch

if TYPE_CHECKING:
    from train.lifelong.settings import SelectionConfig
    from train.lifelong.summary import StageSummary
    from train.policy import Policy

log = logging.getLogger(__name__)


class StageValidator(Protocol):
    """Rolls the current policy (in eval mode) out on a stage's new tasks, ``policies``: each task's, what the
    algorithm's ``task_policy`` makes of the stage's policy for it, and returns the success rate in [0, 1]."""

    def __call__(self, policies: Mapping[str, Policy], stage: int) -> float: ...


class EpochSelection:
    """Validates after the epochs ``config.epochs(total)`` names and keeps the best one's trainable weights.

    Validation runs under a forked torch generator, so the training stream (dropout, held fingers) is the one
    a ``last`` run draws: the last epoch of a ``best`` run is the ``last`` run's checkpoint.
    """

    def __init__(
        self,
        config: SelectionConfig,
        total_epochs: int,
        validator: StageValidator | None,
        summary: StageSummary,
        task_policy: Callable[[Policy, str], Policy],
    ) -> None:
        self.epochs = set(config.epochs(total_epochs))
        self.validator = validator
        self.summary = summary
        self.task_policy = task_policy  # the algorithm's: the policy that acts on a task
        self._best: dict[str, torch.Tensor] | None = None
        self._best_success = -1.0

    def after_epoch(self, epoch: int, policy: Policy, tasks: list[str]) -> None:
        """Validate after 1-based ``epoch`` if it is one of the chosen epochs; keep the weights if best."""
        if epoch not in self.epochs:
            return
        assert self.validator is not None
        started = time.perf_counter()
        modes = {name: module.training for name, module in policy.named_modules()}
        policy.eval()
        with torch.random.fork_rng():
            policies = {task: self.task_policy(policy, task) for task in tasks}
            success = float(self.validator(policies, self.summary.stage))
        for name, module in policy.named_modules():
            module.train(modes[name])
        self.summary.validation_seconds += time.perf_counter() - started
        self.summary.validation_epochs.append(epoch)
        self.summary.validation_success.append(success)
        log.info("stage %d epoch %d: validation success %.0f%%", self.summary.stage + 1, epoch, 100 * success)
        if success > self._best_success:
            self._best_success = success
            self._best = {n: p.detach().clone() for n, p in policy.named_parameters() if p.requires_grad}
            self.summary.kept_epoch = epoch

    def finish(self, policy: Policy, total_epochs: int) -> None:
        """Load the kept epoch's weights into ``policy`` (nothing to do when the last epoch is kept)."""
        if self._best is None or self.summary.kept_epoch == total_epochs:
            self.summary.kept_epoch = total_epochs
            return
        with torch.no_grad():
            for name, param in policy.named_parameters():
                if name in self._best:
                    param.copy_(self._best[name])
        log.info(
            "stage %d: kept epoch %d of %d (validation success %.0f%%)",
            self.summary.stage + 1,
            self.summary.kept_epoch,
            total_epochs,
            100 * self._best_success,
        )
