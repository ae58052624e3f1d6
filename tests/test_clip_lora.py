"""The `paper` path: CLIP vision + text towers from a local dir, rank-8 LoRA on q_proj/v_proj."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from featurestore.errors import InputError
from train.checkpoint import load_checkpoint, save_checkpoint
from train.config import LanguageConfig, VisionConfig, preset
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
    config.language.min_vocab_size = 1000  # the default: a 514-entry vocab is not a real CLIP tokenizer
    with pytest.raises(InputError, match="tokenizer has only 514 entries"):
        Policy(config)


def test_missing_clip_dir_is_a_clear_error(tmp_path):
    config = _config(tmp_path / "nowhere")
    with pytest.raises(InputError, match="vision.clip_model"):
        Policy(config)
