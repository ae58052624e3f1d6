"""One closed-loop episode: actors (the policy with a ring-buffer window, scripted experts, zero actions) and the
episode loop over an ``sim.envs`` task env.

The policy runner encodes each observation exactly once (``front.encode_step``) and keeps the last L step
tokens in a ring buffer; the window is initialised with the first step's tokens repeated L times, which is the
store's padding rule (ARCHITECTURE.md), so rollout and training windows are identical. Language features are
computed once per instruction.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from eval.records import EpisodeRecord, EpisodeSpec
from train.config import SAMPLED_ACT_MODES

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


class BatchedPolicyRunner:
    """Closed-loop actor of a ``train.policy.Policy`` for several envs stepped in lockstep (slots): each step,
    one batched front pass encodes every active slot's observation once, each slot's ring buffer takes its
    tokens, and one batched decoder pass acts for all of them.

    ``mode="sample"`` draws each slot's action from its own generator, seeded at ``start_slot``, so a slot's
    actions do not depend on what the other slots do. ``on_window`` (optional) is called with each decoder
    input window ``[L, M, E]``, e.g. to check parity with the store's windows.
    """

    def __init__(
        self,
        policy: Any,
        window: int,
        mode: str = "mean",
        slots: int = 1,
        on_window: Callable[[torch.Tensor], None] | None = None,
    ) -> None:
        self.policy = policy.eval()
        self.mode = mode
        self.rings = [RingWindow(window) for _ in range(slots)]
        self.on_window = on_window
        self._language: dict[str, torch.Tensor] = {}
        self._current: list[torch.Tensor | None] = [None] * slots
        self._generators: list[torch.Generator | None] = [None] * slots
        self.encode_calls = 0

    def language_feature(self, instruction: str) -> torch.Tensor:
        """``front.language_features([instruction])``, computed once per instruction."""
        if instruction not in self._language:
            with torch.inference_mode():
                self._language[instruction] = self.policy.front.language_features([instruction])
        return self._language[instruction]

    def start_slot(self, slot: int, instruction: str, seed: int = 0) -> None:
        """Start an episode for ``instruction`` in ``slot`` (clears its window; ``seed`` seeds its samples)."""
        self._current[slot] = self.language_feature(instruction)
        self._generators[slot] = torch.Generator().manual_seed(seed)
        self.rings[slot].clear()

    def begin_slot(self, slot: int, spec: EpisodeSpec, env: Any, obs: dict[str, np.ndarray]) -> None:
        self.start_slot(slot, env.instruction, spec.seed)

    def act_batch(self, slots: Sequence[int], observations: Sequence[dict[str, np.ndarray]]) -> np.ndarray:
        """Actions ``[len(slots), 7]`` for the slots' current observations."""
        if any(self._current[s] is None for s in slots):
            raise RuntimeError("BatchedPolicyRunner.act_batch() on a slot before start()")
        with torch.inference_mode():
            singles = [obs_batch(o) for o in observations]  # each observation converted once
            batch = {k: torch.cat([one[k] for one in singles]) for k in singles[0]}
            language = torch.cat([self._current[s] for s in slots])
            tokens = self.policy.front.encode_step(batch, language)  # [B, M, E]
            self.encode_calls += len(slots)
            windows = []
            for i, s in enumerate(slots):
                self.rings[s].push(tokens[i])
                windows.append(self.rings[s].window())
                if self.on_window is not None:
                    self.on_window(windows[-1].clone())
            H = torch.stack(windows)
            if self.mode in SAMPLED_ACT_MODES:  # each slot draws from its own generator
                gmm = self.policy.back(H).gmm
                actions = torch.cat(
                    [
                        GMMRow(gmm, i).action(self.mode, self._generators[s])  # type: ignore[arg-type]
                        for i, s in enumerate(slots)
                    ]
                )
            else:
                actions = self.policy.back.act(H, mode=self.mode)
        return np.clip(actions.detach().cpu().numpy().astype(np.float64), -1.0, 1.0)


def GMMRow(gmm: Any, row: int) -> Any:  # noqa: N802 (reads as a constructor)
    """Row ``row`` of a batched ``GMMParams`` as a batch of one."""
    return dataclasses.replace(
        gmm, means=gmm.means[row : row + 1], stds=gmm.stds[row : row + 1], logits=gmm.logits[row : row + 1]
    )


class PolicyRunner(BatchedPolicyRunner):
    """The one-env ``Actor`` of a policy: a batched runner with one slot."""

    def __init__(
        self,
        policy: Any,
        window: int,
        mode: str = "mean",
        on_window: Callable[[torch.Tensor], None] | None = None,
    ) -> None:
        super().__init__(policy, window, mode, slots=1, on_window=on_window)

    @property
    def ring(self) -> RingWindow:
        return self.rings[0]

    def begin(self, env: Any, obs: dict[str, np.ndarray]) -> None:
        # run_episode seeds torch with the episode's seed just before: samples follow it.
        self.start(env.instruction, torch.initial_seed())

    def start(self, instruction: str, seed: int = 0) -> None:
        """Start an episode for ``instruction`` (clears the window)."""
        self.start_slot(0, instruction, seed)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self._current[0] is None:
            raise RuntimeError("PolicyRunner.act() before start()")
        return self.act_batch([0], [obs])[0]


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
    """Both cameras side by side, upright (LIBERO renders them upside down), as a GIF or an H.264 MP4 (by
    suffix)."""
    import imageio.v3 as iio

    from eval.video import VideoWriter
    from featurestore.persist import atomic_path

    path = Path(path)
    images = np.stack(
        [np.concatenate([f["agentview_rgb"][::-1], f["eye_in_hand_rgb"][::-1]], axis=1) for f in frames]
    )
    with atomic_path(path) as tmp:
        if path.suffix == ".gif":
            iio.imwrite(tmp, images, extension=".gif", duration=1000 / fps, loop=0)
        else:
            writer = VideoWriter(tmp, fps, *images.shape[1:3])
            writer.write(images)
            writer.close()
    return path


def run_episode(env: Any, actor: Actor, spec: EpisodeSpec, max_steps: int) -> EpisodeRecord:
    """Reset ``env`` to ``spec.init_index``, step ``actor`` until success or ``max_steps``; time it all."""
    start = time.perf_counter()
    np.random.seed(spec.seed % 2**32)
    torch.manual_seed(spec.seed)
    obs = env.reset(spec.init_index, seed=spec.seed % 2**32)
    success, steps = roll_out(env, actor, obs, max_steps)
    wall = time.perf_counter() - start
    log.debug("%s: %s in %d steps, %.1f s", spec.key, "success" if success else "failure", steps, wall)
    return EpisodeRecord.of(spec, steps=steps, success=bool(success), wall_s=round(wall, 3), worker=_worker())


def roll_out(env: Any, actor: Actor, obs: dict[str, np.ndarray], max_steps: int) -> tuple[bool, int]:
    """Step ``actor`` from the reset ``env``'s first observation ``obs`` until success or ``max_steps``:
    (success, steps)."""
    actor.begin(env, obs)
    success, steps = False, 0
    while steps < max_steps and not success:
        obs, success = env.step(actor.act(obs))
        steps += 1
    return bool(success), steps


class SlotActors:
    """One-env actors (scripted experts, zero actions) behind the batched interface: a fresh actor per
    episode from ``make(spec)``, each acting on its own observation."""

    def __init__(self, make: Callable[[EpisodeSpec], Actor], slots: int) -> None:
        self.make = make
        self.actors: list[Actor | None] = [None] * slots

    def begin_slot(self, slot: int, spec: EpisodeSpec, env: Any, obs: dict[str, np.ndarray]) -> None:
        self.actors[slot] = actor = self.make(spec)
        actor.begin(env, obs)

    def act_batch(self, slots: Sequence[int], observations: Sequence[dict[str, np.ndarray]]) -> np.ndarray:
        return np.stack([self.actors[s].act(o) for s, o in zip(slots, observations, strict=True)])


@dataclasses.dataclass
class _Slot:
    spec: EpisodeSpec
    max_steps: int
    env: Any
    obs: dict[str, np.ndarray]
    start: float
    steps: int = 0


def run_lockstep(
    episodes: Sequence[tuple[EpisodeSpec, int]],
    env_for: Callable[[int, EpisodeSpec], Any],
    actor: Any,
    slots: int,
) -> Iterator[EpisodeRecord]:
    """Run ``(spec, max_steps)`` episodes on ``slots`` envs stepped in lockstep: each step ``actor.act_batch``
    acts for every running slot at once; an episode that ends frees its slot for the next queued one.

    ``env_for(slot, spec)`` gives the slot's env for the episode's task. Each episode is seeded and reset as
    ``run_episode`` does, so the same episode gives the same record at any slot count (for a policy, up to
    the float rounding of a batched forward). Records are yielded as episodes end.
    """
    if slots < 1:
        raise ValueError(f"slots must be >= 1, got {slots}")
    queue = list(reversed(episodes))
    running: dict[int, _Slot] = {}

    def fill(slot: int) -> None:
        spec, max_steps = queue.pop()
        env = env_for(slot, spec)
        start = time.perf_counter()
        np.random.seed(spec.seed % 2**32)
        torch.manual_seed(spec.seed)
        obs = env.reset(spec.init_index, seed=spec.seed % 2**32)
        actor.begin_slot(slot, spec, env, obs)
        running[slot] = _Slot(spec, max_steps, env, obs, start)

    for slot in range(min(slots, len(queue))):
        fill(slot)
    while running:
        order = sorted(running)
        actions = actor.act_batch(order, [running[s].obs for s in order])
        for slot, action in zip(order, actions, strict=True):
            state = running[slot]
            state.obs, success = state.env.step(action)
            state.steps += 1
            if success or state.steps >= state.max_steps:
                wall = round(time.perf_counter() - state.start, 3)
                del running[slot]
                yield EpisodeRecord.of(
                    state.spec, steps=state.steps, success=bool(success), wall_s=wall, worker=_worker()
                )
                if queue:
                    fill(slot)


def _worker() -> str:
    return f"{os.uname().nodename}:{os.getpid()}"
