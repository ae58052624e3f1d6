"""Execution pushes for demonstrations (DART, Laskey et al. 2017): the expert's clean action is recorded, a
pushed one is executed, so the data shows states off the expert's path and the expert's way back from them.

Behaviour cloning on clean demonstrations only ever sees the expert's own states; a policy's small errors then
compound into states no demonstration covers. A push adds a constant translation to the executed action for a
few steps while the expert keeps servoing (it reads the pushed state every step), so each push shows a drift of
a few centimetres and its correction, labelled with what the expert wanted at every step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from featurestore.errors import InputError
from sim.experts.motion import GRIP_OPEN

# Separates the push stream from the expert's own perturbation stream drawn from the same attempt seed.
PUSH_STREAM = 0x5055_5348


@dataclass(frozen=True)
class PushConfig:
    """When and how hard executed actions are pushed (``rate = 0`` records clean demonstrations)."""

    #: per-step probability of starting an execution push while the gripper is open (approach, descend,
    #: retreat; pushing a closing or loaded gripper mostly knocks objects over instead of teaching recovery):
    #: the expert's action is recorded, a pushed one executed (DART; default 0 = clean demonstrations)
    rate: float = 0.0
    min_steps: int = 4  # shortest push, steps (default: 4)
    max_steps: int = 10  # longest push, steps (default: 10)
    #: push speed in action units, 1.0 = 0.05 m per step (default: 0.5); against the expert's proportional
    #: servo a push of m holds the gripper about m * 0.05 m off its target
    magnitude: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.rate <= 1.0:
            raise InputError(f"--push-rate must be in [0, 1], got {self.rate}")
        if not 1 <= self.min_steps <= self.max_steps:
            raise InputError(f"push steps need 1 <= min ({self.min_steps}) <= max ({self.max_steps})")
        if not 0.0 < self.magnitude <= 1.0:
            raise InputError(f"--push-magnitude must be in (0, 1], got {self.magnitude}")

    @property
    def enabled(self) -> bool:
        return self.rate > 0.0


class ActionPusher:
    """Turns the expert's action into the executed one; records every push (start step, length, vector)."""

    def __init__(self, config: PushConfig, seed: int) -> None:
        self.config = config
        self.rng = np.random.default_rng([seed, PUSH_STREAM])
        self.vector = np.zeros(3)
        self.remaining = 0
        self.pushes: list[dict[str, Any]] = []
        self.pushed_steps = 0

    def __call__(self, step: int, action: np.ndarray) -> np.ndarray:
        c = self.config
        gripper_open = action[6] <= 0.5 * GRIP_OPEN
        if not gripper_open:
            self.remaining = 0
        elif self.remaining == 0 and c.enabled and self.rng.random() < c.rate:
            direction = self.rng.normal(size=3)
            self.vector = c.magnitude * direction / np.linalg.norm(direction)
            self.remaining = int(self.rng.integers(c.min_steps, c.max_steps + 1))
            self.pushes.append(
                {"step": step, "steps": self.remaining, "vector": [round(float(v), 4) for v in self.vector]}
            )
        if self.remaining == 0:
            return action
        self.remaining -= 1
        self.pushed_steps += 1
        executed = np.array(action, dtype=np.float64, copy=True)
        executed[:3] = np.clip(executed[:3] + self.vector, -1.0, 1.0)
        return executed
