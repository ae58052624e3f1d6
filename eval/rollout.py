"""One closed-loop episode: actors (the policy with a ring-buffer window, scripted experts, zero actions) and the
episode loop over an ``eval.envs`` task env.

The policy runner encodes each observation exactly once (``front.encode_step``) and keeps the last L step
tokens in a ring buffer; the window is initialised with the first step's tokens repeated L times, which is the
store's padding rule (ARCHITECTURE.md), so rollout and training windows are identical. Language features are
computed once per instruction.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from eval.records import EpisodeRecord, EpisodeSpec

log = logging.getLogger(__name__)


class Actor(Protocol):
    """Chooses actions for one episode at a time."""

    def begin(self, env: Any, obs: dict[str, np.ndarray]) -> None:
        """Start an episode in ``env`` whose first observation is ``obs``."""

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The 7-D action for the current observation."""


class RingWindow:
    """The last L per-step token tensors ``[M, E]``, read back oldest first as ``[L, M, E]``.

    The first push fills all L slots (the first step repeated); each later push overwrites the oldest slot.
    """

    def __init__(self, length: int) -> None:
        if length < 1:
            raise ValueError(f"window length must be >= 1, got {length}")
        self.length = length
        self._buf: torch.Tensor | None = None
        self._oldest = 0

    def clear(self) -> None:
        self._buf = None
        self._oldest = 0

    def push(self, tokens: torch.Tensor) -> None:
        if self._buf is None:
            self._buf = tokens.unsqueeze(0).repeat(self.length, *([1] * tokens.dim())).clone()
            self._oldest = 0
            return
        self._buf[self._oldest] = tokens
        self._oldest = (self._oldest + 1) % self.length

    def window(self) -> torch.Tensor:
        if self._buf is None:
            raise RuntimeError("RingWindow.window() before the first push")
        if self._oldest == 0:
            return self._buf
        return torch.cat([self._buf[self._oldest :], self._buf[: self._oldest]])


def obs_batch(obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """One observation as a batch of one: uint8 images stay uint8, float arrays become float32."""
    batch = {}
    for key, value in obs.items():
        if not isinstance(value, np.ndarray):
            continue
        array = np.ascontiguousarray(value)
        if array.dtype.kind == "f":
            array = array.astype(np.float32, copy=False)
        batch[key] = torch.from_numpy(array).unsqueeze(0)
    return batch


class PolicyRunner:
    """Closed-loop actor for a ``train.policy.Policy``: encode once per step, decode the ring-buffer window.

    ``on_window`` (optional) is called with each decoder input window ``[L, M, E]``, e.g. to check parity with
    the store's windows.
    """

    def __init__(
        self,
        policy: Any,
        window: int,
        mode: str = "mean",
        on_window: Callable[[torch.Tensor], None] | None = None,
    ) -> None:
        self.policy = policy.eval()
        self.mode = mode
        self.ring = RingWindow(window)
        self.on_window = on_window
        self._language: dict[str, torch.Tensor] = {}
        self._current: torch.Tensor | None = None
        self.encode_calls = 0

    def language_feature(self, instruction: str) -> torch.Tensor:
        """``front.language_features([instruction])``, computed once per instruction."""
        if instruction not in self._language:
            with torch.inference_mode():
                self._language[instruction] = self.policy.front.language_features([instruction])
        return self._language[instruction]

    def begin(self, env: Any, obs: dict[str, np.ndarray]) -> None:
        self.start(env.instruction)

    def start(self, instruction: str) -> None:
        """Start an episode for ``instruction`` (clears the window)."""
        self._current = self.language_feature(instruction)
        self.ring.clear()

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self._current is None:
            raise RuntimeError("PolicyRunner.act() before start()")
        with torch.inference_mode():
            tokens = self.policy.front.encode_step(obs_batch(obs), self._current)  # [1, M, E]
            self.encode_calls += 1
            self.ring.push(tokens[0])
            window = self.ring.window()
            if self.on_window is not None:
                self.on_window(window.clone())
            action = self.policy.back.act(window.unsqueeze(0), mode=self.mode)[0]
        return np.clip(action.detach().cpu().numpy().astype(np.float64), -1.0, 1.0)


class ZeroActor:
    """All-zero actions: the do-nothing baseline (never succeeds)."""

    def begin(self, env: Any, obs: dict[str, np.ndarray]) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.zeros(7)


class FrameRecorder:
    """Wraps an actor and keeps every observation it is shown (``frames``), for videos and audits."""

    def __init__(self, actor: Actor, frames: list[dict[str, np.ndarray]]) -> None:
        self.actor = actor
        self.frames = frames

    def begin(self, env: Any, obs: dict[str, np.ndarray]) -> None:
        self.actor.begin(env, obs)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        self.frames.append(obs)
        return self.actor.act(obs)


def write_video(frames: list[dict[str, np.ndarray]], path: str | os.PathLike, fps: int = 20) -> Path:
    """Both cameras side by side, upright (LIBERO renders them upside down), as a GIF or MP4 (by suffix)."""
    import imageio.v3 as iio

    from featurestore.persist import atomic_path

    path = Path(path)
    images = [np.concatenate([f["agentview_rgb"][::-1], f["eye_in_hand_rgb"][::-1]], axis=1) for f in frames]
    options = {"duration": 1000 / fps, "loop": 0} if path.suffix == ".gif" else {"fps": fps}
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, np.stack(images), extension=path.suffix, **options)
    return path


def run_episode(env: Any, actor: Actor, spec: EpisodeSpec, max_steps: int) -> EpisodeRecord:
    """Reset ``env`` to ``spec.init_index``, step ``actor`` until success or ``max_steps``; time it all."""
    start = time.perf_counter()
    np.random.seed(spec.seed % 2**32)
    torch.manual_seed(spec.seed)
    obs = env.reset(spec.init_index, seed=spec.seed % 2**32)
    actor.begin(env, obs)
    success, steps = False, 0
    while steps < max_steps and not success:
        obs, success = env.step(actor.act(obs))
        steps += 1
    wall = time.perf_counter() - start
    log.debug("%s: %s in %d steps, %.1f s", spec.key, "success" if success else "failure", steps, wall)
    return EpisodeRecord.of(spec, steps=steps, success=bool(success), wall_s=round(wall, 3), worker=_worker())


def _worker() -> str:
    return f"{os.uname().nodename}:{os.getpid()}"
