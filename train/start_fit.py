"""How well a pretrained policy fits its own demonstrations by phase of the episode, open loop and without a
simulator: for the first steps, the next steps and the rest, the share of steps whose most likely GMM mode
moves within 60 degrees of the demonstrated translation and has the demonstrated gripper sign.

A front whose mean NLL is as low as a good one's can still mis-fit the episodes' starts and then solve no base
task in closed loop (docs/policy.md, "The spread of the comparison recipe's fronts"); the first phase tells it
apart (``gate_value``), which the pretraining gate uses (``train.pretrain_attempts``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from featurestore.store import FeatureStore
from train.policy import Policy
from train.pretrain import StepData, TaskLanguage, window_tokens

#: (name, offsets from an episode's start); the last phase reads every 5th step.
PHASES = (
    ("steps 0-9", range(0, 10)),
    ("steps 10-24", range(10, 25)),
    ("steps 25+ (every 5th)", range(25, 10**6, 5)),
)
#: The phase the gate reads: where a failing front's episodes go wrong.
GATE_PHASE = PHASES[0][0]
AGREE_COSINE = 0.5  # 60 degrees
BATCH = 256


@dataclass(frozen=True)
class PhaseFit:
    """Open-loop agreement of the policy's most likely mode with the demonstrations over one phase."""

    phase: str
    steps: int
    translation: float  # share of steps whose translation is within 60 degrees of the demonstrated one
    gripper: float  # share of steps with the demonstrated gripper sign


def phase_rows(store: FeatureStore, task_ids: list[int], offsets: range) -> np.ndarray:
    """Global rows at ``offsets`` from the start of every committed episode of ``task_ids``."""
    episodes = store.episodes()
    wanted = np.isin(episodes.task_id, task_ids)
    return np.array(
        [
            int(start) + o
            for start, length in zip(episodes.start[wanted], episodes.length[wanted], strict=True)
            for o in offsets
            if o < length
        ],
        dtype=np.int64,
    )


def start_fit(policy: Policy, data: StepData) -> list[PhaseFit]:
    """The policy's fit of the demonstrations ``data`` holds (of the step store it was trained on), per phase of
    PHASES; the policy is evaluated in eval mode and left in the mode it was in."""
    store = data.store
    language = TaskLanguage([t.instruction for t in store.tasks])
    training = policy.training
    policy.eval()
    try:
        return [
            _phase_fit(policy, data, store, name, phase_rows(store, data.task_ids, o), language)
            for name, o in PHASES
        ]
    finally:
        policy.train(training)


def _phase_fit(
    policy: Policy, data: StepData, store: FeatureStore, name: str, rows: np.ndarray, language: TaskLanguage
) -> PhaseFit:
    moves, grips = [], []
    window = policy.config.window
    for lo in range(0, len(rows), BATCH):
        batch = rows[lo : lo + BATCH]
        windows = store.window_index(batch, window)
        with torch.no_grad():
            gmm = policy.back(window_tokens(policy, data, windows, language(policy, data, windows))).gmm
        mean = gmm.means[torch.arange(len(batch)), gmm.logits.argmax(-1)]
        demo = data.actions[batch].float()
        moves.append(torch.nn.functional.cosine_similarity(mean[:, :3], demo[:, :3], dim=-1) > AGREE_COSINE)
        grips.append(torch.sign(mean[:, 6]) == torch.sign(demo[:, 6]))
    return PhaseFit(
        name, len(rows), float(torch.cat(moves).float().mean()), float(torch.cat(grips).float().mean())
    )


def gate_value(fits: list[PhaseFit]) -> float:
    """The lower of translation and gripper agreement over GATE_PHASE."""
    fit = next(f for f in fits if f.phase == GATE_PHASE)
    return min(fit.translation, fit.gripper)
