"""The on-disk layout of a lifelong run, read by the trainer (to resume) and by `pipeline eval`.

    RUN/run.json               settings, protocol task names, pretrain checkpoint and store it was trained from,
                               the trainable parts (``trainable``) and parameter counts, the input store
    RUN/stages/stage_KK.safetensors  that stage's decoder + head weights (``back.*``; and, for an algorithm that
                               trains the front, the front's trained weights ``front.*``), with the stage, the
                               lifelong config, the summary and the front fingerprint in its header (written
                               atomically; the stage's commit point)
    RUN/stages/stage_KK.json   human-readable stage summary (losses, IFA pairs, buffer size, wall time)

Stage indices are 0-based in code (stage k learned ``stages[k]``); reports print them 1-based.

The layout's format is versioned: ``schema_version`` in run.json and in every stage summary (the json and the
checkpoint header's copy). Version 1 (no ``schema_version``) kept an algorithm's extra loss as one list,
``epoch_ifa_loss``, whatever the algorithm; version 2 keeps each term under its name, ``epoch_extra_losses``,
but could lack the record of what trains (a run made before it); version 3 always has it. The trainer and the
tables refuse another version; ``pipeline migrate`` (``train.lifelong.migrate``) upgrades.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from featurestore.errors import InputError, version_refusal
from train.weights import load_weights

RUN_FILE = "run.json"
#: The run directory format this code writes and reads (run.json's and each stage summary's ``schema_version``).
FORMAT_VERSION = 3


@dataclass(frozen=True)
class StageInfo:
    """A finished stage."""

    index: int
    new_tasks: list[str]
    checkpoint: Path


def check_format_version(run: Path, version: int) -> None:
    """``InputError`` naming ``run`` unless ``version`` is ``FORMAT_VERSION``: an older one says to migrate."""
    kind = "lifelong run directory in format version"
    if why := version_refusal(str(run), run, kind, version, FORMAT_VERSION):
        raise InputError(why)


def stage_checkpoint_path(run: Path, index: int) -> Path:
    return Path(run) / "stages" / f"stage_{index:02d}.safetensors"


def read_stage_checkpoint(path: Path) -> dict[str, Any]:
    """A stage checkpoint's header with its weights split into ``back`` and (where stored) ``front`` state
    dicts and the lifelong ``algorithm``'s state; ``InputError`` naming the file when it is not one."""
    tensors, state = load_weights(path)
    for part in ("back", "front", "algorithm"):
        prefix = f"{part}."
        weights = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
        if weights:
            state[part] = weights
    if "back" not in state:
        raise InputError(f"{path}: stage checkpoint without decoder weights (no back.* tensors)")
    return state


def stage_summary_path(run: Path, index: int) -> Path:
    return Path(run) / "stages" / f"stage_{index:02d}.json"


class LifelongRunDir:
    """Read access to a lifelong run directory."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        run_file = self.path / RUN_FILE
        if not run_file.is_file():
            raise InputError(f"{self.path}: not a lifelong run directory (no {RUN_FILE})")
        try:
            self.meta: dict[str, Any] = json.loads(run_file.read_text())
        except json.JSONDecodeError as err:
            raise InputError(f"{run_file}: not valid JSON ({err})") from None
        for key in (
            "suite",
            "algo",
            "config",
            "stages",
            "lifelong_tasks",
            "base_tasks",
            "pretrain_checkpoint",
        ):
            if key not in self.meta:
                raise InputError(f"{run_file}: missing key {key!r}")

    @property
    def format_version(self) -> int:
        """run.json's ``schema_version``: 1 for a directory made before the format was versioned."""
        return int(self.meta.get("schema_version", 1))

    def check_format(self) -> None:
        """``InputError`` unless the directory is in the format this code reads (``FORMAT_VERSION``)."""
        check_format_version(self.path, self.format_version)

    @property
    def suite(self) -> str:
        return self.meta["suite"]

    @property
    def algo(self) -> str:
        return self.meta["algo"]

    @property
    def seed(self) -> int:
        return int(self.meta["config"]["seed"])

    @property
    def config(self) -> dict[str, Any]:
        return self.meta["config"]

    @property
    def trainable(self) -> list[str]:
        """Modules the stages trained (``front.*``, ``back.*``)."""
        if "trainable" not in self.meta:
            raise InputError(f"{self.path / RUN_FILE}: missing key 'trainable'")
        return list(self.meta["trainable"])

    @property
    def trains_front(self) -> bool:
        """True when the stages trained (part of) the front: each stage checkpoint then holds its front."""
        return any(name.startswith("front.") for name in self.trainable)

    @property
    def lifelong_tasks(self) -> list[str]:
        return list(self.meta["lifelong_tasks"])

    @property
    def base_tasks(self) -> list[str]:
        return list(self.meta["base_tasks"])

    @property
    def planned_stages(self) -> list[list[str]]:
        return [list(s) for s in self.meta["stages"]]

    @property
    def stages(self) -> list[StageInfo]:
        """Finished stages, in order (a stage is finished once its checkpoint exists)."""
        done = []
        for index, new_tasks in enumerate(self.planned_stages):
            ckpt = stage_checkpoint_path(self.path, index)
            if not ckpt.is_file():
                break
            done.append(StageInfo(index=index, new_tasks=new_tasks, checkpoint=ckpt))
        return done

    def tasks_learned_by(self, stage: int) -> list[str]:
        """Lifelong tasks learned up to and including ``stage``."""
        return [t for s in self.planned_stages[: stage + 1] for t in s]

    def stage_state(self, stage: int) -> dict[str, Any]:
        ckpt = stage_checkpoint_path(self.path, stage)
        if not ckpt.is_file():
            raise InputError(f"{self.path}: stage {stage + 1} has no checkpoint ({ckpt.name})")
        return read_stage_checkpoint(ckpt)

    def apply_stage(self, policy, stage: int) -> None:
        """Load ``stage``'s weights into a policy rebuilt from the pretrain checkpoint: its decoder + head and,
        where the stage trained the front, its front (checked against the fingerprint saved with it)."""
        from train.checkpoint import load_trained_front_state

        state = self.stage_state(stage)
        where = str(stage_checkpoint_path(self.path, stage))
        if self.trains_front and "front" not in state:
            raise InputError(f"{where}: the run trains the front, but the stage checkpoint holds no front")
        policy.back.load_state_dict(state["back"])
        if "front" in state:
            load_trained_front_state(policy.front, state["front"], where)
            if policy.front.fingerprint() != state["front_fingerprint"]:
                raise InputError(f"{where}: front fingerprint mismatch after loading the stage's front")
        policy.eval()

    def load_policy(self, stage: int):
        """The full policy after ``stage``: the pretrained front (or the stage's, where the run trains it) and
        this stage's decoder + head."""
        from train.checkpoint import load_checkpoint

        policy, _config, _meta = load_checkpoint(self.meta["pretrain_checkpoint"])
        self.apply_stage(policy, stage)
        return policy
