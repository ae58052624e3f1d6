"""The scripted experts as an eval actor (``eval.rollout.Actor``): ``ActorSource("expert", EXPERT_ACTOR)``."""

from __future__ import annotations

from typing import Any

#: The import path ``eval.workers`` builds expert actors from.
EXPERT_ACTOR = "sim.experts.actor:ExpertActor"


class ExpertActor:
    """Adapter from a scripted expert (``sim.experts``) to the ``Actor`` protocol: a fresh expert per
    episode, its perturbations drawn from ``seed``; it reads privileged state from the env."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.env: Any = None
        self.expert: Any = None

    def begin(self, env: Any, obs: Any) -> None:
        from sim.experts import make_expert

        self.env = env
        self.expert = make_expert(env.task, self.seed)
        self.expert.reset(env)

    def act(self, obs: Any) -> Any:
        return self.expert.act(self.env)
