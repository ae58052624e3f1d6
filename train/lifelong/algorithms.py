"""Lifelong algorithms as classes with hooks, and their registry.

The trainer (``train.lifelong.trainer``) owns optimisation, checkpoints and the replay buffer's bookkeeping; an
algorithm owns its logic through hooks, in the style of LIBERO's ``start_task`` / ``observe`` / ``end_task``:

- ``start_stage(stage) -> StagePlan``: the steps to train on and where their windows come from; it may also
  reset weights or choose what its loss needs (IFA's task pairs);
- ``start_epoch(stage)``: before each epoch;
- ``extra_loss(batch) -> (term, weight) | None``: added to the BC loss as ``weight * term``;
- ``observe(batch)``: after the batch's backward pass, before the optimizer step (gradients are there);
- ``end_stage(stage)``: after the stage's training (e.g. the replay buffer takes the stage's tasks);
- ``state_dict()`` / ``load_state_dict(tensors)``: what the algorithm keeps between stages, saved in each
  stage checkpoint, so a resumed run continues as an uninterrupted one would.

The paper's Table 1 baselines (Sequential and ER are LIBERO's / LOTUS's: the whole policy trains on every new
task, ER on raw replayed data) train every part that pretraining trains, the front head included:

- ``sequential``: fine-tune the whole trainable policy (front head + decoder + GMM head) on the new tasks only.
- ``er``: experience replay of raw data: the same buffer steps as ``mlr`` (same buffer, same seed), but a
  replayed window is rebuilt from the step's raw inputs (cached frozen-backbone features or frames, proprio,
  language) through the *current*, trainable front; its buffer is accounted as the raw frames + proprio of
  every window step.

This project's frozen-front algorithms (only the decoder and GMM head train, on store latents):

- ``mlr``: Multimodal Latent Replay: the buffer is an index set over the latent store.
- ``mlr_ifa``: MLR plus Incremental Feature Adjustment.
- ``multitask``: every lifelong task seen so far, all of its data, trained jointly from the pretrained weights
  (the upper reference).
- ``sequential_frozen``, ``er_frozen``: the ablations of the two baselines with the front frozen as in MLR
  (``er_frozen`` re-reads raw frames from the demonstration files and re-encodes them with the frozen front,
  which gives back the stored latents up to float16 rounding: it optimises what ``mlr`` optimises).

Adding one is a new class with ``@register`` (docs/lifelong.md has an EWC example).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, Literal

import numpy as np

if TYPE_CHECKING:
    import torch

    from featurestore.replay import ReplayBuffer
    from featurestore.store import FeatureStore
    from train.lifelong.config import LifelongConfig
    from train.lifelong.summary import StageSummary
    from train.policy import Policy

log = logging.getLogger(__name__)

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
    config: LifelongConfig
    buffer: ReplayBuffer
    task_names: list[str]  # store task id -> name
    pretrained_back: dict[str, torch.Tensor]
    summary: StageSummary  # a hook may record what it chose (IFA: ``ifa_pairs``)

    def steps_of(self, tasks: list[int]) -> np.ndarray:
        return self.store.steps_of(task_ids=tasks) if tasks else np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class Batch:
    """What ``extra_loss`` and ``observe`` see of a batch: its global latents and each window's task."""

    g: torch.Tensor  # [B, E]
    tasks: torch.Tensor  # [B] store task ids
    policy: Policy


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
    # True: the stages select IFA task pairs (reports recompute the similarity matrices they ranked).
    use_ifa: ClassVar[bool] = False

    def start_stage(self, stage: Stage) -> StagePlan:
        source: Source = "front" if self.trains_front else "latent"
        return StagePlan(stage.steps_of(stage.new_tasks), np.zeros(0, dtype=np.int64), source, source)

    def start_epoch(self, stage: Stage) -> None:
        """Before each epoch of the stage."""

    def extra_loss(self, batch: Batch) -> tuple[torch.Tensor, float] | None:
        """A term added to the batch's BC loss as ``weight * term`` (None: nothing this batch)."""
        return None

    def observe(self, batch: Batch) -> None:
        """After the batch's backward pass, before the optimizer step."""

    def end_stage(self, stage: Stage) -> None:
        """After the stage's training, before its checkpoint is written."""

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Tensors the algorithm carries from stage to stage (saved in every stage checkpoint)."""
        return {}

    def load_state_dict(self, tensors: dict[str, torch.Tensor]) -> None:
        """Restore ``state_dict()`` from a finished stage's checkpoint (a resumed run)."""


ALGORITHMS: dict[str, type[LifelongAlgorithm]] = {}


def register(cls: type[LifelongAlgorithm]) -> type[LifelongAlgorithm]:
    if cls.trains_front and cls.replay_source not in (None, "front"):
        raise TypeError(f"{cls.name}: a trainable-front algorithm reads every window through the front")
    ALGORITHMS[cls.name] = cls
    return cls


class Replay(LifelongAlgorithm):
    """Replays the buffer's steps beside the new tasks', and adds each finished stage's tasks to it."""

    def start_stage(self, stage: Stage) -> StagePlan:
        plan = super().start_stage(stage)
        assert self.replay_source is not None
        return StagePlan(plan.current_steps, stage.buffer.steps(), self.replay_source, plan.current_source)

    def end_stage(self, stage: Stage) -> None:
        for task in stage.new_tasks:
            stage.buffer.add_task(stage.store, task)


@register
class Sequential(LifelongAlgorithm):
    name = "sequential"
    trains_front = True


@register
class ExperienceReplay(Replay):
    name = "er"
    replay_source = "front"
    trains_front = True
    raw_buffer = True


@register
class SequentialFrozen(LifelongAlgorithm):
    name = "sequential_frozen"


@register
class ExperienceReplayFrozen(Replay):
    name = "er_frozen"
    replay_source = "raw"
    raw_buffer = True


@register
class LatentReplay(Replay):
    name = "mlr"
    replay_source = "latent"


@register
class LatentReplayIFA(LatentReplay):
    """MLR plus the IFA hinge on the selected (old, new) task pairs (``train.lifelong.ifa``)."""

    name = "mlr_ifa"
    use_ifa = True

    def start_stage(self, stage: Stage) -> StagePlan:
        from train.lifelong.ifa import IFATerm

        plan = super().start_stage(stage)
        self.term = IFATerm.for_stage(stage)
        stage.summary.ifa_pairs = [
            [stage.task_names[old], stage.task_names[new]] for new, old in self.term.pairs
        ]
        return plan

    def start_epoch(self, stage: Stage) -> None:
        self.term.start_epoch()

    def extra_loss(self, batch: Batch) -> tuple[torch.Tensor, float] | None:
        loss = self.term.loss(batch.g, batch.tasks)
        return None if loss is None else (loss, self.term.weight)


@register
class Multitask(LifelongAlgorithm):
    name = "multitask"

    def start_stage(self, stage: Stage) -> StagePlan:
        stage.policy.back.load_state_dict(stage.pretrained_back)
        steps = np.concatenate([stage.steps_of(stage.seen_tasks), stage.steps_of(stage.new_tasks)])
        return StagePlan(steps, np.zeros(0, dtype=np.int64), "latent", "latent")


def get_algorithm(name: str) -> LifelongAlgorithm:
    from featurestore.errors import InputError

    if name not in ALGORITHMS:
        raise InputError(f"--algo: unknown algorithm {name!r}; choose one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[name]()


def algorithm_names() -> list[str]:
    """The registered algorithms, for help texts and choices."""
    return list(ALGORITHMS)
