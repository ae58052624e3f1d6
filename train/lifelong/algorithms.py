"""Lifelong algorithms behind one small interface, and their registry.

An algorithm decides, for each stage, which steps are trained on and where their inputs come from, and whether
the IFA loss is added. The trainer does the rest (optimisation, checkpoints, the replay buffer's bookkeeping).

- ``sequential``: fine-tune on the new tasks only.
- ``er``: raw experience replay (the paper's "RR"): the buffer's steps of old tasks are re-read as raw frames from
  the demonstration files and go back through the frozen front every time they are replayed.
- ``mlr``: Multimodal Latent Replay: the buffer is an index set over the latent store.
- ``mlr_ifa``: MLR plus Incremental Feature Adjustment.
- ``multitask``: every lifelong task seen so far, all of its data, trained jointly from the pretrained weights
  (the upper reference).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

Source = Literal["latent", "raw"]


@dataclass(frozen=True)
class StagePlan:
    """What a stage trains on: step indices into the latent store, each read from a source."""

    current_steps: np.ndarray
    replay_steps: np.ndarray
    replay_source: Source
    use_ifa: bool
    restart_from_pretrained: bool


class LifelongAlgorithm:
    """Base class: subclasses set the class attributes; ``plan`` may be overridden."""

    name: ClassVar[str]
    replay_source: ClassVar[Source | None] = None
    use_ifa: ClassVar[bool] = False
    joint: ClassVar[bool] = False

    def plan(self, new_steps: np.ndarray, buffer_steps: np.ndarray, seen_steps: np.ndarray) -> StagePlan:
        """``new_steps``: all steps of this stage's tasks; ``buffer_steps``: the replay index set;
        ``seen_steps``: all steps of every earlier lifelong task (only ``multitask`` may use them)."""
        empty = np.zeros(0, dtype=np.int64)
        if self.joint:
            return StagePlan(np.concatenate([seen_steps, new_steps]), empty, "latent", False, True)
        replay = buffer_steps if self.replay_source else empty
        return StagePlan(new_steps, replay, self.replay_source or "latent", self.use_ifa, False)


ALGORITHMS: dict[str, type[LifelongAlgorithm]] = {}


def register(cls: type[LifelongAlgorithm]) -> type[LifelongAlgorithm]:
    ALGORITHMS[cls.name] = cls
    return cls


@register
class Sequential(LifelongAlgorithm):
    name = "sequential"


@register
class ExperienceReplay(LifelongAlgorithm):
    name = "er"
    replay_source = "raw"


@register
class LatentReplay(LifelongAlgorithm):
    name = "mlr"
    replay_source = "latent"


@register
class LatentReplayIFA(LifelongAlgorithm):
    name = "mlr_ifa"
    replay_source = "latent"
    use_ifa = True


@register
class Multitask(LifelongAlgorithm):
    name = "multitask"
    joint = True


def get_algorithm(name: str) -> LifelongAlgorithm:
    from featurestore.errors import InputError

    if name not in ALGORITHMS:
        raise InputError(f"--algo: unknown algorithm {name!r}; choose one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[name]()
