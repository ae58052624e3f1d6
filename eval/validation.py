"""Closed-loop validation of a policy while a lifelong stage trains (``--keep best``, LIBERO's checkpoint rule).

Episodes start from placements that LIBERO's own samplers draw under validation seeds: never a fixed init state
(the final evaluation starts from those) nor a demonstration's placement (demos are seeded by the generation
seed, task and attempt; validation seeds come from their own stream). A stage's episodes are the same at every
validated epoch, so epochs are compared on the same placements.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from eval.plan import episode_seed
from eval.rollout import PolicyRunner, roll_out

#: First entropy word of every validation seed ("val"), which keeps them apart from evaluation's and demos'.
VALIDATION_STREAM = 0x76616C


def validation_seed(seed: int, stage: int, task: str, episode: int) -> int:
    """The placement seed of validation episode ``episode`` of ``task`` at ``stage``."""
    return episode_seed(seed, stage, task, episode, stream=VALIDATION_STREAM)


class RolloutValidator:
    """``train.lifelong.selection.StageValidator`` by rollouts: ``episodes`` sampled placements per task, each up
    to the suite's evaluation horizon, one env per task built once and reused."""

    def __init__(
        self,
        suites: dict[str, str],
        env_config: Any,
        episodes: int,
        seed: int,
        max_steps: dict[str, int],
        mode: str = "mean",
    ) -> None:
        self.suites = suites  # task name -> LIBERO suite
        self.env_config = env_config
        self.episodes = episodes
        self.seed = seed
        self.max_steps = max_steps  # per suite
        self.mode = mode
        self._envs: dict[str, Any] = {}

    def __call__(self, policies: Mapping[str, Any], stage: int) -> float:
        successes = 0
        for task, policy in policies.items():
            env = self._env(task)
            for k in range(self.episodes):
                seed = validation_seed(self.seed, stage, task, k)
                torch.manual_seed(seed)  # sampled action modes follow the episode's seed, as in evaluation
                obs = env.reset_sampled(seed)
                actor = PolicyRunner(policy, policy.config.window, mode=self.mode)
                success, _steps = roll_out(env, actor, obs, self.max_steps[self.suites[task]])
                successes += success
        return successes / (self.episodes * len(policies))

    def _env(self, task: str) -> Any:
        from sim.envs import make_env

        if task not in self._envs:
            self._envs[task] = make_env(self.suites[task], task, self.env_config)
        return self._envs[task]

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()
