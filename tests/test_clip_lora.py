"""The `paper` path: CLIP vision + text towers from a local dir, rank-8 LoRA on q_proj/v_proj."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from synthetic_stores import ENCODE_RECORDS, empty_latent_store

from featurestore.errors import InputError
from train.checkpoint import load_checkpoint, save_checkpoint
from train.config import PROPRIO_WIDTH, LanguageConfig, VisionConfig, preset
from train.policy import NUM_TOKENS, Policy

torch.set_num_threads(1)


def _byte_chars() -> list[str]:
    """The 256 printable stand-ins byte-level BPE uses for bytes."""
    keep = (
        list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), 256))
    )
    chars, extra = [], 0
    for b in range(256):
        if b in keep:
            chars.append(chr(b))
        else:
            chars.append(chr(256 + extra))
            extra += 1
    return chars


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    """A tiny random CLIP (2 layers, width 32, 32x32 images) and a byte-level tokenizer vocab (514 entries)."""
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    root = tmp_path_factory.mktemp("tiny_clip")
    chars = _byte_chars()
    vocab = {c: i for i, c in enumerate(chars)} | {c + "</w>": 256 + i for i, c in enumerate(chars)}
    vocab |= {"<|startoftext|>": 512, "<|endoftext|>": 513}
    (root / "vocab.json").write_text(json.dumps(vocab))
    (root / "merges.txt").write_text("#version: 0.2\n")
    tokenizer = CLIPTokenizer(str(root / "vocab.json"), str(root / "merges.txt"))
    tokenizer.save_pretrained(root)
    torch.manual_seed(0)
    small = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2, "num_attention_heads": 2}
    config = CLIPConfig(
        text_config=small
        | {
            "vocab_size": 514,
            "max_position_embeddings": 40,
            "bos_token_id": 512,
            "eos_token_id": 513,
            "pad_token_id": 513,
        },
        vision_config=small | {"image_size": 32, "patch_size": 8},
        projection_dim=16,
    )
    CLIPModel(config).save_pretrained(root)
    return root


def _config(clip_dir, **language):
    base = preset("tiny")
    return dataclasses.replace(
        base,
        name="tiny_clip",
        vision=VisionConfig(backbone="clip", clip_model=str(clip_dir), lora_rank=8),
        language=LanguageConfig(encoder="clip", min_vocab_size=256, max_length=40, **language),
    )


def _frames(batch: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, 128, 128, 3), dtype=torch.uint8, generator=g)


def test_clip_lora_trains_only_lora_and_the_trainable_modules(clip_dir, tmp_path):
    policy = Policy(_config(clip_dir)).train()
    front = policy.front
    assert front.backbone_feature_shape == (32,) and front.language_dim == 32
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    backbone_trainable = {n for n in trainable if n.startswith("front.backbone.")}
    assert backbone_trainable and all("lora_" in n for n in backbone_trainable)
    lora_targets = {n.split(".lora_")[0].rsplit(".", 1)[-1] for n in backbone_trainable}
    assert lora_targets == {"q_proj", "v_proj"}
    assert not any(n.startswith("front.language.") for n in trainable)
    for prefix in (
        "front.state_encoder.",
        "front.film_state.",
        "front.agentview_head.",
        "back.decoder.h.",
        "back.head.",
    ):
        assert any(n.startswith(prefix) for n in trainable), prefix

    base_before = {n: p.detach().clone() for n, p in policy.named_parameters() if not p.requires_grad}
    lora_before = {n: p.detach().clone() for n, p in policy.named_parameters() if n in backbone_trainable}
    optimizer = torch.optim.AdamW(policy.trainable_parameters(), lr=1e-2)
    L, b = policy.config.window, 2
    lang = front.language_features(["pick up the bowl", "open the drawer"])
    for step in range(3):
        av = front.backbone_features(_frames(b * L, step))
        eih = front.backbone_features(_frames(b * L, step + 10))
        tokens = front.tokens(av, eih, torch.randn(b * L, 9), lang.repeat_interleave(L, 0))
        loss = policy.back.nll(tokens.reshape(b, L, NUM_TOKENS, -1), torch.rand(b, 7) * 2 - 1)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    params = dict(policy.named_parameters())
    assert all(torch.equal(params[n], v) for n, v in base_before.items())  # base CLIP weights unchanged
    assert any(not torch.equal(params[n], v) for n, v in lora_before.items())  # LoRA moved

    policy.eval()
    frames = _frames(2, 99)
    path = save_checkpoint(tmp_path / "clip.pt", policy, policy.config, {"seed": 0})
    stored = torch.load(path, weights_only=True)["state_dict"]
    assert any("lora_" in k for k in stored)
    assert not any(k.startswith("front.backbone.tower.") and "lora_" not in k for k in stored)
    loaded, _, _ = load_checkpoint(path)
    assert torch.equal(loaded.front.backbone_features(frames), front.backbone_features(frames))
    assert loaded.front.fingerprint() == front.fingerprint()


def test_tiny_tokenizer_is_refused(clip_dir):
    config = _config(clip_dir)
    # the default: a 514-entry vocab is not a real CLIP tokenizer
    config = dataclasses.replace(config, language=dataclasses.replace(config.language, min_vocab_size=1000))
    with pytest.raises(InputError, match="tokenizer has only 514 entries"):
        Policy(config)


def test_missing_clip_dir_is_a_clear_error(tmp_path):
    config = _config(tmp_path / "nowhere")
    with pytest.raises(InputError, match="vision.clip_model"):
        Policy(config)


# --- LoRA on the CLIP text tower (language.lora_rank) ---------------------------------------------------------

INSTRUCTIONS = ["pick up the bowl", "open the top drawer", "turn on the stove"]


def _text_lora(policy: Policy) -> dict[str, torch.Tensor]:
    return {n: p for n, p in policy.named_parameters() if n.startswith("front.language.") and "lora_" in n}


def _frames_store(path, episodes_per_task: int = 2, length: int = 6):
    """A real zarr frames store (32x32 frames, the tiny tower's size) of 3 tasks; actions depend on the task."""
    import numpy as np

    from featurestore.episodes import EpisodeMeta
    from featurestore.schema import ArraySpec, TaskInfo
    from featurestore.store import FeatureStore

    rng = np.random.default_rng(0)
    frame = (32, 32, 3)
    store = FeatureStore.create(
        path,
        {
            "frames/agentview": ArraySpec(frame, "uint8"),
            "frames/eye_in_hand": ArraySpec(frame, "uint8"),
            "proprio": ArraySpec((PROPRIO_WIDTH,), "float32"),
            "actions": ArraySpec((7,), "float32"),
        },
        {"kind": "frames", **ENCODE_RECORDS},
        fingerprint="raw-frames",
        language_dim=1,
    )
    for t, instruction in enumerate(INSTRUCTIONS):
        task = store.add_task(TaskInfo(f"task{t}", "libero_object", instruction, "base"), np.zeros(1))
        for e in range(episodes_per_task):
            store.append_episode(
                EpisodeMeta(task, length, f"task{t}.hdf5", f"demo_{e}"),
                {
                    "frames/agentview": rng.integers(0, 256, (length, *frame), dtype=np.uint8),
                    "frames/eye_in_hand": rng.integers(0, 256, (length, *frame), dtype=np.uint8),
                    "proprio": rng.normal(size=(length, PROPRIO_WIDTH)).astype(np.float32),
                    "actions": np.full((length, 7), (t - 1) * 0.5, dtype=np.float32),
                },
            )
    return store


def test_text_lora_switch_and_validation(clip_dir):
    from train.config import PRESETS
    from train.policy.front import TEXT_LORA_FIELDS, language_identity

    paper = PRESETS["paper"].language
    assert paper.encoder == "clip" and paper.lora_rank == 8 and paper.lora_targets == ("q_proj", "v_proj")
    assert PRESETS["cpu"].language.lora_rank == 0 and PRESETS["tiny"].language.lora_rank == 0

    off = Policy(_config(clip_dir))  # the switch off (language.lora_rank = 0): a frozen text tower
    assert not any("lora_" in n for n, _ in off.front.language.named_parameters())
    assert not off.front.language_trains
    assert not off.front.language_features(INSTRUCTIONS[:1]).requires_grad
    # ... and the fingerprints hash the language config as before the text-LoRA fields existed
    assert not set(TEXT_LORA_FIELDS) & set(language_identity(off.config))

    on = Policy(_config(clip_dir, lora_rank=8))
    trainable = {n for n, p in on.front.language.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in n for n in trainable)
    assert {n.split(".lora_")[0].rsplit(".", 1)[-1] for n in trainable} == {"q_proj", "v_proj"}
    assert on.front.language_trains and on.front.language_features(INSTRUCTIONS[:1]).requires_grad
    assert set(TEXT_LORA_FIELDS) <= set(language_identity(on.config))
    # LoRA starts as the identity (B = 0): the adapted tower begins at the frozen tower's features
    torch.testing.assert_close(
        on.front.language_features(INSTRUCTIONS).detach(), off.front.language_features(INSTRUCTIONS)
    )

    with pytest.raises(InputError, match=r"language\.lora_rank=8: text LoRA needs language\.encoder 'clip'"):
        dataclasses.replace(preset("cpu"), language=LanguageConfig(lora_rank=8))
    with pytest.raises(InputError, match=r"language\.lora_rank must be >= 0"):
        _config(clip_dir, lora_rank=-1)
    with pytest.raises(InputError, match=r"language\.lora_targets"):
        _config(clip_dir, lora_rank=8, lora_targets=())


def test_pipeline_pretrain_text_lora_rank_flag_is_validated(tmp_path, capsys):
    from pipeline.cli import main

    args = ["pretrain", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--preset", "cpu"]
    assert main([*args, "--text-lora-rank", "8"]) == 2
    assert "language.lora_rank=8" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_text_lora_gets_gradients_through_the_pretraining_batch(clip_dir, tmp_path):
    from train.pretrain import StepData, batch_language, window_tokens

    torch.manual_seed(0)
    policy = Policy(_config(clip_dir, lora_rank=8)).train()
    store = _frames_store(tmp_path / "frames.zarr")
    data = StepData(store, [0, 2], policy.config.window)
    windows = data.windows[[0, 1, len(data.steps) - 1]]  # task 0 and task 2 windows
    language = batch_language(policy, data, windows, INSTRUCTIONS)
    assert language.requires_grad and torch.equal(language[1], torch.zeros_like(language[1]))  # task 1 absent
    H = window_tokens(policy, data, windows, language)
    loss = policy.back.nll(H, data.actions[windows[:, -1]])
    loss.backward()
    lora = _text_lora(policy)
    assert lora and all(p.grad is not None for p in lora.values())
    # B starts at zero, so its gradient is the first to be non-zero (A's is B^T times something)
    assert all(p.grad.abs().sum() > 0 for n, p in lora.items() if "lora_B" in n)


def test_text_lora_trains_in_pretraining_is_checkpointed_and_frozen_after(clip_dir, tmp_path):
    from pipeline.encoders import EncoderSpec, make_encoder
    from train.pretrain import pretrain

    base = _config(clip_dir, lora_rank=8)
    config = dataclasses.replace(
        base, train=dataclasses.replace(base.train, epochs=2, batch_size=4, max_windows_per_epoch=8, lr=1e-2)
    )
    torch.manual_seed(config.train.seed)  # pretrain builds its policy after the same seed: the same init
    initial = Policy(config)
    initial_lora = {n: p.detach().clone() for n, p in _text_lora(initial).items()}
    store = _frames_store(tmp_path / "frames.zarr")
    result = pretrain(config, store, [0, 1, 2], tmp_path / "run", progress=False)

    # the adapters trained and are saved (base text weights are not); loading them is strict
    path = result.checkpoint
    stored = torch.load(path, weights_only=True)["state_dict"]
    text_keys = {k for k in stored if k.startswith("front.language.")}
    assert text_keys == set(initial_lora)
    policy, _, _ = load_checkpoint(path)
    trained = _text_lora(policy)
    assert all(not torch.equal(trained[n], v) for n, v in initial_lora.items() if "lora_B" in n)
    assert any(not torch.equal(trained[n], v) for n, v in initial_lora.items() if "lora_A" in n)
    with torch.no_grad():
        features = policy.front.language_features(INSTRUCTIONS)
        assert not torch.allclose(features, initial.front.language_features(INSTRUCTIONS), atol=1e-4)
    state = torch.load(path, weights_only=True)
    del state["state_dict"][next(iter(sorted(text_keys)))]
    torch.save(state, tmp_path / "no_text_lora.pt")
    with pytest.raises(InputError, match="missing"):
        load_checkpoint(tmp_path / "no_text_lora.pt")

    # the latent-store encoder and the rollout use the adapted text tower
    from eval.rollout import PolicyRunner

    feats, refs = make_encoder(EncoderSpec("latents", checkpoint=str(path))).language(INSTRUCTIONS)
    torch.testing.assert_close(torch.from_numpy(feats), features)
    torch.testing.assert_close(torch.from_numpy(refs), policy.front.language_proj(features).detach())
    runner = PolicyRunner(policy, policy.config.window)
    torch.testing.assert_close(runner.language_feature(INSTRUCTIONS[1]), features[1:2])

    # both fingerprints follow the text adapters
    fingerprint, backbone = policy.front.fingerprint(), policy.front.backbone_fingerprint()
    name = next(n for n in trained if "lora_A" in n)
    saved = trained[name].detach().clone()
    with torch.no_grad():
        trained[name].add_(0.01)
    assert policy.front.fingerprint() != fingerprint and policy.front.backbone_fingerprint() != backbone
    with torch.no_grad():
        trained[name].copy_(saved)
    assert policy.front.fingerprint() == fingerprint

    # after freeze_front (every lifelong stage) they are frozen: a lifelong-style step moves only the back
    policy.train()
    policy.freeze_front()
    assert not policy.front.language_trains
    assert all(not p.requires_grad for p in policy.front.parameters())
    before = {n: p.detach().clone() for n, p in policy.named_parameters()}
    optimizer = torch.optim.AdamW(policy.trainable_parameters(), lr=1e-2)
    L, b = policy.config.window, 2
    for step in range(2):
        lang = policy.front.language_features(INSTRUCTIONS[:2])
        assert not lang.requires_grad
        av = policy.front.backbone_features(_frames(b * L, step))
        eih = policy.front.backbone_features(_frames(b * L, step + 10))
        tokens = policy.front.tokens(av, eih, torch.randn(b * L, 9), lang.repeat_interleave(L, 0))
        loss = policy.back.nll(tokens.reshape(b, L, NUM_TOKENS, -1), torch.rand(b, 7) * 2 - 1)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = dict(policy.named_parameters())
    assert all(torch.equal(after[n], v) for n, v in before.items() if n.startswith("front."))
    assert any(not torch.equal(after[n], v) for n, v in before.items() if n.startswith("back."))
    assert policy.front.fingerprint() == fingerprint
    with torch.no_grad():
        torch.testing.assert_close(policy.front.language_features(INSTRUCTIONS), features, rtol=0, atol=0)


def test_trainable_front_lifelong_stages_train_and_save_the_lora_adapters(clip_dir, tmp_path):
    """er with a LoRA preset: its input store is a frames store (the backbone runs in every batch), the vision
    and text adapters train with the rest of the front in every stage and are saved in the stage checkpoints;
    the buffer's raw data is sized from the frames store."""
    import numpy as np

    from featurestore.episodes import EpisodeMeta
    from train.checkpoint import trained_front_state
    from train.lifelong.config import LIFELONG_PRESETS
    from train.lifelong.rundir import LifelongRunDir
    from train.lifelong.trainer import train_lifelong

    torch.manual_seed(0)
    config = _config(clip_dir, lora_rank=8)
    ckpt = save_checkpoint(tmp_path / "policy.pt", Policy(config), config, {})
    policy = load_checkpoint(ckpt)[0]
    frames = _frames_store(tmp_path / "frames.zarr")
    latent = empty_latent_store(tmp_path / "latents.zarr", policy)
    episodes = frames.episodes()
    with torch.no_grad():
        language = policy.front.language_features(INSTRUCTIONS)
        for t, task in enumerate(frames.tasks):
            tid = latent.add_task(task, policy.front.language_proj(language[t]).numpy())
            for row in np.flatnonzero(episodes.task_id == t):
                steps = np.arange(episodes.start[row], episodes.start[row] + episodes.length[row])
                view = {
                    k: torch.from_numpy(frames.read(f"frames/{k}", steps))
                    for k in ("agentview", "eye_in_hand")
                }
                tokens = policy.front.tokens(
                    policy.front.backbone_features(view["agentview"]),
                    policy.front.backbone_features(view["eye_in_hand"]),
                    torch.from_numpy(frames.read("proprio", steps)),
                    language[t].expand(len(steps), -1),
                )
                meta = EpisodeMeta(tid, len(steps), episodes.source_file[row], episodes.demo_key[row])
                data = {
                    "latents": tokens.numpy().astype(np.float16),
                    "proprio": frames.read("proprio", steps),
                    "actions": frames.read("actions", steps),
                }
                latent.append_episode(meta, data)
    before = {k: v.clone() for k, v in trained_front_state(policy.front).items() if "lora_" in k}
    assert any(k.startswith("backbone.") for k in before) and any(k.startswith("language.") for k in before)
    run_config = dataclasses.replace(LIFELONG_PRESETS["tiny"], algo="er", batch_size=4)
    summaries = train_lifelong(
        latent, policy, ckpt, run_config, tmp_path / "run", [["task0"], ["task1"]], [], input_store=frames
    )
    after = {k: v for k, v in trained_front_state(policy.front).items() if "lora_" in k}
    for tower in ("backbone.", "language."):
        assert any(not torch.equal(after[k], before[k]) for k in before if k.startswith(tower)), tower
    run = LifelongRunDir(tmp_path / "run")
    assert {"front.backbone", "front.language"} <= set(run.trainable)
    modules = run.meta["parameters"]["modules"]
    for name in ("front.backbone", "front.language"):  # only the adapters of the pretrained towers
        assert 0 < modules[name]["trainable"] < modules[name]["total"]
    saved = run.load_policy(1)
    for key, value in trained_front_state(saved.front).items():
        assert torch.equal(value, trained_front_state(policy.front)[key]), key
    from featurestore.replay import ReplayBuffer

    sizes = ReplayBuffer.load(tmp_path / "run" / "stages" / "buffer_01.npz", latent).nbytes(
        latent, config.window
    )
    raw_step = (
        2 * 32 * 32 * 3 + PROPRIO_WIDTH * 4
    )  # two frames and the proprio, as the frames store holds them
    assert summaries[1].buffer_bytes == sizes["window_steps"] * raw_step + sizes["steps"] * 7 * 4
