"""Lifelong algorithms behind one small interface, and their registry.

An algorithm decides, for each stage, which steps are trained on, where their inputs come from, which parts of
the policy train, and whether the IFA loss is added. The trainer does the rest (optimisation, checkpoints, the
replay buffer's bookkeeping).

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
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

# Where a stage's windows come from: ``latent`` the latent store; ``raw`` raw frames from the demonstration files
# through the frozen front; ``front`` the front's inputs from an input store (cached backbone features or
# frames, proprio, language) through the trainable front.
Source = Literal["latent", "raw", "front"]


@dataclass(frozen=True)
class StagePlan:
    """What a stage trains on: step indices into the latent store, each read from a source."""

    current_steps: np.ndarray
    replay_steps: np.ndarray
    replay_source: Source
    use_ifa: bool
    restart_from_pretrained: bool
    current_source: Source = "latent"


class LifelongAlgorithm:
    """Base class: subclasses set the class attributes; ``plan`` may be overridden."""

    name: ClassVar[str]
    replay_source: ClassVar[Source | None] = None
    use_ifa: ClassVar[bool] = False
    joint: ClassVar[bool] = False
    # True: every part that pretraining trains stays trainable (the front head, and LoRA adapters where the
    # preset has them); all windows come from the input store through the current front. False: the front is
    # frozen and only the decoder and GMM head train.
    trains_front: ClassVar[bool] = False
    # True: the buffer keeps raw data (frames + proprio of every window step), and its size is counted so.
    raw_buffer: ClassVar[bool] = False

    def plan(self, new_steps: np.ndarray, buffer_steps: np.ndarray, seen_steps: np.ndarray) -> StagePlan:
        """``new_steps``: all steps of this stage's tasks; ``buffer_steps``: the replay index set;
        ``seen_steps``: all steps of every earlier lifelong task (only ``multitask`` may use them)."""
        empty = np.zeros(0, dtype=np.int64)
        if self.joint:
            return StagePlan(np.concatenate([seen_steps, new_steps]), empty, "latent", False, True)
        current: Source = "front" if self.trains_front else "latent"
        replay = buffer_steps if self.replay_source else empty
        return StagePlan(new_steps, replay, self.replay_source or current, self.use_ifa, False, current)


ALGORITHMS: dict[str, type[LifelongAlgorithm]] = {}


def register(cls: type[LifelongAlgorithm]) -> type[LifelongAlgorithm]:
    if cls.trains_front and (cls.use_ifa or cls.joint or cls.replay_source not in (None, "front")):
        raise TypeError(f"{cls.name}: a trainable-front algorithm reads every window through the front")
    ALGORITHMS[cls.name] = cls
    return cls


@register
class Sequential(LifelongAlgorithm):
    name = "sequential"
    trains_front = True


@register
class ExperienceReplay(LifelongAlgorithm):
    name = "er"
    replay_source = "front"
    trains_front = True
    raw_buffer = True


@register
class SequentialFrozen(LifelongAlgorithm):
    name = "sequential_frozen"


@register
class ExperienceReplayFrozen(LifelongAlgorithm):
    name = "er_frozen"
    replay_source = "raw"
    raw_buffer = True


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
