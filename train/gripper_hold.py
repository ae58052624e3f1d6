"""The grasp-decision augmentation of the BC loss, shared by pretraining and the lifelong stages.

The fingers' proprio shows the previous gripper command, so a policy can copy it on every step but the flips
(docs/policy.md, "The grasp decision"). For each flip in a batch a length k in 0..N is drawn; the first k
steps after the flip see the fingers held at their value at the flip (what a rollout that has not yet closed
shows), with the label unchanged, and those held steps get their own loss weight.
"""

from __future__ import annotations

import numpy as np
import torch

from train.config import proprio_columns


def gripper_switches(actions: np.ndarray, episode_starts: np.ndarray) -> np.ndarray:
    """[N] bool: the demonstrated gripper command (sign of action 6) differs from the step before's in the
    same episode."""
    closing = actions[:, 6] > 0
    flips = np.zeros(len(actions), dtype=bool)
    flips[1:] = closing[1:] != closing[:-1]
    flips[np.asarray(episode_starts, dtype=np.int64)] = False
    return flips


def last_switch_rows(flips: np.ndarray, episode_starts: np.ndarray) -> np.ndarray:
    """[N] int64: the row of the latest gripper flip at or before each row in its episode, -1 if none."""
    rows = np.arange(len(flips), dtype=np.int64)
    is_start = np.zeros(len(flips), dtype=bool)
    is_start[np.asarray(episode_starts, dtype=np.int64)] = True
    episode_start = np.maximum.accumulate(np.where(is_start, rows, 0))
    last = np.maximum.accumulate(np.where(flips, rows, -1))
    return np.where(last >= episode_start, last, -1)


class GripperHold:
    """The gripper flips of a store's steps (global rows) and the held-fingers augmentation over them.

    ``proprio`` [N, PROPRIO_WIDTH] is needed only by ``hold_fingers``."""

    def __init__(
        self, actions: np.ndarray, episode_starts: np.ndarray, proprio: torch.Tensor | None = None
    ) -> None:
        self.gripper_switch = torch.from_numpy(gripper_switches(np.asarray(actions), episode_starts))
        self.last_switch = torch.from_numpy(last_switch_rows(self.gripper_switch.numpy(), episode_starts))
        self.proprio = proprio

    def held_rows(self, rows: np.ndarray, max_steps: int) -> np.ndarray:
        """The global rows among ``rows`` whose fingers are held this batch: the first k = 0..``max_steps``
        steps after each gripper flip (one k per flip, drawn from torch's generator), the fingers of a rollout
        whose command has not yet taken effect."""
        rows_t = torch.from_numpy(np.asarray(rows))
        flip = self.last_switch[rows_t]
        after = rows_t - flip
        candidate = (flip >= 0) & (after >= 1) & (after <= max_steps)
        if not candidate.any():
            return np.zeros(0, dtype=np.int64)
        flips, which = torch.unique(flip[candidate], return_inverse=True)
        held_for = torch.randint(0, max_steps + 1, (len(flips),))
        held = after[candidate] <= held_for[which]
        return rows_t[candidate][held].numpy()

    def hold_fingers(self, rows: np.ndarray, proprio: torch.Tensor, held: np.ndarray) -> torch.Tensor:
        """``proprio`` of ``rows`` with the fingers of the ``held`` rows set to their value at the last flip."""
        if self.proprio is None:
            raise RuntimeError("GripperHold.hold_fingers() needs the steps' proprio")
        mask = torch.from_numpy(np.isin(rows, held))
        if not mask.any():
            return proprio
        flip = self.last_switch[torch.from_numpy(np.asarray(rows))[mask]]
        fingers = torch.tensor(proprio_columns("gripper_states"))
        proprio = proprio.clone()
        proprio[mask.nonzero()[:, :1], fingers] = self.proprio[flip][:, fingers].to(proprio.dtype)
        return proprio

    def loss_weights(
        self,
        rows: np.ndarray,
        switch_weight: float,
        held: np.ndarray | None = None,
        hold_weight: float = 1.0,
    ) -> torch.Tensor | None:
        """Per-target loss weights of ``rows``: ``switch_weight`` where the gripper command flips,
        ``hold_weight`` on the ``held`` rows (``held_rows``), else 1; None when all are 1."""
        rows = np.asarray(rows)
        weights = torch.ones(rows.shape)
        if switch_weight != 1.0:
            weights[self.gripper_switch[torch.from_numpy(rows)]] = switch_weight
        if held is not None and len(held) and hold_weight != 1.0:
            weights[torch.from_numpy(np.isin(rows, held))] = hold_weight
        return None if bool((weights == 1.0).all()) else weights
