"""The paper's Table 1 baselines, sequential and er: every part that pretraining trains keeps training in the
lifelong stages (here the head of the front, the decoder and the GMM head; the tiny preset's backbone is frozen,
so its cached features are the front's input). A tiny latent store and a backbone store of the same synthetic
demos; the latent store is the run's step index, and its latents are never read."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from synthetic_stores import empty_latent_store

from featurestore.episodes import EpisodeMeta
from featurestore.errors import InputError
from featurestore.replay import ReplayBuffer, ReplayConfig
from featurestore.schema import ArraySpec, TaskInfo
from featurestore.store import FeatureStore
from train.checkpoint import load_checkpoint, save_checkpoint, trained_front_state
from train.config import PROPRIO_WIDTH, preset
from train.lifelong.config import LIFELONG_PRESETS
from train.lifelong.data import FrontWindows, LatentWindows
from train.lifelong.rundir import LifelongRunDir
from train.lifelong.trainer import train_lifelong
from train.policy import Policy
from train.policy.front import is_pretrained_key

TASKS = ["task_a", "task_b"]
EPISODES, LENGTH = 3, 12
FRONT_HEAD = ("front.agentview_head", "front.eye_in_hand_head", "front.state_encoder", "front.language_proj")
FRONT_FILM = ("front.film_agentview", "front.film_eye_in_hand", "front.film_state")
BACK = ("back.input_norm", "back.decoder", "back.head")


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    torch.manual_seed(0)
    config = preset("tiny")
    policy = Policy(config)
    path = tmp_path_factory.mktemp("pre") / "policy.pt"
    save_checkpoint(path, policy, config, {"seed": 0})
    return config, path


def _policy(ckpt) -> Policy:
    """A fresh copy of the pretrained policy (each run trains its own)."""
    return load_checkpoint(ckpt)[0]


@pytest.fixture(scope="module")
def stores(tmp_path_factory, pretrained):
    return _stores(tmp_path_factory.mktemp("stores"), *pretrained, TASKS)


def _stores(root, config, ckpt, names: list[str]) -> tuple[FeatureStore, FeatureStore]:
    """(latent store, backbone store) of the same demos: the latents are the pretrained front's tokens of the
    backbone store's inputs. The backbone store lists its tasks in the other order and holds one more demo."""
    policy = _policy(ckpt)
    shape = tuple(policy.front.backbone_feature_shape)
    latent = empty_latent_store(root / "latents.zarr", policy)
    backbone = FeatureStore.create(
        root / "backbone.zarr",
        {
            "backbone/agentview": ArraySpec(shape, "float16"),
            "backbone/eye_in_hand": ArraySpec(shape, "float16"),
            "proprio": ArraySpec((PROPRIO_WIDTH,), "float32"),
            "actions": ArraySpec((7,), "float32"),
        },
        {"kind": "backbone"},
        fingerprint=policy.front.backbone_fingerprint(),
        language_dim=policy.front.language_dim,
    )
    rng = np.random.default_rng(0)
    instructions = [f"pick up the {name}" for name in names]
    with torch.no_grad():
        language = policy.front.language_features(instructions).float()
    data = {}
    for k, name in enumerate(names):
        for e in range(EPISODES + 1):
            av = rng.random((LENGTH, *shape), dtype=np.float32).astype(np.float16)
            av[:, : shape[0] // 2] += k  # task-specific features
            data[name, e] = {
                "backbone/agentview": av,
                "backbone/eye_in_hand": rng.random((LENGTH, *shape), dtype=np.float32).astype(np.float16),
                "proprio": rng.normal(size=(LENGTH, PROPRIO_WIDTH)).astype(np.float32),
                "actions": np.tanh(rng.normal(size=(LENGTH, 7)) + k).astype(np.float32),
            }
    for k in reversed(range(len(names))):  # other task ids than the latent store's
        tid = backbone.add_task(TaskInfo(names[k], "libero_object", instructions[k], "lifelong"), language[k])
        for e in reversed(range(EPISODES + 1)):  # other episode order, one demo more
            meta = EpisodeMeta(tid, LENGTH, f"/demos/{names[k]}_demo.hdf5", f"demo_{e}", success=True)
            backbone.append_episode(meta, data[names[k], e])
    for k, name in enumerate(names):
        with torch.no_grad():
            reference = policy.front.language_proj(language[k]).numpy()
        tid = latent.add_task(TaskInfo(name, "libero_object", instructions[k], "lifelong"), reference)
        for e in range(EPISODES):
            step = data[name, e]
            with torch.no_grad():
                tokens = policy.front.tokens(
                    torch.from_numpy(step["backbone/agentview"]).float(),
                    torch.from_numpy(step["backbone/eye_in_hand"]).float(),
                    torch.from_numpy(step["proprio"]),
                    language[k].expand(LENGTH, -1),
                )
            meta = EpisodeMeta(tid, LENGTH, f"/demos/{name}_demo.hdf5", f"demo_{e}", success=True)
            latent.append_episode(
                meta,
                {
                    "latents": tokens.numpy().astype(np.float16),
                    "proprio": step["proprio"],
                    "actions": step["actions"],
                },
            )
    return FeatureStore.open(root / "latents.zarr"), FeatureStore.open(root / "backbone.zarr")


def _raw_frames(source_file: str, demo_key: str, t: np.ndarray) -> dict[str, np.ndarray]:
    """Raw observations as a demo file holds them (only their sizes are read: the buffer accounting)."""
    n = len(t)
    return {
        "agentview_rgb": np.zeros((n, 128, 128, 3), np.uint8),
        "eye_in_hand_rgb": np.zeros((n, 128, 128, 3), np.uint8),
        "joint_states": np.zeros((n, 7)),
        "gripper_states": np.zeros((n, 2)),
        "ee_pos": np.zeros((n, 3)),
    }


RAW_STEP = 2 * 128 * 128 * 3 + PROPRIO_WIDTH * 8


def _config(algo: str, **kw):
    return dataclasses.replace(LIFELONG_PRESETS["tiny"], algo=algo, **kw)


@pytest.fixture
def no_latents(monkeypatch):
    """Fail the test if anything reads the latent store's ``latents`` (stale once the front trains)."""
    load, read = FeatureStore.load, FeatureStore.read

    def guarded(method):
        def wrapper(self, name, *args, **kwargs):
            if name == "latents":
                pytest.fail("read the store's latents")
            return method(self, name, *args, **kwargs)

        return wrapper

    monkeypatch.setattr(FeatureStore, "load", guarded(load))
    monkeypatch.setattr(FeatureStore, "read", guarded(read))


def _front(policy: Policy) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in trained_front_state(policy.front).items()}


def _pretrained_encoders(policy: Policy) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in policy.front.state_dict().items() if is_pretrained_key(k)}


def _assert_equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_sequential_trains_the_front_and_its_stage_checkpoints_restore_it(
    stores, pretrained, tmp_path, monkeypatch, no_latents
):
    from eval.workers import ActorSource, _policy_for
    from train.lifelong import trainer

    config, ckpt = pretrained
    latent, backbone = stores
    policy = _policy(ckpt)
    before, encoders = _front(policy), _pretrained_encoders(policy)
    fronts = []  # the live front at the end of each stage
    save_stage = trainer._save_stage

    def record(out, stage, policy, *args):
        fronts.append(_front(policy))
        return save_stage(out, stage, policy, *args)

    monkeypatch.setattr(trainer, "_save_stage", record)
    out = tmp_path / "run"
    summaries = train_lifelong(
        latent, policy, ckpt, _config("sequential"), out, [["task_a"], ["task_b"]], [], input_store=backbone
    )
    assert [s.current_source for s in summaries] == ["front", "front"]
    assert all(s.frames_encoded > 0 for s in summaries)
    for key in ("agentview_head.keypoint_conv.weight", "state_encoder.mlp.0.weight", "language_proj.weight"):
        assert not torch.equal(fronts[0][key], before[key]), f"{key} did not train in stage 1"
        assert not torch.equal(fronts[1][key], fronts[0][key]), f"{key} did not train in stage 2"
    _assert_equal(_pretrained_encoders(policy), encoders)  # the frozen backbone and text tower stay frozen
    for key in ("state_encoder.mean", "state_encoder.std"):  # pretraining's normalisation is kept
        assert torch.equal(fronts[1][key], before[key])

    run = LifelongRunDir(out)
    assert run.trains_front and set(run.trainable) == {*FRONT_HEAD, *FRONT_FILM, *BACK}
    assert summaries[1].trainable == run.trainable
    counts = run.meta["parameters"]
    assert counts["trainable"] == sum(p.numel() for p in policy.parameters() if p.requires_grad)
    assert counts["trainable"] + counts["frozen"] == sum(p.numel() for p in policy.parameters())
    assert (
        counts["modules"]["front.backbone"]["trainable"] == 0 < counts["modules"]["front.backbone"]["total"]
    )
    assert run.meta["input_store"] == {"url": str(backbone.url), "fingerprint": backbone.fingerprint}
    stage_json = json.loads((out / "stages" / "stage_01.json").read_text())
    assert stage_json["trainable"] == run.trainable and stage_json["parameters"] == counts
    for stage in (0, 1):
        state = run.stage_state(stage)
        _assert_equal(state["front"], fronts[stage])
        _assert_equal(_front(run.load_policy(stage)), fronts[stage])
    # the rollout loader gives each stage its own front (and the pretrained one is not used)
    source = ActorSource("run", str(out))
    for stage in (0, 1, 0):
        loaded, window = _policy_for(source, stage)
        assert window == config.window
        _assert_equal(_front(loaded), fronts[stage])
        _assert_equal(loaded.back.state_dict(), run.stage_state(stage)["back"])
        assert loaded.front.fingerprint() == run.stage_state(stage)["front_fingerprint"]


def test_er_replays_the_buffer_of_mlr_through_the_moving_front(
    stores, pretrained, tmp_path, monkeypatch, no_latents
):
    config, ckpt = pretrained
    latent, backbone = stores
    policy = _policy(ckpt)
    seen: list[np.ndarray] = []
    held_seen: list[np.ndarray] = []
    windows = FrontWindows.windows

    def spy(self, policy, index, held=None):
        seen.append(index.copy())
        held_seen.append(np.zeros(0, np.int64) if held is None else held.copy())
        return windows(self, policy, index, held)

    monkeypatch.setattr(FrontWindows, "windows", spy)
    run_config = _config("er", gripper_hold_steps=3, gripper_hold_weight=3.0)
    summaries = train_lifelong(
        latent,
        policy,
        ckpt,
        run_config,
        tmp_path / "run",
        [["task_a"], ["task_b"]],
        [],
        frame_loader=_raw_frames,
        input_store=backbone,
    )
    # the buffer is MLR's: the same kept steps for the same seed and P
    kept = ReplayBuffer.load(tmp_path / "run" / "stages" / "buffer_00.npz", store=latent).steps()
    mlr = ReplayBuffer(
        ReplayConfig(p=run_config.replay_probability, seed=run_config.seed), latent.fingerprint
    )
    mlr.add_task(latent, latent.task_id("task_a"))
    np.testing.assert_array_equal(kept, mlr.steps())
    stage2 = summaries[1]
    assert stage2.replay_steps == len(kept) and stage2.replay_source == stage2.current_source == "front"
    # every replayed window went through the front in stage 2 (batches are [B, L] windows of store steps)
    stage2_batches = seen[-stage2.optimizer_steps :]
    np.testing.assert_array_equal(
        np.intersect1d(np.concatenate([b[:, -1] for b in stage2_batches]), kept), kept
    )
    # the held fingers touch only the current task's windows: replayed ones go through the front as stored
    held = np.concatenate(held_seen[-stage2.optimizer_steps :])
    episodes = latent.episodes()
    held_tasks = {int(episodes.task_id[episodes.id == e][0]) for e in np.unique(latent.episode_of(held))}
    assert len(held) and held_tasks == {latent.task_id("task_b")}
    # ... and the front moved: its tokens of the replayed windows are not the stored latents any more, while the
    # pretrained front rebuilds them (up to float16 rounding)
    monkeypatch.undo()
    index = latent.window_index(kept, config.window)
    stored = LatentWindows(latent, config.window).windows(index)
    source = FrontWindows(latent, backbone, TASKS, config.window)
    with torch.no_grad():
        torch.testing.assert_close(source.windows(_policy(ckpt), index), stored, rtol=2e-3, atol=2e-3)
        replayed = source.windows(policy, index)
    assert (replayed - stored).abs().max() > 1e-2
    # storage: raw frames + proprio of every window step of the buffer, plus the kept steps' actions
    final = ReplayBuffer.load(tmp_path / "run" / "stages" / "buffer_01.npz", store=latent)
    sizes = final.nbytes(latent, window=config.window)
    assert stage2.buffer_bytes == sizes["window_steps"] * RAW_STEP + sizes["steps"] * 7 * 4
    assert stage2.buffer_bytes > sizes["bytes"]  # more than MLR's latents for the same buffer


def test_killed_trainable_front_run_resumes_with_identical_weights(stores, pretrained, tmp_path):
    _config_, ckpt = pretrained
    latent, backbone = stores
    stages = [["task_a"], ["task_b"]]
    kw = {"frame_loader": _raw_frames, "input_store": backbone}
    full = _policy(ckpt)
    train_lifelong(latent, full, ckpt, _config("er"), tmp_path / "full", stages, [], **kw)
    part = _policy(ckpt)
    train_lifelong(latent, part, ckpt, _config("er"), tmp_path / "part", stages[:1], [], **kw)
    # a run killed after stage 1: the same run dir, now asked for both stages, by a fresh process
    meta = json.loads((tmp_path / "part" / "run.json").read_text())
    meta["stages"], meta["lifelong_tasks"] = stages, TASKS
    meta["demo_keys"]["task_b"] = [f"demo_{e}" for e in range(EPISODES)]
    (tmp_path / "part" / "run.json").write_text(json.dumps(meta))
    resumed = _policy(ckpt)
    summaries = train_lifelong(latent, resumed, ckpt, _config("er"), tmp_path / "part", stages, [], **kw)
    assert len(summaries) == 2
    _assert_equal(resumed.state_dict(), full.state_dict())


def test_frozen_ablations_leave_the_front_bit_identical_and_read_no_input_store(stores, pretrained, tmp_path):
    _config_, ckpt = pretrained
    latent, backbone = stores
    policy = _policy(ckpt)
    front = {k: v.clone() for k, v in policy.front.state_dict().items()}
    summaries = train_lifelong(
        latent,
        policy,
        ckpt,
        _config("sequential_frozen"),
        tmp_path / "run",
        [["task_a"]],
        [],
        input_store=backbone,
    )
    _assert_equal(policy.front.state_dict(), front)
    run = LifelongRunDir(tmp_path / "run")
    assert not run.trains_front and run.meta["input_store"] is None and "front" not in run.stage_state(0)
    assert summaries[0].current_source == "latent" and set(run.trainable) == set(BACK)


def test_trainable_front_inputs_are_checked(stores, pretrained, tmp_path):
    _config_, ckpt = pretrained
    latent, backbone = stores
    policy = _policy(ckpt)
    with pytest.raises(InputError, match="--algo sequential trains the front: it needs --input-store"):
        train_lifelong(latent, policy, ckpt, _config("sequential"), tmp_path / "a", [["task_a"]], [])
    with pytest.raises(InputError, match="keeps raw data in its buffer.*--data"):
        train_lifelong(
            latent, policy, ckpt, _config("er"), tmp_path / "b", [["task_a"]], [], input_store=backbone
        )

    def missing(source_file, demo_key, t):
        raise InputError(f"raw replay: demo file {source_file} not found (pass --data DIR holding it)")

    with pytest.raises(InputError, match="not found"):  # before stage 1 trains, not after
        train_lifelong(
            latent, policy, ckpt, _config("er"), tmp_path / "d", [["task_a"]], [], missing, backbone
        )
    # a backbone store of other demonstrations (other actions for the same demo keys) is refused
    other = FeatureStore.create(
        tmp_path / "other.zarr",
        backbone.specs,
        {"kind": "backbone"},
        fingerprint=backbone.fingerprint,
        language_dim=backbone.task_language.shape[1],
    )
    tid = other.add_task(
        backbone.tasks[backbone.task_id("task_a")], np.zeros(backbone.task_language.shape[1])
    )
    for e in range(EPISODES):
        data = {
            name: np.zeros((LENGTH, *spec.shape_tail), spec.dtype) for name, spec in backbone.specs.items()
        }
        other.append_episode(EpisodeMeta(tid, LENGTH, "/demos/task_a_demo.hdf5", f"demo_{e}"), data)
    with pytest.raises(InputError, match="actions differ"):
        train_lifelong(
            latent, policy, ckpt, _config("sequential"), tmp_path / "c", [["task_a"]], [], input_store=other
        )
    with pytest.raises(InputError, match=r"task\(s\) \['task_b'\] not in the store"):
        FrontWindows(latent, other, TASKS, 8)
    # nothing was written for the refused runs
    assert not any((tmp_path / d).exists() for d in ("a", "b", "c", "d"))


def test_cli_lifelong_trains_the_front_from_the_input_store(pretrained, tmp_path, capsys):
    from pipeline.cli import main as cli_main
    from train.protocols import get_protocol, task_name

    config, ckpt = pretrained
    first = task_name(get_protocol("libero_object").lifelong[0])
    latent, backbone = _stores(tmp_path, config, ckpt, [first])
    argv = ["lifelong", "--store", str(latent.url), "--checkpoint", str(ckpt), "--algo", "sequential"]
    argv += ["--preset", "tiny", "--epochs", "1", "--stages", "1"]
    assert cli_main([*argv, "--out", str(tmp_path / "refused")]) == 2
    assert "needs --input-store" in capsys.readouterr().err
    assert cli_main([*argv, "--out", str(tmp_path / "run"), "--input-store", str(backbone.url)]) == 0
    assert "trainable: front.agentview_head" in capsys.readouterr().out
    run = LifelongRunDir(tmp_path / "run")
    assert run.trains_front and run.meta["input_store"]["url"] == str(backbone.url)
    assert "front" in run.stage_state(0)


def _files(run) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


@pytest.mark.parametrize(("algo", "then"), [("mlr", None), ("sequential_frozen", "sequential")])
def test_run_dirs_made_before_the_trainable_records_are_migrated(
    stores, pretrained, tmp_path, capsys, algo, then
):
    """A format-2 run made before run.json recorded what trains (then every algorithm froze the front; the
    ``sequential`` of that time is ``sequential_frozen`` now) is refused with `pipeline migrate`; migrated, it
    is byte for byte the directory this code writes (what trains counted on its pretrained policy, the algorithm
    renamed), and resumes."""
    from run_dir_v2 import rewrite_as_v2

    from pipeline.cli import main as cli_main

    _config_, ckpt = pretrained
    latent, _backbone = stores
    run = tmp_path / "run"
    train_lifelong(latent, _policy(ckpt), ckpt, _config(algo), run, [["task_a"]], [])
    current = _files(run)
    rewrite_as_v2(run, algo=then)
    with pytest.raises(InputError, match=rf"{run}: .*format version 2.*`pipeline migrate {run}`"):
        train_lifelong(latent, _policy(ckpt), ckpt, _config(algo), run, [["task_a"]], [])
    assert cli_main(["migrate", str(run)]) == 0
    assert "lifelong run directory upgraded (3 files)" in capsys.readouterr().out
    assert _files(run) == current
    assert len(train_lifelong(latent, _policy(ckpt), ckpt, _config(algo), run, [["task_a"]], [])) == 1
