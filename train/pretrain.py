"""Multi-task behaviour-cloning pretraining of the whole trainable policy on the base tasks.

Reads a step store (``featurestore.store.FeatureStore``): either a *backbone* store (cached frozen-backbone
features ``backbone/agentview``, ``backbone/eye_in_hand``) or a *frames* store (raw ``frames/agentview``,
``frames/eye_in_hand`` uint8, for a backbone with LoRA that trains here), plus ``proprio`` and ``actions``.
Each batch gathers the windows' unique steps, runs the front on them once, and scatters the tokens into
[B, L, M, E] windows (padding rule of ``FeatureStore.window_index``); the loss is the GMM NLL of every valid
step of each window from its causal prefix (``train.loss_steps = "all"``, the default) or of its last step only
(``"last"``). The instructions' language features are computed once, except with text LoRA
(``language.lora_rank > 0``): then every batch recomputes them, with grad, for the tasks it holds.
Checkpoints are written atomically after every epoch and hold what ``--resume`` needs.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from featurestore.errors import InputError
from featurestore.store import FeatureStore
from featurestore.windows import target_steps
from train.checkpoint import load_checkpoint, save_checkpoint
from train.config import FRONT_INPUT_ARRAYS, PROPRIO_PARTS, PROPRIO_WIDTH, PolicyConfig, TrainConfig
from train.feature_shift import translate
from train.gripper_hold import GripperHold
from train.policy import NUM_TOKENS, Policy
from train.schedules import warmup_schedule

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "policy.pt"


@dataclass
class PretrainResult:
    checkpoint: Path
    epoch_losses: list[float]
    wall_s: float
    steps: int
    # the steps it trained on, held in RAM: a caller that reads them again need not reload them
    data: StepData


class StepData:
    """The base tasks' steps of a store held in RAM, and the front's inputs for any set of them."""

    def __init__(self, store: FeatureStore, task_ids: list[int], window: int) -> None:
        self.kind = next(
            (k for k, names in FRONT_INPUT_ARRAYS.items() if all(n in store.specs for n in names)), None
        )
        if self.kind is None or not {"proprio", "actions"} <= set(store.specs):
            raise InputError(
                f"store {store.url}: needs proprio, actions and {FRONT_INPUT_ARRAYS['backbone']} or {FRONT_INPUT_ARRAYS['frames']}; "
                f"has {sorted(store.specs)}"
            )
        self.store = store
        self.task_ids = list(task_ids)
        self.steps = store.steps_of(task_ids=task_ids)
        if not len(self.steps):
            raise InputError(f"store {store.url}: no committed episodes for task ids {task_ids}")
        self.windows = store.window_index(self.steps, window)  # [S, L] global rows
        episodes = store.episodes()
        self.task_of_row = torch.from_numpy(store.task_of_steps())
        names = FRONT_INPUT_ARRAYS[self.kind]
        self.agentview, self.eye_in_hand = (store.load(n) for n in names)
        self.proprio = torch.from_numpy(store.load("proprio"))
        self.actions = torch.from_numpy(store.load("actions"))
        self.hold = GripperHold(self.actions.numpy(), episodes.start, self.proprio)

    def front_inputs(self, policy: Policy, rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(agent-view, eye-in-hand) backbone features of global rows, from the cache or the live backbone."""
        av = torch.from_numpy(np.ascontiguousarray(self.agentview[rows]))
        eih = torch.from_numpy(np.ascontiguousarray(self.eye_in_hand[rows]))
        if self.kind == "frames":
            return policy.front.backbone_features(av), policy.front.backbone_features(eih)
        return av.float(), eih.float()


def window_tokens(
    policy: Policy,
    data: StepData,
    windows: np.ndarray,
    language: torch.Tensor,
    proprio_noise: float = 0.0,
    held: np.ndarray | None = None,
    image_shift_px: float = 0.0,
) -> torch.Tensor:
    """Tokens of [B, L] windows of global rows -> H [B, L, M, E], the front run once per distinct step.

    Training augmentations of the proprio input, the same for a step wherever it occurs in the batch: the
    fingers of the ``held`` rows are held at the last gripper flip (``GripperHold.held_rows``); ``proprio_noise``
    > 0 adds Gaussian noise of that many standard deviations (per dimension, the state encoder's). Of the
    vision input: ``image_shift_px`` > 0 translates each step's two spatial maps (``train.feature_shift``)."""
    rows, inverse = np.unique(windows.reshape(-1), return_inverse=True)
    av, eih = data.front_inputs(policy, rows)
    if image_shift_px > 0:
        size = policy.config.vision.image_size
        av, eih = translate(av, image_shift_px, size), translate(eih, image_shift_px, size)
    proprio = data.proprio[rows]
    if held is not None and len(held):
        proprio = data.hold.hold_fingers(rows, proprio, held)
    if proprio_noise > 0:
        encoder = policy.front.state_encoder  # its std covers the columns it reads
        proprio = proprio.float().clone()
        proprio[:, encoder.dims] += proprio_noise * encoder.std * torch.randn(len(rows), len(encoder.dims))
    tokens = policy.front.tokens(av, eih, proprio, language[data.task_of_row[rows]])
    return tokens[torch.from_numpy(inverse)].reshape(*windows.shape, NUM_TOKENS, -1)


def batch_language(
    policy: Policy, data: StepData, windows: np.ndarray, instructions: list[str]
) -> torch.Tensor:
    """Language features [T, D_lang] of the tasks present in ``windows``, from the live (LoRA) text encoder
    with grad; rows of the other tasks are zeros (``window_tokens`` never reads them)."""
    tasks = torch.unique(data.task_of_row[torch.from_numpy(np.unique(windows))])
    feats = policy.front.language_features([instructions[int(t)] for t in tasks]).float()
    return feats.new_zeros(len(instructions), feats.shape[1]).index_copy(0, tasks, feats)


class TaskLanguage:
    """Language features [T, D_lang] of a store's instructions for a batch of windows: computed once, without
    grad, while the text tower is frozen; per batch with grad (``batch_language``) while text LoRA trains."""

    def __init__(self, instructions: list[str]) -> None:
        self.instructions = instructions
        self._frozen: torch.Tensor | None = None

    def __call__(self, policy: Policy, data: StepData, windows: np.ndarray) -> torch.Tensor:
        if policy.front.language_trains:
            return batch_language(policy, data, windows, self.instructions)
        if self._frozen is None:
            with torch.no_grad():
                self._frozen = policy.front.language_features(self.instructions).float()
        return self._frozen


def epoch_order(data: StepData, config: TrainConfig, epoch: int) -> np.ndarray:
    """Positions into ``data.steps`` for one epoch: a seeded permutation (optionally truncated)."""
    rng = np.random.default_rng([config.seed, epoch])
    order = rng.permutation(len(data.steps))
    if config.max_windows_per_epoch:
        order = order[: config.max_windows_per_epoch]
    return order


def check_proprio_width(store: FeatureStore, input_dim: int) -> None:
    """Refuse a store whose proprio vector is not the one the state encoder is built for (``InputError``);
    a store without proprio is ``StepData``'s to refuse."""
    spec = store.specs.get("proprio")
    width = None if spec is None else spec.shape_tail[0]
    if width is not None and width != input_dim:
        raise InputError(
            f"store {store.url}: its proprio vector is {width} wide, the policy's state.input_dim is {input_dim}"
            f" ({' ++ '.join(PROPRIO_PARTS)} = {PROPRIO_WIDTH}); a store built before ee_pos joined the proprio"
            " vector holds 9: delete it so that it is rebuilt"
        )


def check_state_inputs(store: FeatureStore, inputs: tuple[str, ...]) -> None:
    """Refuse state inputs naming a proprio part the store's demonstrations do not have (``InputError``): its
    columns are zeros (LeRobot LIBERO data has no joint angles), which the state token would learn as real.
    The store records the parts it really holds in ``proprio_parts``."""
    held = list(store.record("proprio_parts"))
    missing = [part for part in inputs if part not in held]
    if missing:
        raise InputError(
            f"store {store.url}: its demonstrations have no {', '.join(missing)} (they hold {', '.join(held)}; "
            f"the state token's inputs are {', '.join(inputs)}): pass --state-inputs {','.join(held)}"
        )


def pretrain(
    config: PolicyConfig,
    store: FeatureStore,
    task_ids: list[int],
    out_dir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    meta: dict | None = None,
    data: StepData | None = None,
) -> PretrainResult:
    """Train ``config``'s policy on the store's ``task_ids``; checkpoints in ``out_dir/policy.pt`` every epoch.
    ``data``: those steps already loaded (a ``PretrainResult``'s, for another run on the same store)."""
    from tqdm import tqdm

    out_dir = Path(out_dir)
    ckpt_path = out_dir / CHECKPOINT_NAME
    tc = config.train
    torch.manual_seed(tc.seed)
    state: dict = {}
    if resume and ckpt_path.exists():
        policy, saved_config, state = load_checkpoint(ckpt_path)
        if _training_settings(saved_config) != _training_settings(config):
            raise InputError(f"--resume: {ckpt_path} was trained with another config; use a new --out")
        log.info("resuming from %s at epoch %d", ckpt_path, state["epoch"])
    else:
        if ckpt_path.exists():
            raise InputError(f"{ckpt_path} exists: pass --resume to continue it or choose another --out")
        policy = Policy(config)
    policy.train()
    check_proprio_width(store, config.state.input_dim)
    check_state_inputs(store, config.state.inputs)
    if data is None:
        data = StepData(store, task_ids, config.window)
    if not state:
        policy.front.state_encoder.set_normalisation(data.proprio[torch.from_numpy(data.steps)])
    language = TaskLanguage([t.instruction for t in store.tasks])
    parameters = policy.trainable_parameters()
    optimizer = torch.optim.AdamW(parameters, lr=tc.lr, weight_decay=tc.weight_decay)
    batches_per_epoch = math.ceil(len(epoch_order(data, tc, 0)) / tc.batch_size)
    scheduler = warmup_schedule(optimizer, tc.schedule, tc.warmup_steps, batches_per_epoch * tc.epochs)
    if state:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
    start_epoch = int(state.get("epoch", 0))
    epoch_losses: list[float] = list(state.get("epoch_losses", []))
    step_losses: list[float] = list(state.get("step_losses", []))
    # None for the epochs of a checkpoint saved before the rate was recorded
    epoch_lrs: list[float | None] = list(state.get("epoch_lr", [None] * len(epoch_losses)))
    wall = float(state.get("wall_s", 0.0))
    log.info(
        "pretraining %s: %d windows of %d tasks, %d trainable parameters, epochs %d..%d",
        config.name,
        len(data.steps),
        len(task_ids),
        sum(p.numel() for p in parameters),
        start_epoch + 1,
        tc.epochs,
    )
    for epoch in range(start_epoch, tc.epochs):
        # Dropout's randomness per epoch depends on (seed, epoch) only, so a resumed run matches a straight one.
        torch.manual_seed(int(np.random.SeedSequence([tc.seed, epoch]).generate_state(1)[0]))
        t0 = time.perf_counter()
        order = epoch_order(data, tc, epoch)
        total, count = 0.0, 0
        bar = tqdm(
            range(0, len(order), tc.batch_size),
            desc=f"epoch {epoch + 1}/{tc.epochs}",
            disable=None if progress else True,
        )
        for lo in bar:
            windows = data.windows[order[lo : lo + tc.batch_size]]
            held = (
                data.hold.held_rows(np.unique(windows), tc.gripper_hold_steps)
                if tc.gripper_hold_steps
                else None
            )
            language_rows = language(policy, data, windows)
            H = window_tokens(policy, data, windows, language_rows, tc.proprio_noise, held, tc.image_shift_px)
            rows, valid = target_steps(windows, tc.loss_steps)
            weights = data.hold.loss_weights(rows, tc.gripper_switch_weight, held, tc.gripper_hold_weight)
            loss = policy.back.nll(H, data.actions[rows], valid, weights)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(parameters, tc.grad_clip)
            optimizer.step()
            lr = optimizer.param_groups[0]["lr"]  # the rate this step used (before the scheduler moves it)
            scheduler.step()
            value = float(loss.detach())
            if not math.isfinite(value):
                raise RuntimeError(f"non-finite loss at epoch {epoch + 1}, batch {lo // tc.batch_size}")
            total, count = total + value * len(windows), count + len(windows)
            step_losses.append(value)
            bar.set_postfix(loss=f"{value:.3f}", lr=f"{scheduler.get_last_lr()[0]:.2e}")
        epoch_losses.append(total / count)
        epoch_lrs.append(lr)
        wall += time.perf_counter() - t0
        log.info(
            "epoch %d/%d: mean NLL %.4f (%.1f s)",
            epoch + 1,
            tc.epochs,
            epoch_losses[-1],
            time.perf_counter() - t0,
        )
        save_checkpoint(
            ckpt_path,
            policy,
            config,
            {
                **(meta or {}),
                "seed": tc.seed,
                "epoch": epoch + 1,
                "complete": epoch + 1 == tc.epochs,
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "epoch_losses": epoch_losses,
                "epoch_lr": epoch_lrs,
                "step_losses": step_losses,
                "wall_s": wall,
                "task_ids": list(task_ids),
                "task_names": [store.tasks[i].name for i in task_ids],
                "store": {"url": str(store.url), "fingerprint": store.fingerprint},
            },
            render_lod=store.record("render_lod"),
        )
        plot_losses(out_dir / "loss.png", epoch_losses, step_losses, batches_per_epoch)
    return PretrainResult(ckpt_path, epoch_losses, wall, len(step_losses), data)


def _training_settings(config: PolicyConfig) -> dict:
    """The config as a dict minus ``train.epochs`` (a resumed run may be extended) and the gate's settings
    (``train.pretrain_attempts``: they decide which run is kept, not how one trains)."""
    from featurestore.persist import to_dict

    d = to_dict(config)
    for key in ("epochs", "start_fit_min", "reseeds"):
        d["train"].pop(key)
    return d


def plot_losses(path: Path, epoch_losses: list[float], step_losses: list[float], per_epoch: int) -> None:
    """Loss curve PNG: per-batch NLL (faint) and per-epoch mean, written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from featurestore.persist import save_figure_png

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax.plot(
        np.arange(1, len(step_losses) + 1) / max(1, per_epoch), step_losses, alpha=0.3, lw=0.6, label="batch"
    )
    ax.plot(np.arange(1, len(epoch_losses) + 1), epoch_losses, "o-", label="epoch mean")
    ax.set_xlabel("epoch")
    ax.set_ylabel("GMM NLL (nats / action)")
    ax.set_title("pretraining loss")
    ax.legend()
    save_figure_png(fig, path, dpi=100)
