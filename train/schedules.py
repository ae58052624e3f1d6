"""The learning-rate schedule of both training loops (pretraining and each lifelong stage): a linear warm-up
from 0, then a linear or cosine decay to 0, or a constant rate; transformers' schedulers (``LambdaLR``s, so an
optimizer's schedule state saves and resumes with torch's ``state_dict``)."""

from __future__ import annotations

import torch
from transformers import get_scheduler

from train.config import SCHEDULES

#: ``TrainConfig.schedule`` -> transformers' scheduler name.
_TRANSFORMERS_NAMES = {"linear": "linear", "cosine": "cosine", "constant": "constant_with_warmup"}


def warmup_schedule(
    optimizer: torch.optim.Optimizer, schedule: str, warmup_steps: int, total_steps: int
) -> torch.optim.lr_scheduler.LRScheduler:
    """``warmup_steps`` of linear warm-up, then ``schedule`` over the rest of ``total_steps`` optimizer steps."""
    if schedule not in _TRANSFORMERS_NAMES:
        raise ValueError(f"unknown learning-rate schedule {schedule!r}; choose from {SCHEDULES}")
    return get_scheduler(
        _TRANSFORMERS_NAMES[schedule],
        optimizer,
        num_warmup_steps=warmup_steps,
        num_training_steps=max(1, total_steps),
    )
