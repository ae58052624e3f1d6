"""The interface every lifelong algorithm implements: hooks the trainer calls, and the types they see.

The trainer (``train.lifelong.trainer``) owns optimisation, checkpoints and the replay buffer's bookkeeping; an
algorithm owns its logic through hooks, in the style of LIBERO's ``start_task`` / ``observe`` / ``end_task``:

- ``start_stage(stage) -> StagePlan``: the steps to train on and where their windows come from; it may also
  reset weights or choose what its loss needs (IFA's task pairs);
- ``start_epoch(stage)``: before each epoch;
- ``extra_loss(batch) -> {name: (term, weight)}``: each named term added to the BC loss as ``weight * term``
  (its names and labels are the class's ``loss_terms``);
- ``observe(batch)``: after the batch's backward pass, before the optimizer step (gradients are there);
- ``end_stage(stage)``: after the stage's training (e.g. the replay buffer takes the stage's tasks);
- ``state_dict()`` / ``load_state_dict(tensors)``: what the algorithm keeps between stages, saved in each
  stage checkpoint, so a resumed run continues as an uninterrupted one would;
- ``task_policy(policy, task)``: at evaluation (and ``--keep best``'s validation), the policy that acts on a
  task (default: the stage's policy);
- ``run_tables(run, summaries)``: the tables of its own a finished run gets from `pipeline report` (IFA's pairs
  and the similarity matrices they were chosen from).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np

if TYPE_CHECKING:
    import torch

    from featurestore.replay import ReplayBuffer
    from featurestore.store import FeatureStore
    from train.lifelong.rundir import LifelongRunDir
    from train.lifelong.settings import LifelongSettings
    from train.lifelong.summary import StageSummary
    from train.policy import Policy
    from train.policy.gmm import GMMParams

# Where a stage's windows come from: ``latent`` the latent store; ``raw`` raw frames from the demonstration files
# through the frozen front; ``front`` the front's inputs from an input store (cached backbone features or
# frames, proprio, language) through the trainable front.
Source = Literal["latent", "raw", "front"]


@dataclass(frozen=True)
class StagePlan:
    """What a stage trains on: step indices into the latent store, each group read from a source."""

    current_steps: np.ndarray
    replay_steps: np.ndarray
    replay_source: Source
    current_source: Source = "latent"


@dataclass
class Stage:
    """What the hooks see of a stage."""

    index: int
    new_tasks: list[int]  # store task ids learned in this stage
    seen_tasks: list[int]  # store task ids of every earlier lifelong stage
    store: FeatureStore
    policy: Policy
    config: LifelongSettings  # the run's LifelongConfig: these, and each algorithm's settings by its key
    buffer: ReplayBuffer
    task_names: list[str]  # store task id -> name
    pretrained_back: dict[str, torch.Tensor]
    summary: StageSummary  # a hook may record what it chose (IFA: ``ifa_pairs``)

    def steps_of(self, tasks: list[int]) -> np.ndarray:
        return self.store.steps_of(task_ids=tasks) if tasks else np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class TargetHeads:
    """The GMM head's output at a batch's BC targets (what the BC loss scored), one row per target."""

    gmm: GMMParams  # [n, ...] mixture parameters
    window: torch.Tensor  # [n] the batch window of each row
    step: (
        torch.Tensor
    )  # [n] its step within the window (L - 1: the last one, where a replayed window is scored)


@dataclass(frozen=True)
class Batch:
    """What ``extra_loss`` and ``observe`` see of a batch: the back's inputs and what the BC loss computed from
    them, with grad, so a term on the back's output needs no second pass."""

    windows: torch.Tensor  # [B, L, M, E] the back's input tokens (store latents, or the trainable front's)
    step_latents: torch.Tensor  # [B, L, E] decoder outputs at every step's language token
    heads: TargetHeads
    is_replay: torch.Tensor  # [B] bool: the window was replayed from the buffer
    tasks: torch.Tensor  # [B] store task ids
    policy: Policy

    @property
    def g(self) -> torch.Tensor:
        """The global latents [B, E]: the decoder outputs at the last step's language token."""
        return self.step_latents[:, -1]


class LifelongAlgorithm:
    """Base class: fine-tuning on each stage's new tasks; subclasses override the hooks they need."""

    name: ClassVar[str]
    # True: every part that pretraining trains stays trainable (the front head, and LoRA adapters where the
    # preset has them); all windows come from the input store through the current front. False: the front is
    # frozen and only the decoder and GMM head train, on store latents.
    trains_front: ClassVar[bool] = False
    # Where replayed windows come from; None: no replay buffer.
    replay_source: ClassVar[Source | None] = None
    # True: the buffer keeps raw data (frames + proprio of every window step), and its size is counted so.
    raw_buffer: ClassVar[bool] = False
    # The terms ``extra_loss`` returns, by name, with the label logs and reports give each (e.g. ``{"ifa":
    # "IFA hinge"}``); the stage summary records each term's epoch means under its name. Empty: no extra loss.
    loss_terms: ClassVar[dict[str, str]] = {}
    # The algorithm's row in the reports' tables and legends, ascending (ties, and the default, alphabetically
    # after every placed one).
    table_position: ClassVar[int] = 1_000
    # The algorithm's settings: a frozen dataclass, the subtree ``lifelong.<config_key>`` of the lifelong config
    # (``train.lifelong.config`` adds one per key the registered algorithms declare), read in the hooks as
    # ``stage.config.<config_key>``. None: no settings of its own.
    config_type: ClassVar[type | None] = None
    # The subtree's key (None: the algorithm's ``name``); algorithms that share settings declare the same key and
    # type (IFA's ``ifa``, ``train.lifelong.ifa.IFAConfig``).
    config_key: ClassVar[str | None] = None
    # Short flags of ``pipeline lifelong`` for keys of the subtree: flag -> key within it (``{"--ewc-lambda":
    # "strength"}``).
    config_aliases: ClassVar[dict[str, str]] = {}
    # False: the subtree is recorded (run.json, stage checkpoints, ``pipeline run``'s progress.json, compared on
    # resume) in the runs of the algorithms that declare it only, so a new algorithm or a new key in its settings
    # leaves every other algorithm's run directories as they were. True: in every run (``ifa``, which every run
    # directory recorded before the settings were per algorithm).
    config_in_every_run: ClassVar[bool] = False

    def start_stage(self, stage: Stage) -> StagePlan:
        source: Source = "front" if self.trains_front else "latent"
        return StagePlan(stage.steps_of(stage.new_tasks), np.zeros(0, dtype=np.int64), source, source)

    def start_epoch(self, stage: Stage) -> None:
        """Before each epoch of the stage."""

    def extra_loss(self, batch: Batch) -> dict[str, tuple[torch.Tensor, float]]:
        """Named terms added to the batch's BC loss, each as ``weight * term`` (empty: none this batch); the
        names are keys of ``loss_terms``."""
        return {}

    def observe(self, batch: Batch) -> None:
        """After the batch's backward pass, before the optimizer step."""

    def end_stage(self, stage: Stage) -> None:
        """After the stage's training, before its checkpoint is written."""

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Tensors the algorithm carries from stage to stage (saved in every stage checkpoint)."""
        return {}

    def load_state_dict(self, tensors: dict[str, torch.Tensor]) -> None:
        """Restore ``state_dict()`` from a finished stage's checkpoint (a resumed run)."""

    def task_policy(self, policy: Policy, task: str) -> Policy:
        """The policy evaluated on ``task`` (a LIBERO task name) after a stage, or validated on it during one:
        ``policy`` is the stage's, and the algorithm holds that stage's state (``load_state_dict`` at
        evaluation; its live state in validation). Default: the stage's policy as it is. A
        method that keeps a part per task (an adapter) returns a policy with the task's part, another object
        than ``policy``, which every task of the stage shares; `pipeline eval` then runs its episodes one
        policy forward per env instead of one per lockstep batch."""
        return policy

    def run_tables(
        self, run: LifelongRunDir, summaries: list[tuple[int, dict[str, Any]]]
    ) -> dict[str, list[dict[str, Any]]]:
        """The algorithm's own tables of finished run ``run`` (``summaries``: stage index, its
        ``stages/stage_KK.json``), by name of a run table of ``eval.tables``, each row without the run's
        identity columns, which `pipeline report` adds as it writes them (default: none)."""
        return {}


class Replay(LifelongAlgorithm):
    """Replays the buffer's steps beside the new tasks', and adds each finished stage's tasks to it."""

    def start_stage(self, stage: Stage) -> StagePlan:
        plan = super().start_stage(stage)
        assert self.replay_source is not None
        return StagePlan(plan.current_steps, stage.buffer.steps(), self.replay_source, plan.current_source)

    def end_stage(self, stage: Stage) -> None:
        for task in stage.new_tasks:
            stage.buffer.add_task(stage.store, task)
