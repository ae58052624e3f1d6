"""What every lifelong algorithm's run shares of its config (``LifelongSettings``, with its checkpoint rule
``SelectionConfig``); ``train.lifelong.config`` adds each algorithm's own settings to it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, get_args

from featurestore.errors import require
from train.config import LOSS_STEPS, LossSteps
from train.protocols import get_protocol

CheckpointRule = Literal["last", "best"]
CHECKPOINT_RULES: tuple[str, ...] = get_args(CheckpointRule)
BatchMix = Literal["pooled", "fixed"]
BATCH_MIXES: tuple[str, ...] = get_args(BatchMix)


@dataclass(frozen=True)
class SelectionConfig:
    """Which checkpoint of a stage is kept: its last epoch, or LIBERO's rule (``best``): the stage's new tasks
    are rolled out every ``validate_every`` epochs from ``validate_from`` x the stage's epochs on (the authors'
    release: epochs 70-95 of 100) and at its last epoch, on ``validate_episodes`` placements per task that
    LIBERO's samplers draw under validation seeds (never a fixed init state, which the final evaluation uses, nor a demonstration's
    placement), and the epoch with the highest success is kept (the earliest of ties)."""

    #: which epoch of each stage is kept: last, or best (LIBERO's rule: the stage's new tasks rolled out on
    #: validation placements every --validate-every epochs from --validate-from of the stage on, the best kept)
    rule: CheckpointRule = "last"
    validate_every: int = 5  # --keep best: epochs between validations (default: 5)
    #: --keep best: first validated epoch as a fraction of the stage's epochs (default: 0.7; the last is always
    #: one)
    validate_from: float = 0.7
    validate_episodes: int = 5  # --keep best: validation episodes per new task (default: 5)
    #: --keep best: steps per validation episode (default: the suite's evaluation horizon)
    validate_max_steps: int | None = None
    seed: int = 0  # --keep best: seed of the validation placements (default: 0)

    def __post_init__(self) -> None:
        """The range checks, naming the `pipeline lifelong` option that sets each field."""
        require(
            self.validate_max_steps is None or self.validate_max_steps >= 1,
            "--validate-max-steps",
            ">= 1",
            self.validate_max_steps,
        )
        require(self.rule in CHECKPOINT_RULES, "--keep", " or ".join(CHECKPOINT_RULES), self.rule)
        require(self.validate_every >= 1, "--validate-every", ">= 1", self.validate_every)
        require(0.0 <= self.validate_from <= 1.0, "--validate-from", "in [0, 1]", self.validate_from)
        require(self.validate_episodes >= 1, "--validate-episodes", ">= 1", self.validate_episodes)
        require(self.seed >= 0, "lifelong.selection.seed", ">= 0", self.seed)

    def epochs(self, total: int) -> list[int]:
        """The 1-based epochs of a ``total``-epoch stage after which the policy is validated (none for ``last``)."""
        if self.rule == "last":
            return []
        first = math.ceil(self.validate_from * total)
        return sorted({e for e in range(max(1, first), total + 1) if e % self.validate_every == 0} | {total})


@dataclass(frozen=True)
class LifelongSettings:
    """Optimisation and replay settings of the lifelong stages (what trains is the algorithm's: the decoder and
    head, or for sequential and er everything pretraining trains)."""

    suite: str = "libero_object"  # protocol: libero_object, libero_goal, libero_50
    algo: str = "mlr_ifa"  # lifelong algorithm, of train.lifelong.algorithms (docs/lifelong.md)
    seed: int = 0  # seed of the run (default: 0)
    epochs: int = 20  # epochs per stage (default: the preset's)
    batch_size: int = 32  # batch size (default: the preset's)
    lr: float = 1e-4  # peak learning rate (default: the preset's)
    weight_decay: float = 0.1  # AdamW weight decay (default: the preset's)
    warmup_steps: int = 50  # linear warm-up steps of each stage's learning rate (default: the preset's)
    grad_clip: float = 100.0  # gradient norm clip (default: the preset's)
    replay_probability: float = 0.5  # probability a finished task's step is kept in the buffer (default: 0.5)
    #: How a stage's batches mix its current-task and replayed windows (``train.lifelong.batches``): ``pooled``
    #: draws them from the union (an epoch is a pass over both); ``fixed`` gives every batch ``replay_share``
    #: replayed windows and makes an epoch a pass over the current ones (0.5: LIBERO's ER, a replay batch as large
    #: as the new-task batch).
    batch_mix: BatchMix = "pooled"
    replay_share: float = 0.5  # --batch-mix fixed: replayed fraction of every batch (default: 0.5)
    #: BC targets of a current-task window: its last step, or every step from its causal prefix (as in
    #: pretraining). A replayed window is always supervised at its stored (last) step only: the buffer holds one
    #: action per stored step.
    loss_steps: LossSteps = "all"
    #: Pretraining's grasp-decision augmentation (``train.gripper_hold``) on the current tasks' windows: for
    #: 0..N steps after each gripper flip the state token sees the fingers held at the flip, and those steps
    #: weigh ``gripper_hold_weight``. 0 = plain BC (the paper's loss). Replayed windows stay as stored.
    gripper_hold_steps: int = 0
    gripper_hold_weight: float = 1.0  # loss weight of the held steps (default: the preset's; cpu 3)
    selection: SelectionConfig = field(default_factory=SelectionConfig)

    def __post_init__(self) -> None:
        """The range checks, naming the `pipeline lifelong` option that sets each field."""
        get_protocol(self.suite)  # InputError naming --suite
        require(self.seed >= 0, "--seed", ">= 0", self.seed)
        require(self.epochs >= 1, "--epochs", ">= 1", self.epochs)
        require(self.batch_size >= 1, "--batch-size", ">= 1", self.batch_size)
        require(self.lr > 0, "--lr", "> 0", self.lr)
        require(0.0 < self.replay_probability <= 1.0, "--replay-p", "in (0, 1]", self.replay_probability)
        require(self.batch_mix in BATCH_MIXES, "--batch-mix", " or ".join(BATCH_MIXES), self.batch_mix)
        require(0.0 < self.replay_share < 1.0, "--replay-share", "in (0, 1)", self.replay_share)
        require(self.loss_steps in LOSS_STEPS, "--loss-steps", " or ".join(LOSS_STEPS), self.loss_steps)
        require(self.gripper_hold_steps >= 0, "--gripper-hold-steps", ">= 0", self.gripper_hold_steps)
        require(self.gripper_hold_weight > 0, "--gripper-hold-weight", "> 0", self.gripper_hold_weight)
        require(self.weight_decay >= 0, "lifelong weight_decay", ">= 0", self.weight_decay)
        require(self.warmup_steps >= 0, "lifelong warmup_steps", ">= 0", self.warmup_steps)
        require(self.grad_clip > 0, "lifelong grad_clip", "> 0", self.grad_clip)
