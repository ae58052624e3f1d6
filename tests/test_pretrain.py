"""Pretraining from a step store: window assembly, loss falls, checkpoints, resume, errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from synthetic_stores import learnable_backbone_store

from featurestore.errors import InputError
from featurestore.schema import ArraySpec
from featurestore.store import FeatureStore
from featurestore.windows import valid_steps
from train.checkpoint import load_checkpoint
from train.config import PROPRIO_WIDTH, preset, proprio_columns
from train.feature_shift import translate
from train.gripper_hold import gripper_switches, last_switch_rows
from train.policy import NUM_TOKENS, TOKEN_LAYOUT, Policy
from train.pretrain import StepData, pretrain, window_tokens

torch.set_num_threads(1)


def _config(epochs: int = 2):
    config = preset("tiny")
    return dataclasses.replace(config, train=dataclasses.replace(config.train, epochs=epochs, batch_size=16))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return learnable_backbone_store(tmp_path_factory.mktemp("stores") / "backbone.zarr")


def test_window_tokens_match_per_step_tokens_with_start_padding(store):
    torch.manual_seed(0)
    policy = Policy(preset("tiny")).eval()
    L = policy.config.window
    data = StepData(store, [0, 1], L)
    language = policy.front.language_features([t.instruction for t in store.tasks])
    first = int(store.episodes().start[1])  # an episode start: its window repeats the first step
    picked = np.searchsorted(data.steps, [first, first + 1, first + L + 2])
    with torch.no_grad():
        H = window_tokens(policy, data, data.windows[picked], language)
        for b, step in enumerate(data.steps[picked]):
            for i in range(L):
                row = max(first, int(step) - L + 1 + i)
                av = torch.from_numpy(data.agentview[[row]]).float()
                eih = torch.from_numpy(data.eye_in_hand[[row]]).float()
                lang = language[int(data.task_of_row[row])][None]
                expected = policy.front.tokens(av, eih, data.proprio[[row]], lang)[0]
                assert torch.allclose(H[b, i], expected, atol=1e-5)
    assert H.shape == (3, L, NUM_TOKENS, policy.config.embed_dim)
    assert torch.equal(H[0, 0], H[0, -1])  # window at the episode start: first step repeated


def test_proprio_noise_perturbs_only_the_state_token(store):
    torch.manual_seed(0)
    policy = Policy(preset("tiny")).eval()
    data = StepData(store, [0, 1], policy.config.window)
    policy.front.state_encoder.set_normalisation(data.proprio)
    language = policy.front.language_features([t.instruction for t in store.tasks])
    windows = data.windows[:4]
    with torch.no_grad():
        clean = window_tokens(policy, data, windows, language)
        noisy = window_tokens(policy, data, windows, language, proprio_noise=0.5)
    state = TOKEN_LAYOUT.index("state")
    others = [i for i in range(NUM_TOKENS) if i != state]
    assert torch.equal(noisy[:, :, others], clean[:, :, others])
    assert not torch.allclose(noisy[:, :, state], clean[:, :, state])
    with pytest.raises(InputError, match="train.proprio_noise"):
        dataclasses.replace(
            preset("tiny"), train=dataclasses.replace(preset("tiny").train, proprio_noise=-1.0)
        )


def test_image_shift_translates_each_map_by_at_most_the_shift_and_only_the_vision_tokens(store):
    torch.manual_seed(0)
    # a ramp along x (in cells of an 8x8 map of a 128 px frame: 16 px a cell): a translation by dx cells adds
    # the same dx to every interior cell of one sample, as the shifted image's map would
    ramp = torch.arange(8.0).view(1, 1, 1, 8).expand(64, 3, 8, 8).contiguous()
    moved = translate(ramp, max_shift_px=8.0, image_size=128)
    inner = (moved - ramp)[:, :, 2:6, 2:6]
    per_sample = inner.flatten(1)
    assert torch.allclose(per_sample, per_sample[:, :1].expand_as(per_sample), atol=1e-5)
    assert per_sample.abs().max() <= 0.5 + 1e-5  # 8 px is half a cell
    assert per_sample[:, 0].std() > 0.1  # each sample its own shift
    assert torch.equal(translate(ramp, 0.0, 128), ramp)
    pooled = torch.randn(4, 16)
    assert torch.equal(translate(pooled, 8.0, 128), pooled)

    policy = Policy(preset("tiny")).eval()
    data = StepData(store, [0, 1], policy.config.window)
    language = policy.front.language_features([t.instruction for t in store.tasks])
    windows = data.windows[:4]
    with torch.no_grad():
        clean = window_tokens(policy, data, windows, language)
        shifted = window_tokens(policy, data, windows, language, image_shift_px=8.0)
    vision = [TOKEN_LAYOUT.index("agentview"), TOKEN_LAYOUT.index("eye_in_hand")]
    others = [i for i in range(NUM_TOKENS) if i not in vision]
    assert torch.equal(shifted[:, :, others], clean[:, :, others])
    assert not torch.allclose(shifted[:, :, vision], clean[:, :, vision])
    with pytest.raises(InputError, match="train.image_shift_px"):
        dataclasses.replace(
            preset("tiny"), train=dataclasses.replace(preset("tiny").train, image_shift_px=-1.0)
        )


def test_last_switch_rows_stay_inside_their_episode():
    flips = np.array([0, 0, 1, 0, 0, 0, 1, 0, 0], dtype=bool)
    np.testing.assert_array_equal(last_switch_rows(flips, [0, 4]), [-1, -1, 2, 2, -1, -1, 6, 6, 6])


def test_gripper_hold_keeps_the_fingers_of_the_flip_for_a_prefix_of_the_steps_after_it(tmp_path):
    store = learnable_backbone_store(tmp_path / "grasp.zarr", grasp=True)
    data = StepData(store, [0, 1, 2], 4)
    rows = np.arange(store.n_steps)
    torch.manual_seed(0)
    held_rows = data.hold.held_rows(rows, max_steps=3)
    held = data.hold.hold_fingers(rows, data.proprio[rows], held_rows)
    fingers = list(proprio_columns("gripper_states"))
    others = [c for c in range(PROPRIO_WIDTH) if c not in fingers]
    assert torch.equal(held[:, others], data.proprio[:, others])
    changed = (held != data.proprio).any(dim=1).numpy()
    flip = data.hold.last_switch.numpy()
    after = rows - flip
    assert changed.any() and not changed[flip < 0].any()
    assert (after[changed] >= 1).all() and (after[changed] <= 3).all()
    assert torch.equal(held[changed][:, fingers], data.proprio[flip[changed]][:, fingers])
    for row in np.nonzero(changed)[0]:  # a held step's predecessors since the flip are held too
        assert all(changed[r] for r in range(flip[row] + 1, row))
    np.testing.assert_array_equal(np.sort(held_rows), np.nonzero(changed)[0])
    targets = np.array([[held_rows[0], 0], [1, 2]])
    weights = data.hold.loss_weights(targets, 1.0, held_rows, hold_weight=4.0)
    assert weights.tolist() == [[4.0, 1.0], [1.0, 1.0]]
    assert data.hold.loss_weights(targets, 1.0, held_rows) is None
    with pytest.raises(InputError, match="train.gripper_hold_steps"):
        dataclasses.replace(
            preset("tiny"), train=dataclasses.replace(preset("tiny").train, gripper_hold_steps=-1)
        )


def _with_dropout(config):
    return dataclasses.replace(config, decoder=dataclasses.replace(config.decoder, dropout=0.15))


def test_pretrain_loss_falls_checkpoints_and_resumes_exactly(store, tmp_path):
    straight = pretrain(_with_dropout(_config(3)), store, [0, 1, 2], tmp_path / "straight", progress=False)
    assert straight.epoch_losses[-1] < straight.epoch_losses[0] - 1.0
    assert (tmp_path / "straight" / "loss.png").stat().st_size > 1000

    pretrain(_with_dropout(_config(2)), store, [0, 1, 2], tmp_path / "resumed", progress=False)
    with pytest.raises(InputError, match="--resume"):
        pretrain(_with_dropout(_config(2)), store, [0, 1, 2], tmp_path / "resumed", progress=False)
    resumed = pretrain(
        _with_dropout(_config(3)), store, [0, 1, 2], tmp_path / "resumed", resume=True, progress=False
    )
    assert len(resumed.epoch_losses) == 3
    np.testing.assert_allclose(resumed.epoch_losses, straight.epoch_losses, rtol=1e-4)

    a, config, meta = load_checkpoint(straight.checkpoint)
    b, _, meta_b = load_checkpoint(resumed.checkpoint)
    assert meta["complete"] and meta["epoch"] == 3 and meta["seed"] == config.train.seed
    assert meta["task_names"] == ["task0", "task1", "task2"] and "optimizer" in meta
    H = torch.randn(4, config.window, NUM_TOKENS, config.embed_dim)
    assert torch.allclose(a.back.act(H), b.back.act(H), atol=1e-4)


def test_valid_steps_mask_only_the_start_padding(store):
    windows = store.window_index(np.array([0, 2, 11]), 4)  # episode of 12 steps starting at row 0
    np.testing.assert_array_equal(windows[:2], [[0, 0, 0, 0], [0, 0, 1, 2]])
    np.testing.assert_array_equal(
        valid_steps(windows), [[False, False, False, True], [False, True, True, True], [True] * 4]
    )


def test_every_step_loss_trains(store, tmp_path):
    config = _config(3)
    config = dataclasses.replace(config, train=dataclasses.replace(config.train, loss_steps="all"))
    result = pretrain(config, store, [0, 1, 2], tmp_path / "every", progress=False)
    assert result.epoch_losses[-1] < result.epoch_losses[0] - 1.0
    assert load_checkpoint(result.checkpoint)[1].train.loss_steps == "all"


def test_bad_store_is_a_clear_error(tmp_path):
    other = FeatureStore.create(
        tmp_path / "latents.zarr",
        {"latents": ArraySpec((4, 32), "float16")},
        {},
        fingerprint="x",
        language_dim=4,
    )
    with pytest.raises(InputError, match="needs proprio"):
        StepData(other, [0], 4)


def test_gripper_switches_mark_each_flip_inside_an_episode():
    gripper = np.array([-1, -1, 1, 1, -1, 1, 1, -1], dtype=np.float32)  # episodes start at rows 0 and 5
    actions = np.zeros((8, 7), np.float32)
    actions[:, 6] = gripper
    flips = gripper_switches(actions, np.array([0, 5]))
    assert flips.tolist() == [False, False, True, False, True, False, False, True]


def test_switch_weight_reweights_only_the_flip_steps(store):
    torch.manual_seed(0)
    policy = Policy(preset("tiny")).eval()
    data = StepData(store, [0, 1], policy.config.window)
    data.hold.gripper_switch[:] = False
    data.hold.gripper_switch[data.windows[0, -1]] = True
    windows = data.windows[:3]
    language = policy.front.language_features([t.instruction for t in store.tasks])
    with torch.no_grad():
        H = window_tokens(policy, data, windows, language)
        latents = policy.back.step_latents(H).flatten(0, 1)
        targets = data.actions[windows.reshape(-1)].float()
        nll = -policy.back.head(latents).log_prob(targets).reshape(windows.shape)
    valid = torch.from_numpy(valid_steps(windows))
    assert data.hold.loss_weights(windows, 1.0) is None
    weights = data.hold.loss_weights(windows, 10.0)
    assert weights[0, -1] == 10.0 and int((weights == 10.0).sum()) == int((windows == windows[0, -1]).sum())
    expected = (nll * weights)[valid].sum() / weights[valid].sum()
    with torch.no_grad():
        got = policy.back.nll(H, data.actions[windows], valid, weights)
    torch.testing.assert_close(got, expected)
    assert not torch.allclose(got, nll[valid].mean())


def test_a_store_from_before_ee_pos_is_refused_before_training(tmp_path):
    old = learnable_backbone_store(tmp_path / "backbone.zarr", episodes_per_task=1, proprio_width=9)
    with pytest.raises(InputError, match=r"backbone.zarr: its proprio vector is 9 wide.*delete it"):
        pretrain(_config(epochs=1), old, [0], tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "policy.pt").exists()


@pytest.mark.sim
def test_pipeline_pretrain_on_real_demos_then_drives_the_env(tiny_demo_dir, tmp_path, capsys):
    from eval.records import EpisodeSpec
    from eval.rollout import PolicyRunner, run_episode
    from pipeline.cli import main
    from sim.envs import make_env

    run = tmp_path / "run"
    common = ["pretrain", "--suite", "libero_object", "--data", str(tiny_demo_dir), "--tasks", "0"]
    common += ["--preset", "tiny", "--out", str(run), "--workers", "0", "--no-progress"]
    assert main([*common, "--epochs", "1"]) == 0
    assert main([*common, "--epochs", "2", "--resume"]) == 0
    assert "2 epochs" in capsys.readouterr().out
    policy, config, meta = load_checkpoint(run / "policy.pt")
    assert meta["epoch"] == 2 and len(meta["epoch_losses"]) == 2 and meta["preset"] == "tiny"
    assert meta["task_names"] == ["pick_up_the_alphabet_soup_and_place_it_in_the_basket"]
    store = FeatureStore.open(run / "backbone.zarr")
    assert store.fingerprint == policy.front.backbone_fingerprint()
    assert (run / "loss.png").exists()
    assert main([*common, "--epochs", "2"]) == 2  # exists without --resume: refused, named
    assert "--resume" in capsys.readouterr().err
    bad = [a if a != "0" else "7" for a in common]  # --tasks 7 is not a base task
    assert main([*bad, "--epochs", "1"]) == 2

    env = make_env("libero_object", 0)
    try:
        spec = EpisodeSpec(0, "libero_object", meta["task_names"][0], "base", episode=0, init_index=0, seed=0)
        record = run_episode(env, PolicyRunner(policy, config.window), spec, max_steps=3)
    finally:
        env.close()
    assert record.steps == 3
