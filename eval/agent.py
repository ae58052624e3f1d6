"""A trained policy for a user's own LIBERO loop: ``load_policy(path)`` gives an object with ``reset()`` and
``act(obs, instruction) -> action``.

It is the actor ``pipeline eval`` rolls out (``eval.rollout.PolicyRunner``: one front pass per observation, the
ring-buffer window padded as the stores pad it), behind the observation adapter ``sim.envs`` applies to every
env step, so a raw robosuite/LIBERO observation gives the action ``pipeline eval`` would give. It lives in
``eval`` because the ring buffer and the adapter do (the import rule, docs/ARCHITECTURE.md).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from eval.rollout import PolicyRunner
from featurestore.errors import InputError
from train.config import ACT_MODES, PolicyConfig

#: A key of a raw robosuite observation (``OffScreenRenderEnv.step``) that the dataset-key form lacks.
RAW_KEY = "robot0_eef_pos"


class LiberoPolicy:
    """A loaded policy acting on raw LIBERO observations (or on observations with LIBERO's dataset keys).

    Call ``reset()`` at the start of every episode: the window of past steps restarts from the next
    observation. ``render_lod`` is the render level of detail of the frames the policy was trained on.
    """

    def __init__(self, policy: Any, config: PolicyConfig, render_lod: str, mode: str = "mean") -> None:
        if mode not in ACT_MODES:
            raise InputError(f"mode: expected one of {ACT_MODES}, got {mode!r}")
        self.config = config
        self.render_lod = render_lod
        self.runner = PolicyRunner(policy, config.window, mode=mode)
        self._instruction: str | None = None
        self._seed = 0

    def reset(self, seed: int = 0) -> None:
        """Start a new episode; ``seed`` seeds the sampled action modes (``mode="sample"``...)."""
        self._instruction = None
        self._seed = seed

    def act(self, obs: dict[str, Any], instruction: str) -> np.ndarray:
        """The 7-D action (OSC_POSE delta and gripper, clipped to [-1, 1]) for ``obs`` under ``instruction``."""
        if instruction != self._instruction:  # first step of an episode, or a new task without reset()
            self.runner.start(instruction, self._seed)
            self._instruction = instruction
        return self.runner.act(dataset_observation(obs))


def dataset_observation(obs: dict[str, Any]) -> dict[str, np.ndarray]:
    """``obs`` with LIBERO's dataset keys: a raw robosuite observation goes through ``sim.envs``' adapter (the
    one every ``pipeline eval`` step goes through); one that already has the dataset keys is returned as is."""
    if RAW_KEY in obs:
        from sim.envs import adapt_observation

        return adapt_observation(obs)
    return obs


def load_policy(path: str | os.PathLike, stage: int | None = None, mode: str = "mean") -> LiberoPolicy:
    """The policy of a checkpoint file (``policy.pt`` / ``policy.safetensors``) or of a lifelong run directory
    after ``stage`` (0-based; default: its last finished stage), in eval mode, acting with ``mode``
    (``train.config.ACT_MODES``)."""
    from sim.render_lod import recorded_identity
    from train.checkpoint import load_checkpoint, trained_render_lod
    from train.lifelong.rundir import LifelongRunDir

    path = Path(path)
    if path.is_dir():
        run = LifelongRunDir(path)
        finished = run.stages
        if not finished:
            raise InputError(f"{path}: the lifelong run has no finished stage")
        stage = finished[-1].index if stage is None else stage
        if not 0 <= stage < len(finished):
            raise InputError(f"{path}: stage {stage} is not a finished stage (0..{len(finished) - 1})")
        checkpoint = run.meta["pretrain_checkpoint"]
        policy, config, _meta = load_checkpoint(checkpoint)
        run.apply_stage(policy, stage)
    elif stage is not None:
        raise InputError(f"{path}: stage={stage} needs a lifelong run directory, not a checkpoint file")
    else:
        checkpoint = path
        policy, config, _meta = load_checkpoint(path)
    return LiberoPolicy(policy, config, recorded_identity(trained_render_lod(checkpoint)), mode)
