"""Policy: pretrained encoders are real, shapes and token layout, GMM likelihood, overfitting, checkpoints."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from featurestore.errors import InputError
from train.checkpoint import load_checkpoint, save_checkpoint
from train.config import PRESETS, PROPRIO_PARTS, policy_config_from_dict, preset
from train.policy import LANGUAGE_TOKEN, NUM_TOKENS, TOKEN_LAYOUT, GMMParams, Policy
from train.policy.efficientnet_lite import INPUT_MEAN, INPUT_STD, load_pretrained_lite0
from train.policy.images import to_upright_float
from train.weights import save_weights

torch.set_num_threads(1)

MILITARY_UNIFORM = 652  # ImageNet class of matplotlib's Grace Hopper portrait
GRACE_HOPPER = Path(__import__("matplotlib").get_data_path()) / "sample_data" / "grace_hopper.jpg"


@pytest.fixture(scope="module")
def tiny() -> Policy:
    torch.manual_seed(0)
    return Policy(preset("tiny"))


def _obs(batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "agentview_rgb": torch.randint(0, 256, (batch, 128, 128, 3), dtype=torch.uint8, generator=g),
        "eye_in_hand_rgb": torch.randint(0, 256, (batch, 128, 128, 3), dtype=torch.uint8, generator=g),
        "joint_states": torch.randn(batch, 7, generator=g),
        "gripper_states": torch.randn(batch, 2, generator=g),
        "ee_pos": torch.randn(batch, 3, generator=g),
    }


def test_efficientnet_lite0_loads_strictly_and_recognises_a_photo():
    from PIL import Image

    net = load_pretrained_lite0()  # load_state_dict(strict=True) inside
    image = np.asarray(Image.open(GRACE_HOPPER).convert("RGB").resize((224, 224), Image.BILINEAR))
    x = (torch.from_numpy(image.copy()).permute(2, 0, 1)[None].float() - INPUT_MEAN) / INPUT_STD
    with torch.no_grad():
        probs = net(x).softmax(-1)[0]
        flipped = net(x.flip(2)).softmax(-1)[0]
    assert int(probs.argmax()) == MILITARY_UNIFORM
    assert probs[MILITARY_UNIFORM] > 0.2  # chance is 0.001
    assert probs[MILITARY_UNIFORM] > 2 * flipped[MILITARY_UNIFORM]  # upside down it is much less sure


def test_backbone_features_shape_orientation_and_frozen(tiny):
    front = tiny.front
    assert front.backbone_feature_shape == (112, 8, 8)
    images = _obs(2)["agentview_rgb"]
    feats = front.backbone_features(images)
    assert feats.shape == (2, *front.backbone_feature_shape)
    assert not feats.requires_grad
    assert not any(p.requires_grad for p in front.backbone.parameters())
    # flip_vertical: the stored frame's bottom row is the upright image's top row
    upright = to_upright_float(images, "flip_vertical", 128)
    assert torch.equal(upright[0, :, 0], images[0, -1].permute(1, 0).float())
    # channels-last execution (for speed) gives the default layout's features
    reference = load_pretrained_lite0()
    x = (upright - INPUT_MEAN) / INPUT_STD
    with torch.no_grad():
        expected = reference.features(x, front.config.vision.feature_block)
    assert feats.is_contiguous()
    torch.testing.assert_close(feats, expected, rtol=1e-4, atol=1e-4)
    front.train()
    assert not front.backbone.net.training  # batch-norm statistics stay frozen
    front.eval()
    with pytest.raises(InputError, match="uint8"):
        front.backbone_features(images.float())


def test_backbone_inference_copy_folds_batch_norm_and_chunks_without_changing_identity(tiny):
    """The folded, chunked inference path gives the plain network's features at any batch size; it is not in
    the state dict (checkpoints and fingerprints unchanged) and is rebuilt after loading weights."""
    backbone = tiny.front.backbone
    backbone.load_state_dict(backbone.state_dict())  # start without a folded copy
    keys = set(tiny.state_dict())
    images = torch.as_tensor(np.random.default_rng(0).integers(0, 256, (19, 128, 128, 3), dtype=np.uint8))
    reference = load_pretrained_lite0()
    x = (to_upright_float(images, backbone.config.orientation, 128) - INPUT_MEAN) / INPUT_STD
    with torch.no_grad():
        expected = reference.features(x, backbone.config.feature_block)
    whole = backbone(images)  # 19 images: chunks of 8, 8 and 3
    torch.testing.assert_close(whole, expected, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(backbone(images[:5]), whole[:5], rtol=1e-5, atol=1e-5)
    assert set(tiny.state_dict()) == keys  # the folded copy is no part of the weights
    assert backbone._folded
    backbone.load_state_dict(backbone.state_dict())
    assert not backbone._folded  # dropped: folded again from the loaded weights on the next call


def test_minilm_matches_sentence_transformers_and_is_sensible(tiny):
    from sentence_transformers import SentenceTransformer

    from train.policy.language import _packaged_minilm

    sentences = [
        "pick up the ketchup and place it in the basket",
        "put the ketchup in the basket",
        "turn on the stove",
    ]
    ours = tiny.front.language_features(sentences)
    reference = SentenceTransformer(str(_packaged_minilm()), device="cpu").encode(
        sentences, convert_to_tensor=True
    )
    assert ours.shape == (3, 384)
    assert torch.allclose(ours, reference.cpu(), atol=1e-4)
    sim = ours @ ours.T
    assert sim[0, 1] > sim[0, 2] + 0.2
    with pytest.raises(InputError):
        tiny.front.language_features("not a list")


def test_tokens_follow_the_layout(tiny):
    e = tiny.config.embed_dim
    lang = tiny.front.language_features(["open the drawer", "close the drawer"])
    tokens = tiny.front.encode_step(_obs(2), lang)
    assert TOKEN_LAYOUT == ("agentview", "eye_in_hand", "state", "language")
    assert tokens.shape == (2, NUM_TOKENS, e)
    assert torch.allclose(tokens[:, LANGUAGE_TOKEN], tiny.front.language_proj(lang))
    with pytest.raises(InputError, match="joint_states"):
        tiny.front.encode_step({k: v for k, v in _obs(2).items() if k != "joint_states"}, lang)


def test_g_is_the_last_steps_language_token_output(tiny):
    tiny.eval()
    torch.manual_seed(1)
    L, e = tiny.config.window, tiny.config.embed_dim
    H = torch.randn(3, L, NUM_TOKENS, e)
    out = tiny.back(H)
    tokens = tiny.back.input_norm(H.reshape(3, L * NUM_TOKENS, e))
    hidden = tiny.back.decoder(inputs_embeds=tokens).last_hidden_state
    assert torch.allclose(out.g, hidden[:, (L - 1) * NUM_TOKENS + LANGUAGE_TOKEN])
    H2 = H.clone()
    H2[:, 0, 0] += torch.randn(e)  # the first step's image token is seen through the causal mask
    assert not torch.allclose(tiny.back(H2).g, out.g)
    assert out.means.shape == (3, 5, 7) and out.means.abs().max() <= 1
    assert (out.stds >= tiny.config.head.min_std).all()
    with pytest.raises(InputError, match="back expects"):
        tiny.back(torch.randn(3, L + 1, NUM_TOKENS, e))
    with pytest.raises(InputError, match="act mode"):
        tiny.back.act(H, mode="median")


def test_every_step_nll_is_the_mean_of_each_causal_prefix_nll(tiny):
    tiny.eval()  # dropout off: the prefix outputs must be exact
    config = tiny.config
    b, L = 3, config.window
    H = torch.randn(b, L, NUM_TOKENS, config.embed_dim, generator=torch.Generator().manual_seed(1))
    actions = torch.rand(b, L, 7, generator=torch.Generator().manual_seed(2)) * 2 - 1
    with torch.no_grad():
        every = tiny.back.nll(H, actions, torch.ones(b, L, dtype=torch.bool))
        prefixes = [tiny.back.nll(H[:, : j + 1], actions[:, j]) for j in range(L)]
        last_only = tiny.back.nll(H, actions, torch.eye(L, dtype=torch.bool)[-1].expand(b, L))
    assert torch.allclose(every, torch.stack(prefixes).mean(), atol=1e-5)
    assert torch.allclose(last_only, tiny.back.nll(H, actions[:, -1]), atol=1e-6)
    with pytest.raises(InputError, match="valid"):
        tiny.back.nll(H, actions)


def test_gmm_log_prob_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    b, k, a = 16, 5, 7
    params = GMMParams(
        means=torch.tanh(torch.randn(b, k, a, generator=g)),
        stds=torch.rand(b, k, a, generator=g) + 0.05,
        logits=torch.randn(b, k, generator=g),
    )
    actions = torch.rand(b, a, generator=g) * 2 - 1
    expected = params.distribution().log_prob(actions)
    assert torch.allclose(params.log_prob(actions), expected, atol=1e-5)
    best = params.logits.argmax(-1)
    assert torch.equal(params.mode_mean(), params.means[torch.arange(b), best])
    assert params.sample(torch.Generator().manual_seed(1)).shape == (b, a)
    # mode_sample: each row is the mean of one of its modes, drawn by the weights (not always the best one)
    draws = torch.stack([params.sample(torch.Generator().manual_seed(s), noise=False) for s in range(20)])
    is_a_mean = (draws.unsqueeze(2) == params.means.unsqueeze(0)).all(-1)  # [draw, B, K]
    assert is_a_mean.any(-1).all()
    assert not (draws == params.mode_mean()).all(-1).all()


def test_gripper_vote_follows_the_marginal_of_the_closing_modes():
    # row 0: the best mode opens (0.4) but two closing modes weigh 0.6 together; row 1: opening wins outright
    weights = torch.tensor([[0.4, 0.3, 0.3], [0.7, 0.2, 0.1]])
    means = torch.zeros(2, 3, 7)
    means[:, :, 6] = torch.tensor([-1.0, 1.0, 1.0])
    means[:, :, 0] = torch.tensor([0.1, 0.2, 0.3])
    params = GMMParams(means=means, stds=torch.ones(2, 3, 7), logits=weights.log())
    assert params.mode_mean()[:, 6].tolist() == [-1.0, -1.0]
    vote = params.action("gripper_vote")
    assert vote[:, 6].tolist() == [1.0, -1.0]
    assert vote[:, 0].tolist() == pytest.approx([0.2, 0.1])  # the likelier closing mode; the best opening one


def test_tiny_policy_overfits_a_small_batch():
    torch.manual_seed(0)
    policy = Policy(preset("tiny")).train()
    L = policy.config.window
    shape = policy.front.backbone_feature_shape
    g = torch.Generator().manual_seed(0)
    b = 8
    av = torch.randn(b * L, *shape, generator=g).relu()
    eih = torch.randn(b * L, *shape, generator=g).relu()
    proprio = torch.randn(b * L, 9, generator=g)
    lang = policy.front.language_features(["pick up the bowl", "open the drawer"]).repeat(b * L // 2, 1)
    actions = torch.rand(b, 7, generator=g) * 1.6 - 0.8
    optimizer = torch.optim.AdamW(policy.trainable_parameters(), lr=1e-3)

    def step() -> float:
        H = policy.front.tokens(av, eih, proprio, lang).reshape(b, L, NUM_TOKENS, -1)
        loss = policy.back.nll(H, actions)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return float(loss.detach())

    first = step()
    losses = [step() for _ in range(150)]
    # NLL per 7-D action falls from ~5 nats to well below zero (stds shrink onto the targets) ...
    assert min(losses[-20:]) < first - 10.0
    # ... and it is conditioned on the input: each window's own action is far likelier than another's
    with torch.no_grad():
        gmm = policy.back(policy.front.tokens(av, eih, proprio, lang).reshape(b, L, NUM_TOKENS, -1)).gmm
        margin = gmm.log_prob(actions) - gmm.log_prob(actions.roll(1, dims=0))
    assert margin.mean() > 5.0


def test_checkpoint_round_trip_gives_identical_actions(tiny, tmp_path):
    tiny.eval()
    with torch.no_grad():  # move the trained part away from its initialisation
        for p in tiny.front.film_state.parameters():
            p.add_(0.01)
    config = tiny.config
    lang = tiny.front.language_features(["open the drawer"]).expand(2, -1)
    H = tiny.front.encode_step(_obs(2), lang).unsqueeze(1).expand(-1, config.window, -1, -1)
    meta = {"seed": 7, "epoch": 3, "optimizer": {"state": {0: {"step": torch.tensor(3.0)}}}}
    path = save_checkpoint(tmp_path / "ck.pt", tiny, config, meta)
    # nothing temporary left behind; the weights also as safetensors, with their header as JSON beside
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.json", "ck.pt", "ck.safetensors"]
    header = json.loads((tmp_path / "ck.json").read_text())
    assert (
        header["meta"] == {"seed": 7, "epoch": 3} and header["front_fingerprint"] == tiny.front.fingerprint()
    )
    for saved in (path, tmp_path / "ck.safetensors"):
        policy, loaded_config, loaded_meta = load_checkpoint(saved)
        assert loaded_config == config
        assert loaded_meta == (meta if saved == path else header["meta"])  # resume state only in the .pt
        assert policy.front.fingerprint() == tiny.front.fingerprint()
        H2 = policy.front.encode_step(_obs(2), lang).unsqueeze(1).expand(-1, config.window, -1, -1)
        assert torch.equal(H, H2)
        assert torch.equal(policy.back.act(H), tiny.back.act(H))
    # pretrained encoder weights are rebuilt from their packages, not stored
    stored = torch.load(path, weights_only=True)["state_dict"]
    assert not any(k.startswith("front.backbone.net.") for k in stored)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="bad.pt"):
        load_checkpoint(tmp_path / "bad.pt")
    with pytest.raises(InputError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "bad.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="bad.safetensors: not a safetensors file"):
        load_checkpoint(tmp_path / "bad.safetensors")
    save_weights(
        tmp_path / "other.safetensors",
        {"w": torch.zeros(2)},
        {"format": "something else"},
        readable_copy=False,
    )
    with pytest.raises(InputError, match="other.safetensors: not a policy checkpoint"):
        load_checkpoint(tmp_path / "other.safetensors")


def test_fingerprints(tiny):
    torch.manual_seed(0)
    other = Policy(preset("tiny"))
    assert other.front.backbone_fingerprint() == tiny.front.backbone_fingerprint()
    before = other.front.fingerprint()
    assert before == other.front.fingerprint()
    with torch.no_grad():
        other.front.language_proj.bias.add_(1.0)
    assert other.front.fingerprint() != before
    assert other.front.backbone_fingerprint() == tiny.front.backbone_fingerprint()


def _with_state(config, **state):
    return dataclasses.replace(config, state=dataclasses.replace(config.state, **state))


@pytest.mark.parametrize(
    "inputs, reads",
    [
        (("joint_states", "gripper_states"), {"joint_states", "gripper_states"}),
        (("gripper_states",), {"gripper_states"}),
        (("joint_states", "gripper_states", "ee_pos"), {"joint_states", "gripper_states", "ee_pos"}),
    ],
)
def test_state_token_reads_only_its_inputs(inputs, reads):
    columns = {"joint_states": slice(0, 7), "gripper_states": slice(7, 9), "ee_pos": slice(9, 12)}
    config = _with_state(preset("tiny"), inputs=inputs)
    torch.manual_seed(0)
    encoder = Policy(config).front.state_encoder
    encoder.set_normalisation(torch.randn(50, 12))
    assert encoder.mlp[0].in_features == sum(PROPRIO_PARTS[p] for p in inputs)
    proprio = torch.randn(4, 12)
    for part, cols in columns.items():
        moved = proprio.clone()
        moved[:, cols] += 1.0
        assert (not torch.allclose(encoder(proprio), encoder(moved))) == (part in reads), part


def test_a_front_trained_on_9_wide_proprio_reads_the_first_9_columns():
    """Stores and checkpoints made before ee_pos joined the proprio vector held joint ++ gripper (9)."""
    legacy = _with_state(preset("tiny"), input_dim=9)
    torch.manual_seed(0)
    encoder = Policy(legacy).front.state_encoder
    encoder.set_normalisation(torch.randn(50, 9))
    proprio = torch.randn(4, 12)  # what a rollout now builds
    torch.testing.assert_close(encoder(proprio), encoder(proprio[:, :9]))
    with pytest.raises(InputError, match="state.input_dim"):
        _with_state(preset("tiny"), input_dim=9, inputs=("ee_pos",))


def test_state_inputs_are_validated():
    with pytest.raises(InputError, match="--state-inputs"):
        Policy(_with_state(preset("tiny"), inputs=("joints",)))
    with pytest.raises(InputError, match="--state-inputs"):
        Policy(_with_state(preset("tiny"), inputs=()))


def test_presets_round_trip_and_validation():
    from featurestore.persist import to_dict

    assert {"cpu", "paper", "tiny"} <= set(PRESETS)
    for config in PRESETS.values():
        assert policy_config_from_dict(to_dict(config)) == config
    paper = PRESETS["paper"]
    assert (paper.embed_dim, paper.decoder.layers, paper.decoder.heads) == (512, 6, 8)
    assert (paper.train.batch_size, paper.train.epochs, paper.train.lr) == (10, 100, 1e-4)
    assert paper.vision.lora_rank == 8 and paper.vision.lora_targets == ("q_proj", "v_proj")
    with pytest.raises(InputError, match="embed_dim"):
        dataclasses.replace(preset("cpu"), embed_dim=130)
    with pytest.raises(InputError, match="unknown key"):
        policy_config_from_dict({"embed_dim": 64, "typo": 1})
    with pytest.raises(InputError, match="unknown preset"):
        preset("gpu")
