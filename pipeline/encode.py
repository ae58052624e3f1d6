"""The encode job: demonstrations -> a feature store, each frame through the frozen encoder exactly once.

Plan, then compute, then write:
1. the driver lists the episodes (tasks in protocol order; per task the first N demos in demo-key order, N from
   ``EncodeConfig.demos``: by default the protocol's, every base demo and 10 per lifelong task), hashes the
   source files, creates or opens the store (refusing another encoder's fingerprint or other demo counts) and
   *plans* the layout: same inputs, same offsets, so a re-run finds its episodes where it left them and skips
   the committed ones; the demos' actions and proprio are checked for NaN/inf before anything is written
   (``select_demos``, which the pretraining frames store uses too), and
   an existing store is scanned for damage (``featurestore.verify.scan``): damaged episodes are un-committed,
   so they are re-encoded like any other pending episode (``pipeline store repair`` runs exactly this);
2. dask workers (a ``LocalCluster`` of single-threaded processes by default, or the scheduler at
   ``--scheduler``) each read one episode from its HDF5 file and encode it in fixed batches of frames; with
   ``--workers`` 0 or 1 the driver does it itself (a one-process cluster would only add its start-up: the
   driver has loaded the encoder already);
3. the driver alone writes each returned episode, then commits it in the index (no two writers on a chunk).

An episode's encoding depends only on that episode (fixed batch boundaries, a fixed thread count), so a job
killed at any point and re-run yields the same bytes as an uninterrupted run.

Kinds: ``latents`` (tokens of a pretrained front: ``latents`` [N, M, E] float16, ``proprio``, ``actions`` [N, 7]
float32; the proprio lets the lifelong stages hold the fingers (``train.gripper_hold``); task language = the
language token, the IFA reference) and ``backbone`` (pretraining cache:
``backbone/agentview``, ``backbone/eye_in_hand`` float16, ``proprio`` [N, PROPRIO_WIDTH] float32 (the parts of
``train.config.PROPRIO_PARTS``), ``actions``; task language = the frozen language encoder's output).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import re
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from featurestore.episodes import EpisodeMeta, source_key
from featurestore.errors import InputError, require
from featurestore.persist import file_sha256, to_dict
from featurestore.schema import ArraySpec, TaskInfo
from featurestore.store import FeatureStore
from pipeline.cached_backbone import (
    FEATURE_ARRAYS,
    CachedEpisode,
    FeatureReader,
    describe,
    find_cached,
    open_backbone_stores,
)
from sim.render_lod import recorded_identity
from train.config import ACTION_DIM, PROPRIO_PARTS, PROPRIO_WIDTH
from train.protocols import DemoCounts

log = logging.getLogger(__name__)

KINDS = ("latents", "backbone", "frames")
IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")


@dataclass(frozen=True)
class EncoderSpec:
    """Everything a worker needs to rebuild the encoder (picklable, hashable: the worker-side cache key)."""

    kind: str
    checkpoint: str | None = None
    preset: str | None = None
    batch: int = 32
    torch_threads: int = 1
    # With ``preset``: the EfficientNet block whose map is kept (None: the preset's ``vision.feature_block``).
    feature_block: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"--kind must be one of {KINDS}, got {self.kind!r}")
        if self.kind == "latents" and not self.checkpoint:
            raise InputError("--kind latents needs --checkpoint (a pretrained policy)")
        if self.kind == "backbone" and not self.checkpoint and not self.preset:
            raise InputError("--kind backbone needs --preset or --checkpoint")
        require(self.batch >= 1, "--batch", ">= 1", self.batch)
        require(self.torch_threads >= 1, "--torch-threads", ">= 1", self.torch_threads)


@dataclass(frozen=True)
class EncodeConfig:
    """The whole job, recorded in the store's ``encode`` attribute."""

    encoder: EncoderSpec
    data: str
    store: str
    suite: str
    tasks: tuple[str, ...] = ()
    workers: int = 1
    scheduler: str | None = None
    # Demonstrations per base / lifelong task, the first N of each file (recorded in the store's ``demos``).
    demos: DemoCounts = DemoCounts()
    # Latents only: backbone stores of the same frozen backbone whose features replace running it on the frames
    # of the demos they hold (``pipeline.cached_backbone``).
    backbone_stores: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        require(self.workers >= 0, "--workers", ">= 0", self.workers)
        if self.backbone_stores and self.encoder.kind != "latents":
            raise InputError(f"--backbone-store: only for --kind latents, not --kind {self.encoder.kind}")


@dataclass(frozen=True)
class EncodeJob:
    """One episode to encode: where it is and what the store calls it."""

    episode_id: int
    source_file: str
    demo_key: str
    length: int
    language: np.ndarray  # [D_lang] frozen language feature of its task
    cached: CachedEpisode | None = None  # its backbone features in a backbone store, if one holds them


# ------------------------------------------------------------------------------------------- encoders
class StepEncoder:
    """What one kind of store holds per step, and how a demonstration episode becomes it: one subclass per
    ``--kind`` (``ENCODERS``). Every kind stores the step's proprio and action beside its own arrays."""

    kind: ClassVar[str]

    def __init__(self, spec: EncoderSpec) -> None:
        self.spec = spec

    @property
    def fingerprint(self) -> str:
        """What a store of this kind was made by: reopening it with another encoder is refused."""
        raise NotImplementedError

    def step_arrays(self) -> dict[str, ArraySpec]:
        raise NotImplementedError

    def arrays(self) -> dict[str, ArraySpec]:
        return {
            **self.step_arrays(),
            "proprio": ArraySpec((PROPRIO_WIDTH,), "float32"),
            "actions": ArraySpec((ACTION_DIM,), "float32"),
        }

    def attrs(self) -> dict[str, Any]:
        return {"kind": self.kind}

    @property
    def reference_dim(self) -> int:
        """Width of the task table's language embedding."""
        raise NotImplementedError

    def language(self, instructions: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """(the language features [T, D] an episode is encoded with, task-table references [T, reference_dim])."""
        raise NotImplementedError

    def encode_steps(
        self, obs: dict[str, np.ndarray], proprio: np.ndarray, language: np.ndarray
    ) -> dict[str, np.ndarray]:
        """One episode's observations (and its proprio rows, [T, PROPRIO_WIDTH]) -> this kind's own arrays."""
        raise NotImplementedError

    def encode(
        self, obs: dict[str, np.ndarray], actions: np.ndarray, language: np.ndarray
    ) -> dict[str, np.ndarray]:
        """One episode's observations -> the store's arrays for it."""
        proprio = np.concatenate([np.asarray(obs[k], dtype=np.float32) for k in PROPRIO_PARTS], axis=1)
        return {**self.encode_steps(obs, proprio, language), **_step_inputs(proprio, actions)}

    def check_inputs(self, proprio_parts: Sequence[str]) -> None:
        """Refuse demonstrations without what this encoder reads (before anything is written)."""

    def inspect_data(
        self, tasks: Sequence[SourceTask], selected: Sequence[Sequence[tuple[str, int]]]
    ) -> None:
        """Learn from the job's demonstrations what ``arrays`` needs (before the store is created)."""


def _step_inputs(proprio: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "actions": np.asarray(actions, dtype=np.float32),
        "proprio": np.asarray(proprio, dtype=np.float32),
    }


class FramesEncoder(StepEncoder):
    """Raw frames, no network: the input store of a LoRA backbone, which changes in every training step."""

    kind = "frames"

    def __init__(self, spec: EncoderSpec) -> None:
        super().__init__(spec)
        self.frame_shape: tuple[int, ...] = ()

    def inspect_data(
        self, tasks: Sequence[SourceTask], selected: Sequence[Sequence[tuple[str, int]]]
    ) -> None:
        """The frames' shape, from the job's first demonstration."""
        first_obs, _ = read_episode(str(tasks[0].path), selected[0][0][0])
        self.frame_shape = tuple(first_obs[IMAGE_KEYS[0]].shape[1:])

    @property
    def fingerprint(self) -> str:
        return "raw-frames"

    def step_arrays(self) -> dict[str, ArraySpec]:
        return {
            "frames/agentview": ArraySpec(self.frame_shape, "uint8"),
            "frames/eye_in_hand": ArraySpec(self.frame_shape, "uint8"),
        }

    @property
    def reference_dim(self) -> int:
        return 1

    def language(self, instructions: list[str]) -> tuple[np.ndarray, np.ndarray]:
        zeros = np.zeros((len(instructions), 1), dtype=np.float32)
        return zeros, zeros

    def encode_steps(
        self, obs: dict[str, np.ndarray], proprio: np.ndarray, language: np.ndarray
    ) -> dict[str, np.ndarray]:
        return {"frames/agentview": obs[IMAGE_KEYS[0]], "frames/eye_in_hand": obs[IMAGE_KEYS[1]]}


class _FrontEncoder(StepEncoder):
    """An encoder that runs a policy's frozen front (a checkpoint's, or a preset's freshly built one)."""

    def __init__(self, spec: EncoderSpec) -> None:
        import torch

        super().__init__(spec)
        torch.set_num_threads(spec.torch_threads)
        if spec.checkpoint:
            from train.checkpoint import load_checkpoint

            policy, self.policy_config, _ = load_checkpoint(spec.checkpoint)
        else:
            from train.config import preset
            from train.policy import Policy

            self.policy_config = preset(spec.preset)
            if spec.feature_block is not None:
                self.policy_config = dataclasses.replace(
                    self.policy_config,
                    vision=dataclasses.replace(self.policy_config.vision, feature_block=spec.feature_block),
                )
            torch.manual_seed(self.policy_config.train.seed)
            policy = Policy(self.policy_config)
        self.front = policy.front.eval()
        for p in self.front.parameters():
            p.requires_grad_(False)

    def attrs(self) -> dict[str, Any]:
        attrs: dict[str, Any] = {
            **super().attrs(),
            "policy_config": to_dict(self.policy_config),
            "backbone_feature_shape": list(self.front.backbone_feature_shape),
            "language_encoder_dim": int(self.front.language_dim),
            "window": int(self.policy_config.window),
        }
        if self.spec.checkpoint:
            attrs["checkpoint"] = {
                "path": str(self.spec.checkpoint),
                "sha256": file_sha256(self.spec.checkpoint),
            }
        return attrs

    def references(self, features: Any) -> Any:
        """The task table's language embedding from the frozen language features."""
        raise NotImplementedError

    def language(self, instructions: list[str]) -> tuple[np.ndarray, np.ndarray]:
        import torch

        with torch.no_grad():
            feats = self.front.language_features(instructions).float()
            refs = self.references(feats)
        return feats.numpy(), refs.numpy()

    def encode_steps(
        self, obs: dict[str, np.ndarray], proprio: np.ndarray, language: np.ndarray
    ) -> dict[str, np.ndarray]:
        import torch

        def features(key: str, lo: int, hi: int) -> torch.Tensor:
            return self.front.backbone_features(torch.from_numpy(np.ascontiguousarray(obs[key][lo:hi])))

        return self._encode_batches(features, proprio, language)

    def batch_arrays(self, av: Any, eih: Any, proprio: Any, language: Any) -> dict[str, np.ndarray]:
        """One batch's backbone features -> this kind's arrays."""
        raise NotImplementedError

    def _encode_batches(
        self, features: Callable[[str, int, int], Any], proprio: np.ndarray, language: np.ndarray
    ) -> dict[str, np.ndarray]:
        """``features(image_key, lo, hi)`` -> backbone features of frames lo..hi; fixed batch boundaries, so an
        episode's bytes do not depend on what else the job encodes."""
        import torch

        n = len(proprio)
        out: dict[str, list[np.ndarray]] = {}
        with torch.no_grad():
            for lo in range(0, n, self.spec.batch):
                hi = min(n, lo + self.spec.batch)
                av = features("agentview_rgb", lo, hi)
                eih = features("eye_in_hand_rgb", lo, hi)
                lang = torch.from_numpy(language).float().expand(hi - lo, -1)
                for name, value in self.batch_arrays(av, eih, torch.from_numpy(proprio[lo:hi]), lang).items():
                    out.setdefault(name, []).append(value)
        return {name: np.concatenate(values) for name, values in out.items()}


class BackboneEncoder(_FrontEncoder):
    """The frozen backbone's features of both cameras: pretraining's cache, and the trainable-front
    algorithms' input store (the front head runs on them in every step)."""

    kind = "backbone"

    @property
    def fingerprint(self) -> str:
        return self.front.backbone_fingerprint()

    def step_arrays(self) -> dict[str, ArraySpec]:
        shape = tuple(self.front.backbone_feature_shape)
        return {
            "backbone/agentview": ArraySpec(shape, "float16"),
            "backbone/eye_in_hand": ArraySpec(shape, "float16"),
        }

    @property
    def reference_dim(self) -> int:
        return int(self.front.language_dim)

    def references(self, features: Any) -> Any:
        return features

    def batch_arrays(self, av: Any, eih: Any, proprio: Any, language: Any) -> dict[str, np.ndarray]:
        return {"backbone/agentview": av.half().numpy(), "backbone/eye_in_hand": eih.half().numpy()}


class LatentEncoder(_FrontEncoder):
    """The front's M tokens per step: the lifelong stages' latent store."""

    kind = "latents"

    @property
    def fingerprint(self) -> str:
        return self.front.fingerprint()

    def step_arrays(self) -> dict[str, ArraySpec]:
        from train.policy.front import NUM_TOKENS

        return {"latents": ArraySpec((NUM_TOKENS, self.policy_config.embed_dim), "float16")}

    def attrs(self) -> dict[str, Any]:
        from train.policy.front import TOKEN_LAYOUT

        return {
            **super().attrs(),
            "E": int(self.policy_config.embed_dim),
            "M": len(TOKEN_LAYOUT),
            "token_layout": list(TOKEN_LAYOUT),
        }

    @property
    def reference_dim(self) -> int:
        return int(self.policy_config.embed_dim)

    def references(self, features: Any) -> Any:
        return self.front.language_proj(features)

    def check_inputs(self, proprio_parts: Sequence[str]) -> None:
        refuse_missing_parts(self.policy_config.state.inputs, proprio_parts, self.spec.checkpoint)

    def batch_arrays(self, av: Any, eih: Any, proprio: Any, language: Any) -> dict[str, np.ndarray]:
        return {"latents": self.front.tokens(av, eih, proprio, language).half().numpy()}

    def encode_cached(self, cached: Mapping[str, np.ndarray], language: np.ndarray) -> dict[str, np.ndarray]:
        """One episode's latents from its cached backbone features (``pipeline.cached_backbone``)."""
        import torch

        names = dict(zip(IMAGE_KEYS, FEATURE_ARRAYS, strict=True))

        def features(key: str, lo: int, hi: int) -> torch.Tensor:
            return torch.from_numpy(np.asarray(cached[names[key]][lo:hi], dtype=np.float32))

        latents = self._encode_batches(features, cached["proprio"], language)
        return {**latents, **_step_inputs(cached["proprio"], cached["actions"])}


ENCODERS: dict[str, type[StepEncoder]] = {e.kind: e for e in (LatentEncoder, BackboneEncoder, FramesEncoder)}


def make_encoder(spec: EncoderSpec) -> StepEncoder:
    return ENCODERS[spec.kind](spec)


_WORKER_ENCODERS: dict[EncoderSpec, StepEncoder] = {}


def encode_episode(spec: EncoderSpec, job: EncodeJob) -> tuple[int, dict[str, np.ndarray]]:
    """Worker task: read one episode and encode it (the encoder is built once per process)."""
    if spec not in _WORKER_ENCODERS:
        _WORKER_ENCODERS[spec] = make_encoder(spec)
    encoder = _WORKER_ENCODERS[spec]
    obs, actions = read_episode(job.source_file, job.demo_key)
    if len(actions) != job.length:
        raise InputError(f"{job.source_file}:{job.demo_key}: {len(actions)} steps, planned {job.length}")
    return job.episode_id, encoder.encode(obs, actions, job.language)


# ------------------------------------------------------------------------------------------- demo files
def read_episode(path: str, demo_key: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The observation arrays the encoder needs and the actions of one demo (via ``pipeline.demos``)."""
    from pipeline.demos import open_demo_file

    demo = open_demo_file(path).demo(demo_key, obs_keys=(*IMAGE_KEYS, *PROPRIO_PARTS))
    obs = {k: np.asarray(demo.obs[k]) for k in (*IMAGE_KEYS, *PROPRIO_PARTS)}
    return obs, np.asarray(demo.actions)


def _natural_key(key: str) -> tuple:
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", key))


@dataclass(frozen=True)
class SourceTask:
    """A task of the job: its table row and demo file."""

    info: TaskInfo
    path: Path


def render_lod_of(tasks: Sequence[SourceTask]) -> str:
    """The one render LOD the tasks' demo files were made at; a mix is refused, naming a file of each."""
    from pipeline.demos.sources import open_demo_file

    lods: dict[str, Path] = {}
    for task in tasks:
        lods.setdefault(open_demo_file(task.path).render_lod, task.path)
    if len(lods) > 1:
        raise InputError(
            "demo files rendered at different levels of detail: "
            + ", ".join(f"{lod} ({path})" for lod, path in lods.items())
            + "; regenerate them with one --render-lod"
        )
    return next(iter(lods), "full")


def check_render_lod(store: FeatureStore, lod: str) -> None:
    """Record ``lod`` in a new store's attributes; refuse to add data of another LOD to an existing one (its
    record read as every recorded LOD is, ``recorded_identity``)."""
    recorded = store.attrs.get("render_lod")
    if recorded is None:  # a new store (or one whose creation was stopped before its records were written)
        store.set_attrs({"render_lod": lod})
    elif recorded_identity(recorded) != lod:
        raise InputError(f"{store.url}: holds frames rendered at LOD {recorded!r}, these demos at {lod!r}")


def demo_format_of(tasks: Sequence[SourceTask]) -> dict[str, Any]:
    """The one ``source_record`` of the tasks' demo sources (format, real proprio parts, frame orientation);
    HDF5 and LeRobot sources mixed in one job are refused, naming a source of each."""
    from pipeline.demos.sources import source_record

    records: dict[str, tuple[dict[str, Any], Path]] = {}
    for task in tasks:
        record = source_record(task.path)
        records.setdefault(json.dumps(record, sort_keys=True), (record, task.path))
    if len(records) > 1:
        raise InputError(
            "demonstrations of different formats in one job: "
            + "; ".join(f"{_describe_format(r)} ({path})" for r, path in records.values())
            + "; a store holds one kind (LeRobot LIBERO has no joint angles): encode them into separate stores"
        )
    return next(iter(records.values()))[0] if records else source_record("")


def _describe_format(record: Mapping[str, Any]) -> str:
    extra = f", frames assumed {record['orientation']}" if "orientation" in record else ""
    return f"{record['format']} (proprio parts {', '.join(record['proprio_parts'])}{extra})"


def check_demo_format(store: FeatureStore, record: Mapping[str, Any]) -> None:
    """Record the demonstrations' format in a new store (attributes ``demo_format`` and ``proprio_parts``, sealed
    by the store's attribute digests); refuse to add demonstrations of another format (HDF5 and LeRobot mixed,
    or LeRobot frames read under another orientation) to an existing one."""
    fmt = {k: v for k, v in record.items() if k != "proprio_parts"}
    recorded = store.attrs.get("demo_format")
    if recorded is None:  # a new store (or one whose creation was stopped before its records were written)
        store.set_attrs({"demo_format": fmt, "proprio_parts": list(record["proprio_parts"])})
        return
    held = store.record("proprio_parts")
    if recorded != fmt or list(held) != list(record["proprio_parts"]):
        raise InputError(
            f"--store {store.url}: holds {_describe_format({**recorded, 'proprio_parts': held})} demonstrations, "
            f"these are {_describe_format(record)}; HDF5 and LeRobot sources are not mixed in one store: use a "
            "new --store"
        )


def refuse_missing_parts(inputs: Sequence[str], held: Sequence[str], checkpoint: str | None) -> None:
    """Refuse to encode latents with a front whose state token reads proprio parts the demonstrations lack
    (their columns are zeros): ``InputError`` naming the parts and the option that pretrains without them."""
    missing = [p for p in inputs if p not in held]
    if missing:
        raise InputError(
            f"--checkpoint {checkpoint}: its state token reads {', '.join(missing)}, which these demonstrations "
            f"do not have (they hold {', '.join(held)}); pretrain it with --state-inputs {','.join(held)}"
        )


def _refuse_unknown_tasks(suite: str, found: dict[str, Path]) -> None:
    """``InputError`` naming the demo files of ``DIR/<suite>/`` whose task the suite does not have (a misnamed
    file, or one of another suite), which would otherwise be left out without a word."""
    from pipeline.demos.schema import DEMO_FILE_SUFFIX
    from sim.envs import suite_tasks

    known = [t.name for t in suite_tasks(suite)]
    unknown = [(name, path) for name, path in found.items() if name not in known]
    if not unknown:
        return
    name, path = unknown[0]
    others = f" (and {', '.join(p.name for _, p in unknown[1:])})" if len(unknown) > 1 else ""
    shown = ", ".join(known[:10]) + (f", ... ({len(known)} in all)" if len(known) > 10 else "")
    raise InputError(
        f"{path}{others}: {suite} has no task {name!r}; its tasks are {shown}. Rename the file to "
        f"<task>{DEMO_FILE_SUFFIX} or move it out of {path.parent}"
    )


def resolve_tasks(data_dir: str, suite: str, wanted: Sequence[str]) -> list[SourceTask]:
    """Tasks of protocol ``suite`` that have demo files under ``data_dir``, in protocol order (base first).

    ``wanted`` narrows them by task name or by position in the protocol (``0``.. base, then lifelong).
    """
    from pipeline.demos import DemoFormatError, find_demo_files, open_demo_file
    from train.protocols import get_protocol, task_name

    protocol = get_protocol(suite)
    refs = [(ref, "base") for ref in protocol.base] + [(ref, "lifelong") for ref in protocol.lifelong]
    files: dict[str, dict[str, Path]] = {}
    for s in protocol.suites:
        try:
            files[s] = {name: Path(p) for name, p in find_demo_files(data_dir, s).items()}
        except DemoFormatError:  # a malformed LeRobot dataset: its error names the file or feature
            raise
        except (FileNotFoundError, InputError):  # no demos of this suite
            continue
    for s, found in files.items():
        _refuse_unknown_tasks(s, found)
    if not any(files.values()):
        raise InputError(f"--data {data_dir}: no demo files for suite(s) {list(protocol.suites)}")
    named = [(task_name(ref), ref, split) for ref, split in refs]
    if wanted:
        names = {n for n, _, _ in named}
        picked = set()
        for w in wanted:
            if w.isdigit() and int(w) < len(named):
                picked.add(named[int(w)][0])
            elif w in names:
                picked.add(w)
            else:
                raise InputError(
                    f"--tasks: {w!r} is neither a task of {suite} nor a position 0..{len(named) - 1}"
                )
        named = [t for t in named if t[0] in picked]
    tasks = []
    for name, ref, split in named:
        path = files.get(ref.suite, {}).get(name)
        if path is None:
            if wanted:
                raise InputError(f"--data {data_dir}: no demo file for task {name!r} ({ref.suite})")
            log.warning("no demo file for %s task %s; skipped", ref.suite, name)
            continue
        instruction = open_demo_file(path).instruction
        tasks.append(SourceTask(TaskInfo(name, ref.suite, instruction, split), path))
    return tasks


def demo_lengths(path: Path) -> list[tuple[str, int]]:
    """(demo key, length) of each demo of a file, in natural key order."""
    from pipeline.demos import open_demo_file

    lengths = dict(open_demo_file(path).lengths)
    return [(k, int(lengths[k])) for k in sorted(lengths, key=_natural_key)]


def check_finite_inputs(tasks: Sequence[SourceTask], selected: Sequence[Sequence[tuple[str, int]]]) -> None:
    """Refuse (``DemoFormatError`` naming file, demo and key) selected demos whose actions or proprio hold NaN
    or inf: the float inputs that enter a store, checked before anything is written."""
    from pipeline.demos import open_demo_file

    datasets = ("actions", *(f"obs/{k}" for k in PROPRIO_PARTS))
    for task, keys in zip(tasks, selected, strict=True):
        open_demo_file(task.path).check_finite([key for key, _ in keys], datasets)


def select_demos(
    tasks: Sequence[SourceTask], demos: DemoCounts, check_values: bool = True
) -> list[list[tuple[str, int]]]:
    """Per task, (demo key, length) of the demos used: the first ``demos.of(split)`` in natural key order.

    A file holding fewer demos than asked is an InputError naming the option; with ``check_values``, a selected
    demo whose actions or proprio hold NaN/inf is a ``DemoFormatError`` naming file, demo and key
    (``check_finite_inputs``): every store builder selects its demos here before writing anything.
    """
    selected = []
    for task in tasks:
        keys = demo_lengths(task.path)
        n = demos.of(task.info.split)
        if n is not None and len(keys) < n:
            raise InputError(
                f"--demos-{task.info.split} {n}: {task.path} holds only {len(keys)} demonstrations of task "
                f"{task.info.name!r}"
            )
        selected.append(keys if n is None else keys[:n])
    if check_values:
        check_finite_inputs(tasks, selected)
    return selected


def _count(n: int | None) -> str:
    return "all" if n is None else str(n)


def check_demos(
    store: FeatureStore,
    demos: DemoCounts,
    tasks: Sequence[SourceTask],
    selected: Sequence[Sequence[tuple[str, int]]],
) -> None:
    """Refuse (before writing anything) to add demos selected with other counts than the store's (its ``demos``
    attribute, absent only in a new store), or other demos: a task it holds must hold exactly the demos this job
    selects, from the same files.
    """
    recorded = store.attrs.get("demos")
    if recorded is not None and recorded != to_dict(demos):
        raise InputError(
            f"--store {store.url}: holds {_count(recorded['base'])} / {_count(recorded['lifelong'])} "
            f"demonstrations per base / lifelong task, this job selects {_count(demos.base)} / "
            f"{_count(demos.lifelong)} (--demos-base / --demos-lifelong); use the same counts or a new store"
        )
    names = {t.name: i for i, t in enumerate(store.tasks)}
    episodes = store.episodes(committed_only=False)
    for task, keys in zip(tasks, selected, strict=True):
        if task.info.name not in names:
            continue
        mine = episodes.task_id == names[task.info.name]
        sources = zip(episodes.source_file[mine], episodes.demo_key[mine], strict=True)
        held = {source_key(f, k) for f, k in sources}
        wanted = {source_key(str(task.path), key) for key, _ in keys}
        if held and held != wanted:
            other = sorted({f for f, _ in held} - {f for f, _ in wanted})
            raise InputError(
                f"--store {store.url}: holds {len(held)} demonstrations of task {task.info.name!r}"
                + (f" from {', '.join(other)}" if other else "")
                + f", --demos-{task.info.split} {_count(demos.of(task.info.split))} selects {len(wanted)} of "
                f"{task.path}; use the same count and files or a new store"
            )


# ------------------------------------------------------------------------------------------- the job
def prepare_store(
    config: EncodeConfig,
    encoder: StepEncoder,
    tasks: Sequence[SourceTask],
    selected: Sequence[Sequence[tuple[str, int]]] | None = None,
) -> tuple[FeatureStore, list[EncodeJob]]:
    """Create/open the store, record sources, tasks and demo counts, un-commit damaged episodes, plan every
    episode; returns the pending jobs. Bad demo counts are refused before anything is written."""
    from pipeline.demos.sources import source_sha256

    fingerprint = encoder.fingerprint
    record = demo_format_of(tasks)
    encoder.check_inputs(record["proprio_parts"])
    if selected is None:
        selected = select_demos(tasks, config.demos, check_values=False)
    encoder.inspect_data(tasks, selected)
    if FeatureStore.exists(config.store):
        store = FeatureStore.open(config.store, mode="a", fingerprint=fingerprint)
        if store.specs != encoder.arrays():
            raise InputError(
                f"--store {config.store}: holds arrays {store.specs}, this job writes {encoder.arrays()} (a store "
                "of an older layout, or of another kind); delete it to re-encode"
            )
        check_demo_format(store, record)
        check_demos(store, config.demos, tasks, selected)
        recorded = tuple(store.attrs.get("encode", {}).get("backbone_stores", ()))
        if recorded != config.backbone_stores:  # cached features are float16: the latents differ slightly
            raise InputError(
                f"--store {config.store}: encoded with --backbone-store {list(recorded) or 'none'}, this job "
                f"with {list(config.backbone_stores) or 'none'}; pass the same, or delete the store to re-encode"
            )
    else:
        store = FeatureStore.create(
            config.store,
            encoder.arrays(),
            {**encoder.attrs(), "encode": _encode_attrs(config)},
            fingerprint=fingerprint,
            language_dim=encoder.reference_dim,
        )
        check_demo_format(store, record)
    store.add_sources({str(t.path): source_sha256(t.path) for t in tasks})
    check_render_lod(store, render_lod_of(tasks))
    store.set_attrs({"demos": to_dict(config.demos)})
    invalidate_damaged(store)
    feats, refs = encoder.language([t.info.instruction for t in tasks])
    metas, languages = [], []
    for task, keys, feat, ref in zip(tasks, selected, feats, refs, strict=True):
        task_id = store.add_task(task.info, ref)
        for key, length in keys:
            metas.append(EpisodeMeta(task_id, length, str(task.path), key, success=True))
            languages.append(feat)
    ids = store.plan(metas)
    committed = store.committed
    jobs = [
        EncodeJob(int(i), m.source_file, m.demo_key, m.length, lang)
        for i, m, lang in zip(ids, metas, languages, strict=True)
        if not committed[i]
    ]
    log.info("store %s: %d episodes planned, %d to encode", config.store, len(metas), len(jobs))
    return store, jobs


def invalidate_damaged(store: FeatureStore) -> list[int]:
    """Scan an open store for damaged committed episodes and un-commit them (so that they are encoded again);
    returns their ids."""
    from featurestore.verify import scan

    found = scan(store)
    for d in found.damage:
        log.warning("%s: %s: array %r %s", store.url, store.describe(d.episode_id), d.array, d.reason)
    ids = store.invalidate(found.episode_ids)
    if ids:
        log.warning("%s: %d damaged episode(s) will be re-encoded: ids %s", store.url, len(ids), ids)
    return ids


def config_of_store(store: FeatureStore, workers: int = 0, scheduler: str | None = None) -> EncodeConfig:
    """The ``EncodeConfig`` that made ``store`` (its ``encode`` attribute), run with ``workers``/``scheduler``;
    an ``InputError`` for a store that ``pipeline encode`` did not make."""
    from featurestore.persist import from_dict

    recorded = store.attrs.get("encode")
    if not isinstance(recorded, dict):
        raise InputError(f"{store.url}: not made by `pipeline encode` (no 'encode' attribute)")
    return from_dict(
        EncodeConfig,
        {**recorded, "store": store.url, "workers": workers, "scheduler": scheduler},
        where=f"{store.url} attribute 'encode'",
    )


def _encode_attrs(config: EncodeConfig) -> dict[str, Any]:
    d = to_dict(config)
    for key in ("store", "workers", "scheduler"):  # where and how it ran: does not change the bytes
        d.pop(key)
    return d


def finished_store(config: EncodeConfig) -> FeatureStore | None:
    """The store of ``config`` opened read-only where the job has nothing left to do: made by the same
    encoder, every planned episode committed and intact, each task's demo file recorded with its current hash,
    the same demo counts; else None (``run_encode`` has work). Several processes can then train from one store
    (one pretraining per seed) without any of them opening it for writing."""
    from featurestore.verify import scan
    from pipeline.demos.sources import source_sha256

    if not FeatureStore.exists(config.store):
        return None
    store = FeatureStore.open(config.store, fingerprint=make_encoder(config.encoder).fingerprint)
    if not store.complete or store.attrs.get("demos") != to_dict(config.demos):
        return None
    tasks = resolve_tasks(config.data, config.suite, config.tasks)
    held = {t.name for t in store.tasks}
    if any(t.info.name not in held or store.sources.get(str(t.path)) != source_sha256(t.path) for t in tasks):
        return None
    return None if scan(store).damage else store


def run_encode(config: EncodeConfig, tasks: Sequence[SourceTask] | None = None) -> FeatureStore:
    """Run the whole job (resumable); returns the finished store."""
    from tqdm import tqdm

    tasks = list(tasks) if tasks is not None else resolve_tasks(config.data, config.suite, config.tasks)
    if not tasks:
        raise InputError(f"--data {config.data}: no tasks to encode")
    selected = select_demos(tasks, config.demos)  # refuses NaN/inf inputs before anything is written
    driver_encoder = make_encoder(config.encoder)
    _WORKER_ENCODERS[config.encoder] = driver_encoder
    # checked before the store is created: a refused --backbone-store leaves nothing behind
    backbone_stores: list[FeatureStore] = []
    if config.backbone_stores:  # latents only (EncodeConfig)
        assert isinstance(driver_encoder, LatentEncoder)
        front = driver_encoder.front
        backbone_stores = open_backbone_stores(
            config.backbone_stores, front.backbone_fingerprint(), front.backbone_feature_shape
        )
    store, jobs = prepare_store(config, driver_encoder, tasks, selected)
    jobs, reader = _attach_cached(config.store, backbone_stores, store, jobs)
    total = sum(j.length for j in jobs)
    first_done, steps_after_first = None, 0
    results = _results(config, jobs, driver_encoder, reader)
    with (
        tqdm(total=total, unit="step", desc="encode", disable=None if jobs else True) as bar,
        contextlib.closing(results),
    ):
        for episode_id, data in results:  # closed on any exception: the cluster stops before it propagates
            store.write_episode(episode_id, data)
            bar.update(len(data["actions"]))
            if first_done is None:
                first_done = time.perf_counter()
            else:
                steps_after_first += len(data["actions"])
    if first_done is not None and steps_after_first:
        seconds = time.perf_counter() - first_done
        log.info(
            "steady state: %d steps in %.2f s after the first episode, %.1f frames/s",
            steps_after_first,
            seconds,
            2 * steps_after_first / seconds,
        )
    if not store.complete:
        raise RuntimeError(f"{config.store}: encode finished with uncommitted episodes")
    log.info("store %s complete: %d episodes, %d steps", config.store, len(store.episodes()), store.n_steps)
    return store


def _attach_cached(
    url: str, backbone_stores: list[FeatureStore], store: FeatureStore, jobs: list[EncodeJob]
) -> tuple[list[EncodeJob], FeatureReader]:
    """The jobs, each pointed at its cached backbone features where one of ``backbone_stores`` holds them."""
    if not backbone_stores:
        return jobs, FeatureReader([])
    cached = find_cached(
        backbone_stores, store.sources, [(j.source_file, j.demo_key, j.length) for j in jobs]
    )
    log.info("store %s: %s", url, describe(cached))
    jobs = [dataclasses.replace(j, cached=c) for j, c in zip(jobs, cached, strict=True)]
    return jobs, FeatureReader(backbone_stores)


def _results(
    config: EncodeConfig, jobs: list[EncodeJob], encoder: StepEncoder, reader: FeatureReader
) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """Encoded episodes as they finish: those with cached features in the driver (only the head runs), then
    the rest in the driver (``workers`` 0 or 1) or on a dask cluster."""
    for job in jobs:
        if job.cached is not None:  # only latents jobs have cached features (EncodeConfig)
            assert isinstance(encoder, LatentEncoder)
            yield job.episode_id, encoder.encode_cached(reader.read(job.cached), job.language)
    jobs = [job for job in jobs if job.cached is None]
    if not jobs:
        return
    if config.workers <= 1 and config.scheduler is None:
        for job in jobs:
            yield encode_episode(config.encoder, job)
        return
    with _client(config) as client:
        yield from _dask_results(client, config.encoder, jobs, in_flight=2 * max(1, config.workers) + 1)


@contextlib.contextmanager
def _client(config: EncodeConfig) -> Iterator[Any]:
    from distributed import Client, LocalCluster

    from featurestore.dask_workers import run_on_every_worker
    from featurestore.processes import die_with_parent

    for name in ("distributed", "bokeh", "tornado"):  # cluster chatter stays out of the job's log
        logging.getLogger(name).setLevel(max(logging.WARNING, logging.getLogger(name).getEffectiveLevel()))
    if config.scheduler:
        with Client(config.scheduler) as client:
            yield client
        return
    cluster_kwargs = dict(
        n_workers=config.workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=logging.WARNING,
    )
    with LocalCluster(**cluster_kwargs) as cluster, Client(cluster) as client:
        # the worker processes die with this one, even if it is SIGKILLed (featurestore.processes); a worker
        # that the nanny restarts too
        run_on_every_worker(client, die_with_parent)
        yield client


def _dask_results(
    client: Any, spec: EncoderSpec, jobs: list[EncodeJob], in_flight: int
) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """Submit jobs with at most ``in_flight`` results pending, yield each as it completes."""
    from distributed import as_completed

    pending = iter(jobs)
    first = [client.submit(encode_episode, spec, job, pure=False) for job in _take(pending, in_flight)]
    queue = as_completed(first)
    for future in queue:
        yield future.result()
        future.release()
        for job in _take(pending, 1):
            queue.add(client.submit(encode_episode, spec, job, pure=False))


def _take(it: Iterator[EncodeJob], n: int) -> list[EncodeJob]:
    out = []
    for _ in range(n):
        try:
            out.append(next(it))
        except StopIteration:
            break
    return out


def default_workers() -> int:
    """One single-threaded worker process per core."""
    return max(1, len(os.sched_getaffinity(0)))
