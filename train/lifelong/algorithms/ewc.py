"""``ewc``: LIBERO's EWC baseline (Kirkpatrick et al. 2017, online as in Schwarz et al. 2018), on the decoder and
GMM head behind the frozen front, replaying nothing.

Each stage trains on its new tasks with ``strength * sum(F * (theta - theta*)^2)`` added to the BC loss, theta* the
weights at the end of the previous stage (no penalty in the first). At the end of a stage, as LIBERO's
``end_task``, one pass over the new tasks' windows at the final weights estimates the diagonal Fisher from the BC
loss alone (the penalty is not in that pass): the squared gradient of each batch's mean BC loss, averaged over the
batches; earlier stages' Fisher decays by ``gamma``. Settings: ``EWCConfig``, the subtree ``lifelong.ewc``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from featurestore.errors import require
from featurestore.windows import target_steps
from train.lifelong.algorithms.base import Batch, LifelongAlgorithm, Stage, StagePlan
from train.lifelong.algorithms.registry import register

#: Seeds the Fisher pass's batch order beside (run seed, stage), apart from the stage's training order.
FISHER_ORDER_SEED = 1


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


@register
class EWC(LifelongAlgorithm):
    name = "ewc"
    table_position = 50
    loss_terms = {"ewc": "EWC penalty"}
    config_type = EWCConfig
    config_aliases = {"--ewc-lambda": "strength", "--ewc-gamma": "gamma"}

    def __init__(self) -> None:
        self.anchor: dict[str, torch.Tensor] = {}  # theta*: the trainable back's weights after the last stage
        self.fisher: dict[str, torch.Tensor] = {}
        self.params: dict[str, torch.nn.Parameter] = {}
        self.strength = 0.0

    def start_stage(self, stage: Stage) -> StagePlan:
        self.params = {n: p for n, p in stage.policy.back.named_parameters() if p.requires_grad}
        self.strength = stage.config.ewc.strength
        return super().start_stage(stage)

    def extra_loss(self, batch: Batch) -> dict[str, tuple[torch.Tensor, float]]:
        if not self.anchor:  # the first stage has nothing to consolidate
            return {}
        drift = [(self.fisher[n] * (p - self.anchor[n]) ** 2).sum() for n, p in self.params.items()]
        return {"ewc": (torch.stack(drift).sum(), self.strength)}

    def end_stage(self, stage: Stage) -> None:
        fisher = stage_fisher(stage, self.params)
        gamma = stage.config.ewc.gamma
        for n, p in self.params.items():
            self.fisher[n] = gamma * self.fisher[n] + fisher[n] if n in self.fisher else fisher[n]
            self.anchor[n] = p.detach().clone()

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {f"{kind}.{n}": t for kind in ("anchor", "fisher") for n, t in getattr(self, kind).items()}

    def load_state_dict(self, tensors: dict[str, torch.Tensor]) -> None:
        for key, tensor in tensors.items():
            kind, name = key.split(".", 1)
            getattr(self, kind)[name] = tensor


def stage_fisher(stage: Stage, params: dict[str, torch.nn.Parameter]) -> dict[str, torch.Tensor]:
    """Diagonal Fisher of ``params`` on the stage's new tasks: the mean over batches (the run's batch size, an
    order drawn from the run's seed and the stage) of the squared gradient of the batch's mean BC loss, targets
    as the run's ``loss_steps``, on the stored windows (no held fingers), the back in eval mode (no dropout)."""
    store, back, config = stage.store, stage.policy.back, stage.config
    steps = np.random.default_rng([config.seed, stage.index, FISHER_ORDER_SEED]).permutation(
        stage.steps_of(stage.new_tasks)
    )
    fisher = {n: torch.zeros_like(p) for n, p in params.items()}
    back.eval()
    batches = range(0, len(steps), config.batch_size)
    for lo in batches:
        index = store.window_index(steps[lo : lo + config.batch_size], back.window)
        rows, valid = target_steps(index, config.loss_steps)
        H = torch.from_numpy(store.read("latents", index).astype(np.float32))
        actions = torch.from_numpy(store.read("actions", rows).astype(np.float32))
        back.zero_grad(set_to_none=True)
        back.bc_loss(H, actions, valid)[0].backward()
        for n, p in params.items():
            if p.grad is not None:
                fisher[n] += p.grad.detach() ** 2
    back.zero_grad(set_to_none=True)
    return {n: f / max(1, len(batches)) for n, f in fisher.items()}
