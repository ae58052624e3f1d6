"""Typed configuration of a lifelong run; saved into run.json and every stage checkpoint."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, get_args

from featurestore.errors import require
from featurestore.persist import RECORDED_IF
from train.config import LOSS_STEPS, LossSteps
from train.protocols import get_protocol

# Paper, supplementary "Influence of the Angular Scaling Parameter": best alpha per suite.
CheckpointRule = Literal["last", "best"]
CHECKPOINT_RULES: tuple[str, ...] = get_args(CheckpointRule)
BatchMix = Literal["pooled", "fixed"]
BATCH_MIXES: tuple[str, ...] = get_args(BatchMix)
DEFAULT_ALPHA = {"libero_object": 0.3, "libero_goal": 0.7, "libero_50": 0.1}


@dataclass(frozen=True)
class IFAConfig:
    """Incremental Feature Adjustment settings (paper defaults)."""

    alpha: float | None = None  # IFA margin scale (default: per suite, DEFAULT_ALPHA: 0.3 / 0.7 / 0.1)
    lam: float = 0.1  # IFA loss weight (default: 0.1)
    distance: Literal["angle", "cosine"] = "angle"  # IFA distance between features
    reference: Literal["language", "mean-global"] = "language"  # IFA reference feature
    pair_proportion: float = 0.5  # top proportion of pairs in every modality (default: 0.5)
    modalities: tuple[str, ...] = ("agentview", "language")  # similarity modalities (agentview,language)

    def __post_init__(self) -> None:
        """The range checks, naming the `pipeline lifelong` option that sets each field."""
        require(self.alpha is None or self.alpha >= 0, "--alpha", ">= 0", self.alpha)
        require(self.lam >= 0, "--lam", ">= 0", self.lam)
        require(self.distance in ("angle", "cosine"), "--distance", "angle or cosine", self.distance)
        require(
            self.reference in ("language", "mean-global"),
            "--reference",
            "language or mean-global",
            self.reference,
        )
        require(0.0 < self.pair_proportion <= 1.0, "--pair-proportion", "in (0, 1]", self.pair_proportion)
        require(
            len(self.modalities) > 0 and all(self.modalities),
            "--modalities",
            "a comma list of token names",
            self.modalities,
        )

    def resolved_alpha(self, suite: str) -> float:
        return self.alpha if self.alpha is not None else DEFAULT_ALPHA.get(suite, 0.3)


@dataclass(frozen=True)
class EWCConfig:
    """Online EWC (``train.lifelong.algorithms.ewc``), LIBERO's settings: the penalty
    ``strength * sum(F * (theta - theta*)^2)``, with F LIBERO's normalisation (the squared gradient of a batch's
    mean BC loss, averaged over the stage's batches) and the Fisher of earlier stages decayed by ``gamma``."""

    strength: float = 5e4  # --algo ewc: penalty strength (LIBERO's 5e4)
    gamma: float = 0.9  # --algo ewc: decay of earlier stages' Fisher (LIBERO's 0.9)

    def __post_init__(self) -> None:
        """The range checks, naming the `pipeline lifelong` option that sets each field."""
        require(self.strength >= 0, "--ewc-lambda", ">= 0", self.strength)
        require(0.0 <= self.gamma <= 1.0, "--ewc-gamma", "in [0, 1]", self.gamma)


@dataclass(frozen=True)
class M2DistillConfig:
    """M2Distill's distillation on the replayed windows (``train.lifelong.algorithms.m2distill``): the weights of
    the latent L2 and of the Monte Carlo KL of the GMM policies, and the draws per window. Untuned defaults."""

    latent_weight: float = 1.0  # --algo m2distill: weight of the latent L2 to the last stage's (default: 1)
    policy_weight: float = 1.0  # --algo m2distill: weight of the KL to the previous stage's GMM (default: 1)
    samples: int = 8  # --algo m2distill: Monte Carlo draws per window of that KL (default: 8)

    def __post_init__(self) -> None:
        """The range checks, naming the key that sets each field."""
        require(self.latent_weight >= 0, "lifelong.m2distill.latent_weight", ">= 0", self.latent_weight)
        require(self.policy_weight >= 0, "lifelong.m2distill.policy_weight", ">= 0", self.policy_weight)
        require(self.samples >= 1, "lifelong.m2distill.samples", ">= 1", self.samples)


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
class LifelongConfig:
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
    ifa: IFAConfig = field(default_factory=IFAConfig)
    # each recorded in its algorithm's runs only (``featurestore.persist.RECORDED_IF``): the others' stay as they were
    ewc: EWCConfig = field(default_factory=EWCConfig, metadata={RECORDED_IF: lambda c: c.algo == "ewc"})
    m2distill: M2DistillConfig = field(
        default_factory=M2DistillConfig, metadata={RECORDED_IF: lambda c: c.algo == "m2distill"}
    )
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


# `paper`: batch 10, 100 epochs, AdamW 1e-4 with a linear schedule (paper Sec. 4 "Setup") and the paper's
# lifelong objective, one action per window for new and replayed samples alike (Sec. 3.1: the expectation over
# (o_<=t, a_t) ~ D_k u B of L_BC(pi(a_t | o_<=t), a_t)); the authors' release adds weight decay 0.1, 500 warm-up
# steps and gradient clipping at 100. `cpu`: a larger batch, 10 epochs at 3e-4 (the `cpu` pretraining's rate; 5
# epochs at 1e-4 left milk and orange juice at 0/10 through a front that can do them: docs/lifelong.md), the
# every-step loss on the new task's windows (up to 8 targets per window) and the `cpu` pretraining's held
# fingers (12 steps, weight 3).
LIFELONG_PRESETS: dict[str, LifelongConfig] = {
    "paper": LifelongConfig(epochs=100, batch_size=10, warmup_steps=500, loss_steps="last"),
    "cpu": LifelongConfig(epochs=10, lr=3e-4, gripper_hold_steps=12, gripper_hold_weight=3.0),
    "tiny": LifelongConfig(epochs=2, batch_size=8, warmup_steps=2),
}
