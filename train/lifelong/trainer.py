"""Walk a protocol's lifelong stages: the frozen-front algorithms train the temporal decoder and GMM head on
store latents; the trainable-front ones (``sequential``, ``er``: the paper's Table 1 baselines) train every part
that pretraining trains, on windows their current front builds from an input store.

Per stage the algorithm's hooks (``train.lifelong.algorithms``) plan the steps (new task data + replay) and add
their own loss terms (IFA's, on the task pairs it selects); the trainer trains the trainable parts with BC (+
those terms; a replayed window is supervised only at the step the buffer stored), lets the algorithm end the
stage (a replay buffer takes the finished tasks' steps with probability P), and writes the stage checkpoint
atomically (it is the stage's commit point, so a killed run resumes after the last finished stage and, with
per-stage seeds, ends where an uninterrupted run ends). No step of it depends on which algorithm runs.
"""

from __future__ import annotations

import copy
import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from featurestore.errors import InputError
from featurestore.persist import to_dict, write_json_atomic
from featurestore.replay import ReplayBuffer, ReplayConfig
from featurestore.store import FeatureStore
from featurestore.windows import target_steps
from train.checkpoint import load_trained_front_state, trained_front_state
from train.lifelong.algorithms import get_algorithm
from train.lifelong.algorithms.base import Batch, LifelongAlgorithm, Stage, StagePlan, TargetHeads
from train.lifelong.batches import StageBatches
from train.lifelong.config import LifelongConfig
from train.lifelong.data import FrameLoader, FrontWindows, LatentWindows, RawFrameWindows, raw_step_bytes
from train.lifelong.rundir import (
    FORMAT_VERSION,
    RUN_FILE,
    LifelongRunDir,
    read_stage_checkpoint,
    stage_checkpoint_path,
    stage_summary_path,
)
from train.lifelong.selection import EpochSelection, StageValidator
from train.lifelong.summary import StageSummary
from train.policy import Back, Policy
from train.policy.front import is_pretrained_key
from train.schedules import warmup_schedule
from train.weights import save_weights

log = logging.getLogger(__name__)


@dataclass
class LifelongContext:
    """Everything a stage needs, resolved once."""

    store: FeatureStore
    policy: Policy
    config: LifelongConfig
    out: Path
    stage_tasks: list[list[int]]  # store task ids per stage
    task_names: list[str]  # store task id -> name
    pretrained_back: dict[str, torch.Tensor]
    frame_loader: FrameLoader | None = None
    front_windows: FrontWindows | None = None  # the trainable-front algorithms' windows
    # language features [T, D_lang] per store task id, for the state tokens of held fingers (frozen front)
    hold_language: torch.Tensor | None = None
    validator: StageValidator | None = None  # closed-loop validation for ``--keep best``


def train_lifelong(
    store: FeatureStore,
    policy: Policy,
    pretrain_checkpoint: str | Path,
    config: LifelongConfig,
    out: str | Path,
    stages: list[list[str]],
    base_tasks: list[str],
    frame_loader: FrameLoader | None = None,
    input_store: FeatureStore | None = None,
    validator: StageValidator | None = None,
) -> list[StageSummary]:
    """Run (or resume) every stage of ``stages`` (task names) and return the stage summaries.

    ``store`` is the latent store of ``policy``'s front: the run's step index, and the frozen-front algorithms'
    windows. ``input_store`` (the trainable-front algorithms only): a backbone or frames store of the same
    lifelong demonstrations, from which the trainable front builds every window. ``frame_loader``: raw frames
    of the demonstration files (``er_frozen``'s replay, and the size of a raw buffer's frames). ``validator``:
    the closed-loop rollouts that ``config.selection`` (``--keep best``) chooses each stage's epoch by.
    """
    algorithm = get_algorithm(config.algo)
    if config.selection.rule == "best" and validator is None:
        raise InputError("--keep best validates each stage in the simulator: no validator was given")
    if algorithm.replay_source == "raw" and frame_loader is None:
        raise InputError(
            f"--algo {config.algo} replays raw frames: it needs the demonstration files (--data DIR)"
        )
    for given in (store, input_store):  # a store an interrupted encode left holds only part of the demos
        if given is not None:
            given.check_complete()
    if store.fingerprint != policy.front.fingerprint():
        raise InputError(
            f"{store.url}: store was encoded by another front (fingerprint {store.fingerprint[:12]} != "
            f"checkpoint {policy.front.fingerprint()[:12]}); re-run `pipeline encode` with this checkpoint"
        )
    out = Path(out)
    stage_tasks = [[_task_id(store, n) for n in stage] for stage in stages]  # before the run file is written
    front_windows = None
    if algorithm.trains_front:
        front_windows = _front_windows(store, input_store, policy, config, [t for s in stages for t in s])
    elif input_store is not None:
        log.info(
            "--algo %s: the front is frozen, the input store %s is not read", config.algo, input_store.url
        )
    if (
        algorithm.raw_buffer
        and frame_loader is None
        and (front_windows is None or front_windows.kind != "frames")
    ):
        raise InputError(
            f"--algo {config.algo} keeps raw data in its buffer: its size is read from the demonstration files "
            "(--data DIR)"
        )
    first = store.steps_of(task_ids=[t for s in stage_tasks for t in s])[:1]
    if algorithm.raw_buffer and frame_loader is not None and len(first):
        raw_step_bytes(store, frame_loader, int(first[0]))  # a missing demo file fails now, not after stage 1
    set_trainable(policy, algorithm.trains_front)
    holds_latents = config.gripper_hold_steps > 0 and not algorithm.trains_front
    latent = LatentWindows(  # before the run file: a store without the proprio the hold needs is refused
        store, policy.config.window, latents=not algorithm.trains_front, proprio=holds_latents
    )
    hold_language = None
    if holds_latents:
        with torch.no_grad():
            hold_language = policy.front.language_features([t.instruction for t in store.tasks]).float()
    _write_run_file(
        out, config, pretrain_checkpoint, store, stages, base_tasks, policy, algorithm, input_store
    )
    names = [t.name for t in store.tasks]
    ctx = LifelongContext(
        store=store,
        policy=policy,
        config=config,
        out=out,
        stage_tasks=stage_tasks,
        task_names=names,
        pretrained_back=copy.deepcopy(policy.back.state_dict()),
        frame_loader=frame_loader,
        front_windows=front_windows,
        hold_language=hold_language,
        validator=validator,
    )
    buffer = ReplayBuffer(ReplayConfig(p=config.replay_probability, seed=config.seed), store.fingerprint)
    summaries = []
    for stage in range(len(stages)):
        ckpt = stage_checkpoint_path(out, stage)
        if ckpt.is_file():
            state = read_stage_checkpoint(ckpt)
            policy.back.load_state_dict(state["back"])
            if "front" in state:
                load_trained_front_state(policy.front, state["front"], str(ckpt))
            algorithm.load_state_dict(state.get("algorithm", {}))
            buffer = ReplayBuffer.load(_buffer_path(out, stage), store=store)
            summaries.append(StageSummary(**state["summary"]))
            log.info("stage %d/%d already finished: resumed from %s", stage + 1, len(stages), ckpt)
            continue
        summary = _train_stage(ctx, algorithm, stage, buffer, latent)
        nbytes = buffer.nbytes(
            store, window=policy.config.window, window_row_bytes=_raw_row_bytes(ctx, algorithm, buffer)
        )
        summary.buffer_steps, summary.buffer_bytes = int(nbytes["steps"]), int(nbytes["bytes"])
        buffer.save(_buffer_path(out, stage))
        _save_stage(out, stage, policy, config, summary, algorithm)
        summaries.append(summary)
    return summaries


def set_trainable(policy: Policy, trains_front: bool) -> None:
    """Frozen front (``freeze_front``, as in MLR), or what pretraining trains: every front weight but the
    pretrained encoders' (the head of the front, and LoRA adapters where the preset has them). The back's
    trainable set is left as built (its unused token embedding stays frozen)."""
    policy.freeze_front()
    if trains_front:
        for name, param in policy.front.named_parameters():
            if not is_pretrained_key(name):
                param.requires_grad_(True)


def trainable_parts(policy: Policy) -> tuple[list[str], dict[str, Any]]:
    """(names of the front / back modules with trainable parameters, parameter counts: totals and per module)."""
    modules: dict[str, dict[str, int]] = {}
    for part in ("front", "back"):
        for name, module in getattr(policy, part).named_children():
            params = list(module.parameters())
            if params:
                modules[f"{part}.{name}"] = {
                    "trainable": sum(p.numel() for p in params if p.requires_grad),
                    "total": sum(p.numel() for p in params),
                }
    trainable = sum(m["trainable"] for m in modules.values())
    total = sum(m["total"] for m in modules.values())
    names = [name for name, m in modules.items() if m["trainable"]]
    return names, {"trainable": trainable, "frozen": total - trainable, "modules": modules}


def _front_windows(
    store: FeatureStore,
    input_store: FeatureStore | None,
    policy: Policy,
    config: LifelongConfig,
    tasks: list[str],
) -> FrontWindows:
    """The trainable-front algorithms' window source, checked against the policy."""
    if input_store is None:
        raise InputError(
            f"--algo {config.algo} trains the front: it needs --input-store, a backbone store of the lifelong "
            "tasks' demos (pipeline encode --kind backbone --checkpoint CKPT --tasks ...; a frames store with a "
            "LoRA backbone)"
        )
    windows = FrontWindows(store, input_store, tasks, policy.config.window)
    backbone_frozen = bool(getattr(policy.front.backbone, "is_frozen", True))
    if windows.kind == "backbone":
        if not backbone_frozen:
            raise InputError(
                f"--input-store {input_store.url}: cached backbone features, but this policy's backbone trains "
                "(LoRA), so its features change in every step; use a frames store of the same demos"
            )
        if input_store.fingerprint != policy.front.backbone_fingerprint():
            raise InputError(
                f"--input-store {input_store.url}: encoded by another backbone (fingerprint "
                f"{input_store.fingerprint[:12]} != checkpoint {policy.front.backbone_fingerprint()[:12]}); "
                "encode it with `pipeline encode --kind backbone --checkpoint` of this checkpoint"
            )
    return windows


def _raw_row_bytes(ctx: LifelongContext, algorithm: LifelongAlgorithm, buffer: ReplayBuffer) -> int | None:
    """Per window step, what the buffer keeps: raw frames + proprio for a raw buffer (None: the store's
    latents), read from a demonstration file or, failing that, from the frames input store."""
    steps = buffer.steps()
    if not algorithm.raw_buffer or not len(steps):
        return None
    if ctx.frame_loader is not None:
        return raw_step_bytes(ctx.store, ctx.frame_loader, int(steps[0]))
    assert ctx.front_windows is not None and ctx.front_windows.kind == "frames"
    return ctx.front_windows.input_store.row_bytes(["frames/agentview", "frames/eye_in_hand", "proprio"])


def _task_id(store: FeatureStore, name: str) -> int:
    try:
        return store.task_id(name)
    except InputError:
        raise InputError(
            f"{store.url}: task {name!r} is not in the store; encode its demonstrations first"
        ) from None


def _buffer_path(out: Path, stage: int) -> Path:
    return out / "stages" / f"buffer_{stage:02d}.npz"


def _write_run_file(
    out: Path,
    config: LifelongConfig,
    pretrain_checkpoint: str | Path,
    store: FeatureStore,
    stages: list[list[str]],
    base_tasks: list[str],
    policy: Policy,
    algorithm: LifelongAlgorithm,
    input_store: FeatureStore | None,
) -> None:
    trainable, parameters = trainable_parts(policy)
    meta: dict[str, Any] = {
        "schema_version": FORMAT_VERSION,
        "suite": config.suite,
        "algo": config.algo,
        "config": to_dict(config),
        "pretrain_checkpoint": str(Path(pretrain_checkpoint).resolve()),
        "store": str(store.url),
        "store_fingerprint": store.fingerprint,
        "stages": stages,
        "lifelong_tasks": [t for s in stages for t in s],
        "base_tasks": base_tasks,
        # What the lifelong tasks train on: the store's demo counts and, per task, the demos it holds.
        "demos": store.attrs.get("demos"),
        "demo_keys": _demo_keys(store, [t for s in stages for t in s]),
        # What trains in every stage (module names) and the parameter counts.
        "trainable": trainable,
        "parameters": parameters,
        # The trainable-front algorithms' window source (None: the front is frozen, windows are store latents).
        "input_store": None
        if not algorithm.trains_front or input_store is None
        else {"url": str(input_store.url), "fingerprint": input_store.fingerprint},
    }
    run_file = out / RUN_FILE
    if run_file.is_file():
        LifelongRunDir(out).check_format()  # an older format is migrated first, not compared
        old = json.loads(run_file.read_text())
        if {k: old.get(k) for k in meta} != meta:
            changed = sorted(k for k in meta if old.get(k) != meta[k])
            raise InputError(
                f"{run_file}: this run was made with different settings ({changed}); use a new --out"
            )
        return
    write_json_atomic(run_file, meta)


def _demo_keys(store: FeatureStore, names: list[str]) -> dict[str, list[str]]:
    """Per task name, the demo keys of its committed episodes in the store (in store order)."""
    episodes = store.episodes()
    return {
        name: [str(k) for k in episodes.demo_key[episodes.task_id == store.task_id(name)]] for name in names
    }


#: Stage k of seed s seeds torch with s * STAGE_SEED_STRIDE + k: distinct for every (seed, stage) of up to this
#: many stages, and fixed, so a resumed stage draws what an uninterrupted run's would.
STAGE_SEED_STRIDE = 1_000


def _seed_stage(config: LifelongConfig, stage: int) -> np.random.Generator:
    """Seed torch (dropout) and return the stage's numpy generator (batch order) from (seed, stage) alone."""
    torch.manual_seed(config.seed * STAGE_SEED_STRIDE + stage)
    return np.random.default_rng([config.seed, stage])


def _train_stage(
    ctx: LifelongContext,
    algorithm: LifelongAlgorithm,
    stage: int,
    buffer: ReplayBuffer,
    latent: LatentWindows,
) -> StageSummary:
    started = time.perf_counter()
    store, policy = ctx.store, ctx.policy
    rng = _seed_stage(ctx.config, stage)
    new_tasks = ctx.stage_tasks[stage]
    summary = StageSummary(stage=stage, new_tasks=[ctx.task_names[t] for t in new_tasks])
    view = Stage(
        index=stage,
        new_tasks=new_tasks,
        seen_tasks=[t for s in ctx.stage_tasks[:stage] for t in s],
        store=store,
        policy=policy,
        config=ctx.config,
        buffer=buffer,
        task_names=ctx.task_names,
        pretrained_back=ctx.pretrained_back,
        summary=summary,
    )
    plan = algorithm.start_stage(view)
    summary.current_steps, summary.replay_steps = len(plan.current_steps), len(plan.replay_steps)
    summary.replay_source, summary.current_source = plan.replay_source, plan.current_source
    summary.trainable, summary.parameters = trainable_parts(policy)
    replay_windows: LatentWindows | RawFrameWindows | FrontWindows = latent
    if plan.current_source == "front" or plan.replay_source == "front":
        assert ctx.front_windows is not None and plan.current_source == plan.replay_source == "front"
        replay_windows = ctx.front_windows
    elif plan.replay_source == "raw" and len(plan.replay_steps):
        with torch.no_grad():
            language = policy.front.language_features([t.instruction for t in store.tasks])
        replay_windows = RawFrameWindows(store, policy.front, ctx.frame_loader, language)
    encoded_before = ctx.front_windows.steps_encoded if ctx.front_windows is not None else 0
    _fit(ctx, algorithm, view, plan, latent, replay_windows, rng)
    if isinstance(replay_windows, RawFrameWindows):
        summary.frames_encoded = replay_windows.frames_encoded
    if isinstance(replay_windows, FrontWindows):
        summary.frames_encoded = replay_windows.steps_encoded - encoded_before
    algorithm.end_stage(view)
    summary.wall_seconds = time.perf_counter() - started
    return summary


def _fit(
    ctx: LifelongContext,
    algorithm: LifelongAlgorithm,
    stage: Stage,
    plan: StagePlan,
    latent: LatentWindows,
    replay_windows: LatentWindows | RawFrameWindows | FrontWindows,
    rng: np.random.Generator,
) -> None:
    config, back, store, summary = ctx.config, ctx.policy.back, ctx.store, stage.summary
    parameters = ctx.policy.trainable_parameters()  # the back, and the front where the algorithm trains it
    trains_front = isinstance(replay_windows, FrontWindows)
    steps = np.concatenate([plan.current_steps, plan.replay_steps]).astype(np.int64)
    is_replay = np.concatenate(
        [np.zeros(len(plan.current_steps), bool), np.ones(len(plan.replay_steps), bool)]
    )
    if not len(steps):
        raise InputError(
            f"stage {summary.stage + 1}: no steps to train on (are its tasks encoded in the store?)"
        )
    task_of_step = _task_of_steps(store, steps)
    batches = StageBatches(
        len(plan.current_steps),
        len(plan.replay_steps),
        config.batch_size,
        config.replay_share if config.batch_mix == "fixed" else None,
        rng,
    )
    batches_per_epoch = batches.batches_per_epoch
    total = max(1, batches_per_epoch * config.epochs)
    # fused: one kernel over all parameters instead of a loop per tensor (bench/results/lifelong_steps.md)
    optimizer = torch.optim.AdamW(parameters, lr=config.lr, weight_decay=config.weight_decay, fused=True)
    warmup = max(0, min(config.warmup_steps, total // 2))
    scheduler = warmup_schedule(optimizer, "linear", warmup, total)  # the paper's linear schedule
    back.train()
    if trains_front:
        ctx.policy.front.train()  # the frozen encoders keep themselves in eval mode
    selection = EpochSelection(config.selection, config.epochs, ctx.validator, summary, algorithm.task_policy)
    progress = tqdm(
        total=total, desc=f"stage {summary.stage + 1} ({config.algo})", unit="step", leave=False, disable=None
    )
    summary.epoch_extra_losses = {name: [] for name in algorithm.loss_terms}
    for epoch in range(config.epochs):
        bc_sum, replayed, drawn = 0.0, 0, 0
        extra_sum, extra_n = dict.fromkeys(algorithm.loss_terms, 0.0), dict.fromkeys(algorithm.loss_terms, 0)
        algorithm.start_epoch(stage)
        for pick in batches.epoch():
            loaded = time.perf_counter()
            index = store.window_index(steps[pick], latent.window)  # [B, L] global steps
            replay = is_replay[pick]
            held = None  # the current windows' steps whose fingers are held this batch
            if config.gripper_hold_steps:
                held = latent.hold.held_rows(np.unique(index[~replay]), config.gripper_hold_steps)
            if trains_front:  # every window through the current front, with grad
                H = replay_windows.windows(ctx.policy, index, held)
            else:
                H = _gather(index, replay, latent, replay_windows)
                if held is not None and len(held):
                    H = latent.with_held_fingers(ctx.policy.front, index, H, held, ctx.hold_language)
            targets = bc_targets(index, replay, config.loss_steps, latent, held, config.gripper_hold_weight)
            tasks = torch.from_numpy(task_of_step[pick])
            replayed, drawn = replayed + int(replay.sum()), drawn + len(pick)
            summary.data_seconds += time.perf_counter() - loaded
            loss, latents, heads = batch_bc_loss(back, H, targets)
            bc_sum += float(loss.detach())
            batch = Batch(H, latents, heads, torch.from_numpy(replay), tasks, ctx.policy)
            for name, (term, weight) in algorithm.extra_loss(batch).items():
                if name not in extra_sum:
                    raise TypeError(f"{config.algo}: extra loss term {name!r} is not in its loss_terms")
                loss = loss + weight * term
                extra_sum[name], extra_n[name] = extra_sum[name] + float(term.detach()), extra_n[name] + 1
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            algorithm.observe(batch)
            torch.nn.utils.clip_grad_norm_(parameters, config.grad_clip, foreach=True)
            optimizer.step()
            lr = optimizer.param_groups[0]["lr"]  # the rate this step used (before the scheduler moves it)
            scheduler.step()
            summary.optimizer_steps += 1
            progress.update()
        summary.epoch_bc_loss.append(bc_sum / batches_per_epoch)
        for name, means in summary.epoch_extra_losses.items():
            means.append(extra_sum[name] / extra_n[name] if extra_n[name] else None)
        summary.epoch_lr.append(lr)
        summary.epoch_replay_share.append(replayed / drawn)
        progress.set_postfix(bc=f"{summary.epoch_bc_loss[-1]:.3f}")
        selection.after_epoch(epoch + 1, ctx.policy, summary.new_tasks)
    progress.close()
    selection.finish(ctx.policy, config.epochs)
    ctx.policy.eval()
    log.info(
        "stage %d: %d steps (%d replayed, %s), final BC %.4f%s",
        summary.stage + 1,
        len(steps),
        len(plan.replay_steps),
        plan.replay_source,
        summary.epoch_bc_loss[-1],
        "".join(
            f", {name} loss {means[-1]:.4f}"
            for name, means in summary.epoch_extra_losses.items()
            if means[-1] is not None
        ),
    )


@dataclass(frozen=True)
class BCTargets:
    """The supervised actions of one group of a batch's windows (current-task or replayed)."""

    rows: np.ndarray  # positions of the group's windows in the batch
    actions: torch.Tensor  # [n, 7] (last step) or [n, L, 7] (every step)
    valid: np.ndarray | None  # [n, L] for every-step targets
    weights: torch.Tensor | None = None  # shaped as actions without the last axis; None: all 1


def bc_targets(
    index: np.ndarray,
    replay: np.ndarray,
    loss_steps: str,
    latent: LatentWindows,
    held: np.ndarray | None = None,
    hold_weight: float = 1.0,
) -> list[BCTargets]:
    """Targets of a batch of windows ``index`` [B, L]: a current-task window per ``loss_steps``, its ``held``
    steps weighing ``hold_weight``; a replayed window only at its last step, the step the buffer stored with
    its action (the buffer is B = {(H_n, a_n)}, one action per stored step): its other steps are context, and
    their actions are never read.
    """
    groups = []
    for mask, steps, group_held in ((~replay, loss_steps, held), (replay, "last", None)):
        rows = np.flatnonzero(mask)
        if len(rows):
            target_rows, valid = target_steps(index[rows], steps)
            weights = latent.hold.loss_weights(target_rows, 1.0, group_held, hold_weight)
            groups.append(BCTargets(rows, latent.actions(target_rows), valid, weights))
    return groups


def batch_bc_loss(
    back: Back, H: torch.Tensor, targets: list[BCTargets]
) -> tuple[torch.Tensor, torch.Tensor, TargetHeads]:
    """(BC loss, step latents [B, L, E] in batch order, the head's output at the targets) from one decoder pass
    and one head pass over every target of the batch. Each window weighs one sample, as in the paper's
    expectation over D_k and B: a group's targets share its windows' weight (a current window's every-step
    targets, weighted among themselves by their loss weights), so the every-step loss does not shrink replay's
    share."""
    latents = back.step_latents(H)
    last = latents.shape[1] - 1
    inputs, actions, share, windows, steps = [], [], [], [], []
    for group in targets:
        rows = torch.from_numpy(group.rows)
        if group.actions.ndim == 2:  # the last step of each window
            z, a, w = latents[rows, -1], group.actions, group.weights
            windows.append(rows)
            steps.append(torch.full_like(rows, last))
        else:
            valid = torch.as_tensor(group.valid, dtype=torch.bool)
            z, a = latents[rows][valid], group.actions[valid]
            w = None if group.weights is None else group.weights[valid]
            windows.append(rows[:, None].expand(valid.shape)[valid])
            steps.append(torch.arange(valid.shape[1]).expand(valid.shape)[valid])
        w = torch.ones(len(a)) if w is None else w.float()
        inputs.append(z)
        actions.append(a.float())
        share.append(w * (len(rows) / w.sum()))
    gmm = back.head(torch.cat(inputs))
    nll = -gmm.log_prob(torch.cat(actions))
    loss = (nll * torch.cat(share)).sum() / sum(len(group.rows) for group in targets)
    return loss, latents, TargetHeads(gmm, torch.cat(windows), torch.cat(steps))


def _gather(
    index: np.ndarray,
    replay: np.ndarray,
    latent: LatentWindows,
    replay_windows: LatentWindows | RawFrameWindows,
) -> torch.Tensor:
    if replay_windows is latent or not replay.any():
        return latent.windows(index)
    H = torch.empty((*index.shape, *latent.store.specs["latents"].shape_tail), dtype=torch.float32)
    if (~replay).any():
        H[torch.from_numpy(~replay)] = latent.windows(index[~replay])
    H[torch.from_numpy(replay)] = replay_windows.windows(index[replay])
    return H


def _task_of_steps(store: FeatureStore, steps: np.ndarray) -> np.ndarray:
    episodes = store.episodes()
    row_of = {int(e): i for i, e in enumerate(episodes.id)}
    rows = np.array([row_of[int(e)] for e in store.episode_of(steps)], dtype=np.int64)
    return episodes.task_id[rows].astype(np.int64)


def _save_stage(
    out: Path,
    stage: int,
    policy: Policy,
    config: LifelongConfig,
    summary: StageSummary,
    algorithm: LifelongAlgorithm,
) -> None:
    """stage_KK.json, then stage_KK.safetensors (the commit point): the back's weights, the algorithm's state
    and, where the algorithm trains the front, the front's trained weights (head of the front, LoRA adapters)
    and its fingerprint."""
    write_json_atomic(stage_summary_path(out, stage), asdict(summary))
    tensors = {f"back.{k}": v for k, v in policy.back.state_dict().items()}
    tensors |= {f"algorithm.{k}": v for k, v in algorithm.state_dict().items()}
    header: dict[str, Any] = {"stage": stage, "config": to_dict(config), "summary": asdict(summary)}
    if algorithm.trains_front:
        tensors |= {f"front.{k}": v for k, v in trained_front_state(policy.front).items()}
        header["front_fingerprint"] = policy.front.fingerprint()
    # stage_KK.json is the summary: the header's readable copy would overwrite it.
    save_weights(stage_checkpoint_path(out, stage), tensors, header, readable_copy=False)
    log.info("stage %d checkpoint: %s", stage + 1, stage_checkpoint_path(out, stage))
