"""The shared learning-rate schedule: warm-up then decay, and resume from a saved state."""

import math

import pytest
import torch

from train.config import SCHEDULES
from train.schedules import warmup_schedule


def _rates(schedule: str, warmup: int, total: int, steps: int) -> list[float]:
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=2.0)
    scheduler = warmup_schedule(optimizer, schedule, warmup, total)
    rates = []
    for _ in range(steps):
        rates.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    return rates


@pytest.mark.parametrize(
    ("schedule", "after_warmup"),
    [
        ("linear", lambda p: 1.0 - p),
        ("cosine", lambda p: 0.5 * (1.0 + math.cos(math.pi * p))),
        ("constant", lambda p: 1.0),
    ],
)
def test_warmup_then_schedule(schedule, after_warmup) -> None:
    warmup, total = 4, 20
    rates = _rates(schedule, warmup, total, total)
    assert rates[:warmup] == pytest.approx([2.0 * s / warmup for s in range(warmup)])
    decay = [2.0 * after_warmup((s - warmup) / (total - warmup)) for s in range(warmup, total)]
    assert rates[warmup:] == pytest.approx(decay)


def test_resumes_from_state_dict() -> None:
    whole = _rates("cosine", 3, 12, 12)
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=2.0)
    first = warmup_schedule(optimizer, "cosine", 3, 12)
    for _ in range(5):
        optimizer.step()
        first.step()
    resumed_optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=2.0)
    resumed = warmup_schedule(resumed_optimizer, "cosine", 3, 12)  # then the states, as pretraining resumes
    resumed_optimizer.load_state_dict(optimizer.state_dict())
    resumed.load_state_dict(first.state_dict())
    resumed_optimizer.step()
    resumed.step()
    assert resumed_optimizer.param_groups[0]["lr"] == pytest.approx(whole[6])


def test_unknown_schedule_is_refused() -> None:
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    with pytest.raises(ValueError, match="unknown learning-rate schedule 'step'.*cosine"):
        warmup_schedule(optimizer, "step", 0, 10)


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_every_configurable_schedule_builds(schedule: str) -> None:
    """Every value ``TrainConfig.schedule`` accepts maps to a transformers scheduler."""
    assert len(_rates(schedule, warmup=2, total=6, steps=6)) == 6
