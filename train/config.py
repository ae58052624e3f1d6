"""Policy configuration: nested dataclasses and the named presets (`cpu`, `paper`, `tiny`).

Every checkpoint and store records the full config via ``featurestore.persist.to_dict``; rebuild it with
``policy_config_from_dict``. ``PRESETS[name]`` returns a shared object: copy it (``dataclasses.replace`` or
``copy.deepcopy``) before changing fields.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

from featurestore.errors import InputError
from featurestore.persist import from_dict

BACKBONES = ("efficientnet_lite0", "clip")
LANGUAGE_ENCODERS = ("minilm", "clip")
ORIENTATIONS = ("flip_vertical", "rotate_180", "none")
Schedule = Literal["linear", "cosine", "constant"]
SCHEDULES: tuple[str, ...] = get_args(Schedule)
# Which steps of a window the BC loss covers; one type for pretraining and the lifelong stages.
LossSteps = Literal["last", "all"]
LOSS_STEPS: tuple[str, ...] = get_args(LossSteps)


@dataclass(frozen=True)
class VisionConfig:
    """Image backbone (frozen, cacheable) and the trainable pooling head of the front."""

    backbone: str = "efficientnet_lite0"  # image backbone: efficientnet_lite0 or clip (BACKBONES)
    #: CLIP only: local directory or hub id (resolved offline) holding a CLIPModel/CLIPVisionModel.
    clip_model: str | None = None
    #: EfficientNet only: square input side the 128x128 frames are resized to.
    image_size: int = 128
    #: How a stored frame is turned upright before the backbone (LIBERO files store frames upside down).
    orientation: str = "flip_vertical"
    #: EfficientNet only: index of the last MBConv block kept, whose spatial map the front pools (0..15; 16 keeps
    #: the 1280-channel conv head; cpu preset: 10, 8x8 at 128 px; 4 gives 16x16).
    feature_block: int = 10
    #: Spatial-softmax keypoints learned over the backbone feature map (EfficientNet path).
    keypoints: int = 32
    #: CLIP only: LoRA on the vision tower (rank 0 = none, tower frozen).
    lora_rank: int = 8
    lora_alpha: int = 16  # CLIP only: the vision LoRA's scale numerator (its updates scale by alpha / rank)
    lora_dropout: float = 0.0  # CLIP only: dropout on the vision LoRA's input
    lora_targets: tuple[str, ...] = ("q_proj", "v_proj")  # CLIP only: the vision tower's modules given LoRA

    @property
    def frozen(self) -> bool:
        """The backbone never trains (EfficientNet, or CLIP without LoRA): its features can be cached."""
        return self.backbone == "efficientnet_lite0" or self.lora_rank == 0


@dataclass(frozen=True)
class LanguageConfig:
    """Sentence encoder (frozen, or CLIP text with LoRA); its output is projected to E by the front head."""

    encoder: str = "minilm"  # sentence encoder: minilm or clip (LANGUAGE_ENCODERS)
    #: Local directory of the model; None = the packaged all-MiniLM-L6-v2 (minilm) / ``clip_model`` (clip).
    model_path: str | None = None
    max_length: int = 77  # tokens per instruction at most
    #: A tokenizer with fewer entries is refused (offline hub loads can silently give a 2-token vocab).
    min_vocab_size: int = 1000
    #: CLIP only: LoRA rank on the text tower, trained in pretraining and frozen after (paper preset: 8; 0 =
    #: none, the tower frozen: the ablation).
    lora_rank: int = 0
    lora_alpha: int = 16  # CLIP only: the text LoRA's scale numerator (its updates scale by alpha / rank)
    lora_dropout: float = 0.0  # CLIP only: dropout on the text LoRA's input
    lora_targets: tuple[str, ...] = ("q_proj", "v_proj")  # CLIP only: the text tower's modules given LoRA


#: How a policy turns its action mixture into an action (``Back.act``, ``pipeline eval --mode``).
ACT_MODES = ("mean", "sample", "mode_sample", "gripper_vote")
#: The modes that draw from a generator (the others are a function of the mixture alone).
SAMPLED_ACT_MODES = ("sample", "mode_sample")

#: The proprio vector every store and rollout carries, in order, and the width of each part. ee_pos (the
#: gripper's position in the world frame) came last: a store 9 columns wide holds the first two parts, which
#: pretraining refuses (``train.pretrain.check_proprio_width``) and no migration can complete.
PROPRIO_PARTS = {"joint_states": 7, "gripper_states": 2, "ee_pos": 3}
PROPRIO_WIDTH = sum(PROPRIO_PARTS.values())
#: LIBERO's action: the OSC_POSE end-effector delta (3 position + 3 axis-angle) and the gripper command.
ACTION_DIM = 7
#: The front's per-camera inputs (agent view, eye in hand) in a store of each kind that feeds it.
FRONT_INPUT_ARRAYS = {
    "backbone": ("backbone/agentview", "backbone/eye_in_hand"),
    "frames": ("frames/agentview", "frames/eye_in_hand"),
}
#: The state token's default parts (fingerprints omit ``inputs`` when it is this: ``Front.fingerprint``).
JOINTS_AND_GRIPPER = ("joint_states", "gripper_states")


def proprio_columns(part: str) -> range:
    """Columns of one ``PROPRIO_PARTS`` part in the proprio vector."""
    names = list(PROPRIO_PARTS)
    start = sum(PROPRIO_PARTS[n] for n in names[: names.index(part)])
    return range(start, start + PROPRIO_PARTS[part])


@dataclass(frozen=True)
class StateConfig:
    """2-layer MLP over the ``inputs`` parts of the proprio vector (``PROPRIO_PARTS``)."""

    input_dim: int = PROPRIO_WIDTH  # width of the proprio vector trained on (9 in stores without ee_pos)
    hidden: int = 128  # width of the state MLP's hidden layer
    #: Which parts feed the state token, of joint_states, gripper_states, ee_pos. ("gripper_states",) leaves the arm's joint angles out, which say where
    #: along a scripted trajectory the arm is, so that the policy has to find the object in its frames; ee_pos
    #: gives the gripper's height directly (the joints encode it only through the arm's kinematics).
    inputs: tuple[str, ...] = JOINTS_AND_GRIPPER

    def dims(self) -> list[int]:
        """Indices of the ``inputs`` parts in the proprio vector."""
        return [d for name in PROPRIO_PARTS if name in self.inputs for d in proprio_columns(name)]


@dataclass(frozen=True)
class FilmConfig:
    """FiLM (1 + gamma) * x + beta; gamma and beta from 2-layer GELU MLPs of the language feature."""

    hidden: int = 128  # width of the gamma and beta MLPs' hidden layer


@dataclass(frozen=True)
class DecoderConfig:
    """GPT-2 temporal decoder over the L*M flattened tokens."""

    layers: int = 4  # transformer blocks
    heads: int = 4  # attention heads per block
    dropout: float = 0.15  # dropout in the blocks
    #: Width of each block's MLP as a multiple of E (GPT-2 uses 4).
    mlp_ratio: int = 4


@dataclass(frozen=True)
class HeadConfig:
    """Gaussian-mixture action head read from the global latent g."""

    modes: int = 5  # Gaussian components of the mixture
    hidden: tuple[int, ...] = (1024, 1024)  # widths of the head MLP's hidden layers
    min_std: float = 1e-4  # floor of each component's standard deviation
    action_dim: int = ACTION_DIM  # action width (LIBERO's 7: OSC_POSE delta and gripper)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of multi-task pretraining."""

    batch_size: int = 64  # batch size (default: the preset's)
    epochs: int = 30  # epochs (default: the preset's)
    lr: float = 1e-4  # peak learning rate (default: the preset's)
    weight_decay: float = 1e-4  # AdamW weight decay (default: the preset's)
    warmup_steps: int = 200  # learning-rate warm-up steps (default: the preset's)
    schedule: Schedule = "cosine"  # learning-rate schedule after the warm-up (default: the preset's)
    grad_clip: float = 100.0  # gradient norm clip (default: the preset's)
    seed: int = 0  # seed of the initialisation and the batches (default: 0)
    #: At most this many windows per epoch (0 = every window once).
    max_windows_per_epoch: int = 0
    #: Which steps of a window the BC loss covers: the last (the acting position) or every step, each from its
    #: causal prefix (LIBERO's BC-Transformer loss; L targets per window at the same decoder cost).
    loss_steps: LossSteps = "all"
    #: Std of Gaussian noise added to each standardised proprio input while pretraining (0 = none): a policy
    #: that can read the step of a trajectory off the arm's joints need not look; noise makes it look.
    proprio_noise: float = 0.0
    #: Largest random translation, in pixels of the frame, of each step's agent-view and eye-in-hand backbone
    #: map while pretraining (train.feature_shift; 0 = none). LIBERO shifts its images by up to 4 px so that a
    #: policy must read where things are relative to each other rather than replay one trajectory.
    image_shift_px: float = 0.0
    #: Loss weight of the steps where the demonstrated gripper command flips (each close and open; 1 = plain
    #: mean). The fingers' motion shows the previous command, so a policy can copy it everywhere else and
    #: learn the flips from nothing; weighting them makes it find what in the scene calls for the grasp.
    gripper_switch_weight: float = 1.0
    #: Up to this many steps after each flip of the demonstrated gripper command, the fingers' proprio is held
    #: at its value at the flip (a fresh length 0..N per flip and batch; 0 = off). A rollout that has not yet
    #: closed shows open fingers where the demonstration's already move, so the copy of the fingers' motion
    #: stops being an answer and the close has to come from the scene and the arm's pose. Default: the preset's
    #: (cpu 12).
    gripper_hold_steps: int = 0
    #: Loss weight of those held steps (1 = as any step). The demonstrations approach the grasp slowly, so open
    #: labels outnumber the close labels at the grasp pose; weighting the held steps tips the balance to closing.
    #: Default: the preset's (cpu 3).
    gripper_hold_weight: float = 1.0
    #: The pretraining gate (train.pretrain_attempts): a front whose open-loop fit of its demonstrations' first
    #: 10 steps (the lower of translation and gripper agreement, train.start_fit) is below this is set aside and
    #: trained again from another seed, at most ``reseeds`` times; 0 = no gate. Neither changes a training run.
    #: Default: the preset's (cpu 0.95).
    start_fit_min: float = 0.0
    reseeds: int = 2  # at most this many re-trainings by --start-fit-min (default: 2)


@dataclass(frozen=True)
class PolicyConfig:
    """The whole policy: front (backbone, language, state, FiLM) and back (decoder, head)."""

    name: str = "cpu"  # the preset it was made from (recorded with the checkpoint)
    embed_dim: int = 128  # E, the width of every token
    window: int = 8  # L, the steps of history each action is predicted from
    vision: VisionConfig = field(default_factory=VisionConfig)
    language: LanguageConfig = field(default_factory=LanguageConfig)
    state: StateConfig = field(default_factory=StateConfig)
    film: FilmConfig = field(default_factory=FilmConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        validate(self)


def validate(config: PolicyConfig) -> None:
    """Raise ``InputError`` naming the first inconsistent option (and the `pipeline pretrain` option that sets
    it, where one does)."""
    train = config.train
    checks = [
        (train.epochs >= 1, f"train.epochs must be >= 1 (--epochs), got {train.epochs}"),
        (train.batch_size >= 1, f"train.batch_size must be >= 1 (--batch-size), got {train.batch_size}"),
        (train.seed >= 0, f"train.seed must be >= 0 (--seed), got {train.seed}"),
        (
            train.max_windows_per_epoch >= 0,
            f"train.max_windows_per_epoch must be >= 0 (--max-windows), got {train.max_windows_per_epoch}",
        ),
        (train.lr > 0, f"train.lr must be > 0, got {train.lr}"),
        (train.weight_decay >= 0, f"train.weight_decay must be >= 0, got {train.weight_decay}"),
        (train.warmup_steps >= 0, f"train.warmup_steps must be >= 0, got {train.warmup_steps}"),
        (config.vision.backbone in BACKBONES, f"vision.backbone must be one of {BACKBONES}"),
        (
            config.language.encoder in LANGUAGE_ENCODERS,
            f"language.encoder must be one of {LANGUAGE_ENCODERS}",
        ),
        (config.vision.orientation in ORIENTATIONS, f"vision.orientation must be one of {ORIENTATIONS}"),
        (config.train.schedule in SCHEDULES, f"train.schedule must be one of {SCHEDULES}"),
        (config.train.loss_steps in LOSS_STEPS, f"train.loss_steps must be one of {LOSS_STEPS}"),
        (
            config.train.gripper_switch_weight > 0,
            "train.gripper_switch_weight must be > 0 (--gripper-switch-weight), got "
            f"{config.train.gripper_switch_weight}",
        ),
        (
            config.train.gripper_hold_weight > 0,
            "train.gripper_hold_weight must be > 0 (--gripper-hold-weight), got "
            f"{config.train.gripper_hold_weight}",
        ),
        (
            config.train.gripper_hold_steps >= 0,
            "train.gripper_hold_steps must be >= 0 (--gripper-hold-steps), got "
            f"{config.train.gripper_hold_steps}",
        ),
        (
            0 <= train.start_fit_min <= 1,
            f"train.start_fit_min must be in [0, 1] (--start-fit-min), got {train.start_fit_min}",
        ),
        (train.reseeds >= 0, f"train.reseeds must be >= 0 (--reseeds), got {train.reseeds}"),
        (
            train.image_shift_px >= 0,
            f"train.image_shift_px must be >= 0, got {train.image_shift_px}",
        ),
        (
            config.train.proprio_noise >= 0,
            f"train.proprio_noise must be >= 0 (--proprio-noise), got {train.proprio_noise}",
        ),
        (
            0 <= config.vision.feature_block <= 16,
            f"vision.feature_block must be in 0..16 (--feature-block), got {config.vision.feature_block}",
        ),
        (
            len(config.state.inputs) > 0 and set(config.state.inputs) <= set(PROPRIO_PARTS),
            f"state.inputs must be a non-empty subset of {list(PROPRIO_PARTS)} (--state-inputs), "
            f"got {list(config.state.inputs)}",
        ),
        (
            max(config.state.dims(), default=-1) < config.state.input_dim <= PROPRIO_WIDTH,
            f"state.input_dim {config.state.input_dim} (the proprio width trained on) must hold every part of "
            f"state.inputs {list(config.state.inputs)} and be at most {PROPRIO_WIDTH}",
        ),
        (config.embed_dim % config.decoder.heads == 0, "embed_dim must be divisible by decoder.heads"),
        (config.window >= 1, "window must be >= 1"),
        (config.head.modes >= 1, "head.modes must be >= 1"),
        (config.head.min_std > 0, "head.min_std must be > 0"),
        (
            config.vision.backbone != "clip" or config.vision.clip_model,
            "vision.clip_model is required for the clip backbone",
        ),
        (
            config.language.encoder != "clip" or config.language.model_path or config.vision.clip_model,
            "language.model_path (or vision.clip_model) is required for the clip text encoder",
        ),
        (
            config.language.lora_rank >= 0,
            f"language.lora_rank must be >= 0 (--text-lora-rank), got {config.language.lora_rank}",
        ),
        (
            config.language.lora_rank == 0 or config.language.encoder == "clip",
            f"language.lora_rank={config.language.lora_rank}: text LoRA needs language.encoder 'clip' "
            f"(got {config.language.encoder!r}); use 0 for a frozen encoder",
        ),
        (
            config.language.lora_rank == 0 or len(config.language.lora_targets) > 0,
            "language.lora_targets must name at least one module when language.lora_rank > 0",
        ),
    ]
    for ok, message in checks:
        if not ok:
            raise InputError(f"policy config {config.name!r}: {message}")


def policy_config_from_dict(data: dict[str, Any]) -> PolicyConfig:
    """Rebuild a ``PolicyConfig`` saved with ``featurestore.persist.to_dict``."""
    return from_dict(PolicyConfig, data, where="policy config")


def _paper() -> PolicyConfig:
    return PolicyConfig(
        name="paper",
        embed_dim=512,
        vision=VisionConfig(backbone="clip", clip_model="openai/clip-vit-base-patch16", lora_rank=8),
        # Text LoRA as the vision tower's ("LoRA adapters (with rank-8) in the CLIP backbones"); 0 = ablation.
        language=LanguageConfig(encoder="clip", lora_rank=8),
        state=StateConfig(hidden=512),
        film=FilmConfig(hidden=512),
        decoder=DecoderConfig(layers=6, heads=8, dropout=0.15),
        head=HeadConfig(modes=5, hidden=(1024, 1024), min_std=1e-4),
        train=TrainConfig(
            batch_size=10, epochs=100, lr=1e-4, weight_decay=1e-4, warmup_steps=0, schedule="linear"
        ),
    )


def _cpu() -> PolicyConfig:
    # Sized for 2 CPU cores: 24 x 100 batches of 64 windows with the every-step loss (8 targets per window);
    # on 20 generated demos per base task that solves 56/60 base-task episodes (16 epochs: 51/60), docs/policy.md,
    # which also has the measured time. GPT-2 blocks with a 2E-wide MLP cost 0.6x the standard 4E (measured).
    # `pipeline run`'s default "hour" scale trains 16 epochs (pipeline.run.RUN_SCALES).
    return PolicyConfig(
        name="cpu",
        decoder=DecoderConfig(layers=4, heads=4, dropout=0.15, mlp_ratio=2),
        train=TrainConfig(
            batch_size=64,
            epochs=24,
            lr=3e-4,
            weight_decay=0.01,
            warmup_steps=100,
            schedule="cosine",
            max_windows_per_epoch=6400,
            # The scripted expert waits 12 steps after closing: hold the fingers over that wait, and weight it,
            # so the close follows the arm's arrival, not the fingers' motion (docs/policy.md, the grasp decision).
            gripper_hold_steps=12,
            gripper_hold_weight=3.0,
            # One front in six of this recipe mis-fit its episodes' starts (0.88, the others >= 0.998) and
            # solved 0/60 base-task episodes: docs/policy.md, "The start-fit gate".
            start_fit_min=0.95,
        ),
    )


def _tiny() -> PolicyConfig:
    return PolicyConfig(
        name="tiny",
        embed_dim=32,
        window=4,
        vision=VisionConfig(keypoints=8),
        state=StateConfig(hidden=32),
        film=FilmConfig(hidden=32),
        decoder=DecoderConfig(layers=2, heads=2, dropout=0.0),
        head=HeadConfig(hidden=(64, 64)),
        train=TrainConfig(batch_size=8, epochs=2, lr=1e-3, warmup_steps=0, schedule="constant"),
    )


PRESETS: dict[str, PolicyConfig] = {"cpu": _cpu(), "paper": _paper(), "tiny": _tiny()}


def preset(name: str) -> PolicyConfig:
    """A fresh copy of the named preset; ``InputError`` for an unknown name."""
    if name not in PRESETS:
        raise InputError(f"--preset: unknown preset {name!r}; choose from {sorted(PRESETS)}")
    return copy.deepcopy(PRESETS[name])
