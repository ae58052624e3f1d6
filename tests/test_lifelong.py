"""Lifelong trainer on a tiny store: every frozen-front algorithm runs two stages, the front stays frozen, MLR
touches no raw data, replay fractions and stage resume behave. The trainable-front baselines (sequential, er):
tests/test_lifelong_front.py."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic_stores import empty_latent_store

from featurestore.episodes import EpisodeMeta
from featurestore.replay import ReplayBuffer
from featurestore.schema import TaskInfo
from featurestore.store import FeatureStore
from featurestore.windows import valid_steps
from pipeline.cli import main as cli_main
from train.checkpoint import save_checkpoint
from train.config import PROPRIO_WIDTH, preset
from train.lifelong.algorithms import ALGORITHMS
from train.lifelong.config import LIFELONG_PRESETS
from train.lifelong.rundir import LifelongRunDir
from train.lifelong.summary import StageSummary
from train.lifelong.trainer import train_lifelong
from train.policy import NUM_TOKENS, Policy, proprio_from_obs
from train.protocols import get_protocol, task_name

TASKS = ["task_a", "task_b", "task_c"]
EPISODES_PER_TASK, LENGTH = 3, 12


@pytest.fixture(scope="module")
def tiny_policy_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    config = preset("tiny")
    policy = Policy(config)
    path = tmp_path_factory.mktemp("pre") / "pretrain.pt"
    save_checkpoint(path, policy, config, {"seed": 0})
    return policy, config, path


def _make_store(url, policy, config, tasks=TASKS, suite="libero_object") -> FeatureStore:
    E = config.embed_dim
    store = empty_latent_store(url, policy)
    rng = np.random.default_rng(0)
    for k, name in enumerate(tasks):
        language = rng.normal(size=E).astype(np.float32)
        tid = store.add_task(TaskInfo(name, suite, f"do {name}", "lifelong"), language)
        for e in range(EPISODES_PER_TASK):
            latents = rng.normal(size=(LENGTH, NUM_TOKENS, E)).astype(np.float16)
            latents[:, 0] += k  # task-specific agent-view direction
            latents[:, 3] = language
            actions = np.tanh(rng.normal(size=(LENGTH, 7))).astype(np.float32)
            proprio = rng.normal(size=(LENGTH, PROPRIO_WIDTH)).astype(np.float32)
            meta = EpisodeMeta(tid, LENGTH, f"/nowhere/{name}_demo.hdf5", f"demo_{e}", success=True)
            store.append_episode(meta, {"latents": latents, "proprio": proprio, "actions": actions})
    return store


def _raw_frames(source_file: str, demo_key: str, t: np.ndarray) -> dict[str, np.ndarray]:
    """Deterministic raw frames: the same (file, demo, t) always gives the same observation."""
    out = {"agentview_rgb": [], "eye_in_hand_rgb": [], "joint_states": [], "gripper_states": [], "ee_pos": []}
    for step in t:
        rng = np.random.default_rng([len(source_file), int(demo_key.split("_")[1]), int(step)])
        out["agentview_rgb"].append(rng.integers(0, 255, (128, 128, 3), dtype=np.uint8))
        out["eye_in_hand_rgb"].append(rng.integers(0, 255, (128, 128, 3), dtype=np.uint8))
        out["joint_states"].append(rng.normal(size=7))
        out["gripper_states"].append(rng.normal(size=2))
        out["ee_pos"].append(rng.normal(size=3))
    return {k: np.stack(v) for k, v in out.items()}


def _config(algo: str, **kw):
    return dataclasses.replace(LIFELONG_PRESETS["tiny"], algo=algo, **kw)


FROZEN_FRONT = sorted(name for name, cls in ALGORITHMS.items() if not cls.trains_front)


def test_algorithm_names_follow_the_papers_table():
    """sequential and er are the paper's Table 1 baselines (the front trains); the frozen-front ablations keep
    their own names."""
    assert {n for n, c in ALGORITHMS.items() if c.trains_front} == {"sequential", "er"}
    assert FROZEN_FRONT == [
        "er_frozen",
        "ewc",
        "m2distill",
        "mlr",
        "mlr_ifa",
        "multitask",
        "sequential_frozen",
    ]
    assert ALGORITHMS["er"].raw_buffer and ALGORITHMS["er_frozen"].raw_buffer
    assert not ALGORITHMS["mlr"].raw_buffer


def test_a_module_dropped_in_the_algorithms_folder_is_an_algo_choice(tmp_path):
    """Discovery, not a hand-kept list: a module in a folder of the package registers its class, and
    `pipeline lifelong --algo` offers it (the package loaded with a second folder, in a fresh process)."""
    import subprocess
    import sys

    (tmp_path / "dropped.py").write_text(
        "from train.lifelong.algorithms.base import LifelongAlgorithm\n"
        "from train.lifelong.algorithms.registry import register\n\n\n"
        "@register\nclass Dropped(LifelongAlgorithm):\n    name = 'dropped'\n"
    )
    package = Path(__file__).resolve().parent.parent / "train" / "lifelong" / "algorithms"
    code = (
        "import importlib.util, sys\n"
        "import train.lifelong\n"
        f"spec = importlib.util.spec_from_file_location('train.lifelong.algorithms', {str(package / '__init__.py')!r},"
        f" submodule_search_locations=[{str(package)!r}, {str(tmp_path)!r}])\n"
        "module = importlib.util.module_from_spec(spec)\n"
        "sys.modules[spec.name] = module\n"
        "spec.loader.exec_module(module)\n"
        "from pipeline.cli import main\n"
        "assert 'dropped' in module.ALGORITHMS and 'mlr_ifa' in module.ALGORITHMS\n"
        "sys.exit(main(['lifelong', '--help']))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "dropped" in result.stdout


def test_every_module_of_the_algorithms_folder_is_imported():
    import pkgutil
    import sys

    import train.lifelong.algorithms as package

    modules = {f"{package.__name__}.{m.name}" for m in pkgutil.iter_modules(package.__path__)}
    assert modules <= set(sys.modules)
    assert {cls.__module__ for cls in ALGORITHMS.values()} <= modules


@pytest.mark.parametrize("algo", FROZEN_FRONT)
def test_two_stage_run_writes_checkpoints_and_keeps_front_frozen(
    algo, tmp_path, tiny_policy_ckpt, monkeypatch
):
    policy, config, ckpt = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    front_before = {k: v.clone() for k, v in policy.front.state_dict().items()}
    if algo != "er_frozen":  # latent replay must never open an HDF5 file or decode an image
        import h5py

        monkeypatch.setattr(h5py, "File", lambda *a, **k: pytest.fail("opened an HDF5 file"))
    loader = _raw_frames if algo == "er_frozen" else (lambda *a: pytest.fail("read raw frames"))
    summaries = train_lifelong(
        store,
        policy,
        ckpt,
        _config(algo),
        tmp_path / "run",
        [["task_a"], ["task_b"]],
        [],
        frame_loader=loader,
    )
    assert [s.new_tasks for s in summaries] == [["task_a"], ["task_b"]]
    for key, value in policy.front.state_dict().items():
        assert torch.equal(value, front_before[key]), f"front weight {key} changed"
    run = LifelongRunDir(tmp_path / "run")
    assert [s.index for s in run.stages] == [0, 1] and run.tasks_learned_by(1) == ["task_a", "task_b"]
    assert run.load_policy(1).back.state_dict().keys() == policy.back.state_dict().keys()
    assert not run.trains_front and "front" not in run.stage_state(1)
    assert sorted(run.trainable) == ["back.decoder", "back.head", "back.input_norm"]
    assert summaries[1].trainable == run.trainable
    assert run.meta["parameters"]["trainable"] == sum(
        p.numel() for p in policy.back.parameters() if p.requires_grad
    )
    stage2 = summaries[1]
    if ALGORITHMS[algo].replay_source is not None:
        assert 0 < stage2.replay_steps < EPISODES_PER_TASK * LENGTH
        assert stage2.buffer_bytes > 0
    else:
        assert stage2.replay_steps == 0
    if algo == "er_frozen":
        assert stage2.frames_encoded > 0
        # raw replay keeps each window step's frames + proprio (as _raw_frames returns them), not its latents
        buffer = ReplayBuffer.load(tmp_path / "run" / "stages" / "buffer_01.npz", store=store)
        sizes = buffer.nbytes(store, window=config.window)
        raw_step = 2 * 128 * 128 * 3 + PROPRIO_WIDTH * 8
        assert stage2.buffer_bytes == sizes["window_steps"] * raw_step + sizes["steps"] * 7 * 4
        assert stage2.buffer_bytes > sizes["bytes"]
    if algo == "mlr_ifa":
        assert stage2.ifa_pairs == [["task_a", "task_b"]]  # the only old-new pair is in the top 50%
        assert stage2.epoch_extra_losses["ifa"][-1] is not None
        assert summaries[0].ifa_pairs == []  # no old task yet: trained without IFA
    if algo == "multitask":
        assert stage2.current_steps == 2 * EPISODES_PER_TASK * LENGTH


def test_every_step_loss_with_replay_and_ifa(tmp_path, tiny_policy_ckpt):
    policy, config, ckpt = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    summaries = train_lifelong(
        store,
        policy,
        ckpt,
        _config("mlr_ifa", loss_steps="all", gripper_hold_steps=3, gripper_hold_weight=3.0),
        tmp_path / "run",
        [["task_a"], ["task_b"]],
        [],
    )
    assert summaries[1].replay_steps > 0 and summaries[1].epoch_extra_losses["ifa"][-1] is not None
    assert all(np.isfinite(s.epoch_bc_loss).all() for s in summaries)
    recorded = LifelongRunDir(tmp_path / "run").config
    assert (recorded["loss_steps"], recorded["gripper_hold_steps"], recorded["gripper_hold_weight"]) == (
        "all",
        3,
        3.0,
    )


def test_a_fixed_batch_mix_sets_each_batchs_replayed_fraction(tmp_path, tiny_policy_ckpt):
    """``batch_mix="fixed"`` at ``replay_share=0.5``: stage 2's batches are half replayed (LIBERO's ER) and its epochs pass over the new
    task's windows, so its step count follows them; stage 1, without a buffer, is the pooled run's."""
    policy, config, ckpt = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    stages = [["task_a"], ["task_b"]]
    pooled = train_lifelong(
        store, copy.deepcopy(policy), ckpt, _config("mlr"), tmp_path / "pooled", stages, []
    )
    shared = train_lifelong(
        store, copy.deepcopy(policy), ckpt, _config("mlr", batch_mix="fixed"), tmp_path / "shared", stages, []
    )
    assert shared[0].epoch_bc_loss == pooled[0].epoch_bc_loss
    stage2, batch = shared[1], LIFELONG_PRESETS["tiny"].batch_size
    assert stage2.epoch_replay_share == pytest.approx([0.5] * len(stage2.epoch_replay_share), abs=0.1)
    assert stage2.optimizer_steps == LIFELONG_PRESETS["tiny"].epochs * int(
        np.ceil(stage2.current_steps / (batch // 2))
    )
    assert LifelongRunDir(tmp_path / "shared").config["batch_mix"] == "fixed"


def _overwrite_actions(url, actions: np.ndarray) -> None:
    """Write ``actions`` (NaN allowed) around the store's writer, which refuses them, and record their checksums:
    readers refuse data that differs from what was committed (docs/reliability.md)."""
    from featurestore import integrity

    store = FeatureStore.open(url, mode="a")
    store.array("actions")[:] = actions
    eps, sums, column = store.episodes(), store.checksums, list(store.specs).index("actions")
    for i, start, n in zip(eps.id, eps.start, eps.length, strict=True):
        sums[i, column] = integrity.checksum(actions[start : start + n])
    store.record_checksums(eps.id.tolist(), sums[eps.id])


@pytest.mark.parametrize("algo", ["er_frozen", "mlr", "mlr_ifa"])
def test_replayed_windows_supervise_only_the_actions_the_buffer_holds(algo, tmp_path, tiny_policy_ckpt):
    """The buffer is B = {(H_n, a_n)}: an old task's actions outside it are poisoned with NaN in the store and
    stage 2 still trains to finite losses and weights; poisoning one action inside it makes the loss NaN."""
    import copy
    import shutil

    policy, config, ckpt = tiny_policy_ckpt
    policy = copy.deepcopy(policy)  # the poisoned run leaves NaN weights behind
    url = tmp_path / "store.zarr"
    store = _make_store(url, policy, config)
    loader = _raw_frames if algo == "er_frozen" else None
    run_config = _config(algo, loss_steps="all")  # current-task windows keep the every-step loss
    train_lifelong(
        store, policy, ckpt, run_config, tmp_path / "stage1", [["task_a"]], [], frame_loader=loader
    )
    kept = ReplayBuffer.load(tmp_path / "stage1" / "stages" / "buffer_00.npz", store=store).steps()
    excluded = np.setdiff1d(store.steps_of(task_ids=[store.task_id("task_a")]), kept)
    windows = store.window_index(kept, config.window)
    assert np.isin(excluded, windows[valid_steps(windows)]).any()  # the kept windows do reach them
    clean = store.array("actions")[:]

    def second_stage(poisoned: np.ndarray, out: str) -> StageSummary:
        actions = clean.copy()
        actions[poisoned] = np.nan
        _overwrite_actions(url, actions)
        shutil.copytree(tmp_path / "stage1" / "stages", tmp_path / out / "stages")  # stage 1 is resumed
        summaries = train_lifelong(
            FeatureStore.open(url),
            policy,
            ckpt,
            run_config,
            tmp_path / out,
            [["task_a"], ["task_b"]],
            [],
            frame_loader=loader,
        )
        assert summaries[1].replay_steps == len(kept)
        return summaries[1]

    summary = second_stage(excluded, "excluded")
    assert np.isfinite(summary.epoch_bc_loss).all()
    assert all(torch.isfinite(p).all() for p in policy.back.parameters())  # so were the gradients
    summary = second_stage(np.append(excluded, kept[len(kept) // 2]), "included")
    assert not np.isfinite(summary.epoch_bc_loss).all()


def test_batch_loss_weighs_each_window_once(tiny_policy_ckpt, tmp_path):
    """Mixed batch: current windows on every step, replayed ones on their last step, one weight per window."""
    from train.lifelong.data import LatentWindows
    from train.lifelong.trainer import batch_bc_loss, bc_targets

    policy, config, _ = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    latent = LatentWindows(store, config.window)
    index = store.window_index(np.array([1, 5, 9, LENGTH + 2, LENGTH + 7]), config.window)
    replay = np.array([False, True, False, True, False])
    H = latent.windows(index)
    targets = bc_targets(index, replay, "all", latent)
    assert [t.actions.shape[:2] for t in targets] == [(3, config.window), (2, 7)]
    policy.back.eval()
    with torch.no_grad():
        loss, latents, heads = batch_bc_loss(policy.back, H, targets)
        current = policy.back.bc_loss(H[~replay], latent.actions(index[~replay]), valid_steps(index[~replay]))
        replayed = policy.back.bc_loss(H[replay], latent.actions(index[replay, -1]))
        torch.testing.assert_close(loss, (3 * current[0] + 2 * replayed[0]) / 5)
        torch.testing.assert_close(latents, policy.back.step_latents(H))
        # the head's rows are the targets the loss scored: every valid step of a current window, the last of a
        # replayed one, each addressed by (window, step)
        assert len(heads.window) == int(valid_steps(index[~replay]).sum()) + int(replay.sum())
        assert set(heads.window[heads.step < config.window - 1].tolist()) <= set(np.flatnonzero(~replay))
        torch.testing.assert_close(heads.gmm.means, policy.back.head(latents[heads.window, heads.step]).means)


def test_an_algorithm_sees_the_windows_and_the_heads_the_bc_loss_scored(tmp_path, tiny_policy_ckpt):
    """``Batch`` carries the back's inputs and outputs of the BC pass, with grad, replayed windows marked."""
    from train.lifelong.algorithms.base import Batch
    from train.lifelong.algorithms.mlr import LatentReplay

    seen: list[Batch] = []

    class Spy(LatentReplay):
        name = "spy"

        def observe(self, batch: Batch) -> None:
            seen.append(batch)

    ALGORITHMS["spy"] = Spy
    try:
        policy, config, ckpt = tiny_policy_ckpt
        store = _make_store(tmp_path / "store.zarr", policy, config)
        train_lifelong(store, policy, ckpt, _config("spy"), tmp_path / "run", [["task_a"], ["task_b"]], [])
    finally:
        del ALGORITHMS["spy"]
    batch = seen[-1]
    B = len(batch.tasks)
    assert batch.windows.shape == (B, config.window, NUM_TOKENS, config.embed_dim)
    assert batch.step_latents.shape == (B, config.window, config.embed_dim) and batch.g.shape[0] == B
    assert batch.heads.gmm.means.requires_grad and len(batch.heads.window) == len(batch.heads.gmm.means)
    assert any(bool(b.is_replay.any()) for b in seen)
    replayed = [b for b in seen if b.is_replay.any()][0]
    rows = replayed.heads.window[replayed.is_replay[replayed.heads.window]]
    steps = replayed.heads.step[replayed.is_replay[replayed.heads.window]]
    assert len(rows) == int(replayed.is_replay.sum()) and bool((steps == config.window - 1).all())


def test_held_fingers_rebuild_only_the_state_token_of_the_held_steps(tiny_policy_ckpt, tmp_path):
    """Pretraining's held fingers on store latents: a held step's state token is the frozen front's token of its
    proprio with the fingers of the last flip; every other token and step is the stored one; the held steps of
    current windows weigh the hold weight, replayed windows keep weight 1."""
    from train.config import proprio_columns
    from train.lifelong.data import LatentWindows
    from train.lifelong.trainer import bc_targets
    from train.policy import STATE_TOKEN

    policy, config, _ = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    latent = LatentWindows(store, config.window, proprio=True)
    index = store.window_index(np.arange(store.n_steps), config.window)
    torch.manual_seed(0)
    held = latent.hold.held_rows(np.unique(index), max_steps=3)
    assert len(held)
    with torch.no_grad():
        language = policy.front.language_features([t.instruction for t in store.tasks])
    H = latent.windows(index)
    got = latent.with_held_fingers(policy.front, index, H, held, language)
    is_held = torch.from_numpy(np.isin(index, held))
    others = [m for m in range(NUM_TOKENS) if m != STATE_TOKEN]
    assert torch.equal(got[:, :, others], H[:, :, others])
    assert torch.equal(got[~is_held], H[~is_held])
    row = int(held[0])
    proprio = torch.from_numpy(store.read("proprio", np.array([row, int(latent.hold.last_switch[row])])))
    fingers = list(proprio_columns("gripper_states"))
    proprio[0, fingers] = proprio[1, fingers]
    task = store.episodes().task_id[store.episodes().id == store.episode_of(np.array([row]))[0]]
    with torch.no_grad():
        expected = policy.front.state_token(proprio[:1], language[int(task[0])][None]).half().float()
    b, t = np.argwhere(index == row)[0]
    torch.testing.assert_close(got[b, t, STATE_TOKEN], expected[0])
    replay = np.zeros(len(index), dtype=bool)
    replay[::2] = True
    current, replayed = bc_targets(index, replay, "all", latent, held, hold_weight=3.0)
    target_rows = index[~replay]
    np.testing.assert_array_equal(current.weights.numpy() == 3.0, np.isin(target_rows, held))
    assert replayed.weights is None


def test_held_fingers_need_a_store_with_proprio(tiny_policy_ckpt, tmp_path):
    from featurestore.errors import InputError
    from featurestore.schema import ArraySpec
    from train.lifelong.data import LatentWindows

    policy, config, _ = tiny_policy_ckpt
    E = config.embed_dim
    store = FeatureStore.create(
        tmp_path / "old.zarr",
        {"latents": ArraySpec((NUM_TOKENS, E), "float16"), "actions": ArraySpec((7,), "float32")},
        {"kind": "latents"},
        fingerprint=policy.front.fingerprint(),
        language_dim=E,
    )
    with pytest.raises(InputError, match=r"old\.zarr.*no proprio.*--gripper-hold-steps 0"):
        LatentWindows(store, config.window, proprio=True)
    LatentWindows(store, config.window)  # without the hold it is still readable


def test_replay_keeps_about_p_of_each_finished_task(tmp_path, tiny_policy_ckpt):
    policy, config, ckpt = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    train_lifelong(
        store,
        policy,
        ckpt,
        _config("mlr", epochs=1),
        tmp_path / "run",
        [["task_a"], ["task_b"], ["task_c"]],
        [],
    )
    summary = json.loads((tmp_path / "run" / "stages" / "stage_02.json").read_text())
    per_task = EPISODES_PER_TASK * LENGTH
    assert summary["replay_steps"] == pytest.approx(2 * 0.5 * per_task, abs=0.25 * per_task)


def test_killed_run_resumes_at_last_finished_stage_with_identical_weights(tmp_path, tiny_policy_ckpt):
    policy, config, ckpt = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    stages = [["task_a"], ["task_b"]]
    pretrained = {k: v.clone() for k, v in policy.back.state_dict().items()}
    train_lifelong(store, policy, ckpt, _config("mlr_ifa"), tmp_path / "full", stages, [])
    full = {k: v.clone() for k, v in policy.back.state_dict().items()}

    policy.back.load_state_dict(pretrained)
    train_lifelong(store, policy, ckpt, _config("mlr_ifa"), tmp_path / "part", stages[:1], [])
    # simulate a run killed after stage 1: same run dir, now asked for both stages
    meta = json.loads((tmp_path / "part" / "run.json").read_text())
    meta["stages"], meta["lifelong_tasks"] = stages, ["task_a", "task_b"]
    meta["demo_keys"]["task_b"] = [f"demo_{e}" for e in range(EPISODES_PER_TASK)]
    (tmp_path / "part" / "run.json").write_text(json.dumps(meta))
    policy.back.load_state_dict(pretrained)
    summaries = train_lifelong(store, policy, ckpt, _config("mlr_ifa"), tmp_path / "part", stages, [])
    assert len(summaries) == 2
    for key, value in policy.back.state_dict().items():
        assert torch.allclose(value, full[key]), key


def test_changed_settings_in_existing_run_dir_are_refused(tmp_path, tiny_policy_ckpt):
    from featurestore.errors import InputError

    policy, config, ckpt = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    train_lifelong(store, policy, ckpt, _config("mlr", epochs=1), tmp_path / "run", [["task_a"]], [])
    with pytest.raises(InputError, match="different settings"):
        train_lifelong(store, policy, ckpt, _config("mlr", epochs=2), tmp_path / "run", [["task_a"]], [])


def test_raw_replay_rebuilds_the_stored_latent_windows(tmp_path, tiny_policy_ckpt):
    """With the front frozen, ER's re-encoded windows equal MLR's stored ones up to float16 rounding."""
    from train.lifelong.data import LatentWindows, RawFrameWindows

    policy, config, _ = tiny_policy_ckpt
    store = empty_latent_store(tmp_path / "store.zarr", policy)
    with torch.no_grad():
        language = policy.front.language_features([f"do {name}" for name in TASKS[:2]])
        for tid, name in enumerate(TASKS[:2]):
            store.add_task(
                TaskInfo(name, "libero_object", f"do {name}", "lifelong"),
                np.zeros(config.embed_dim, np.float32),
            )
            for e in range(2):
                source = f"/demos/{name}_demo.hdf5"
                obs = _raw_frames(source, f"demo_{e}", np.arange(LENGTH))
                tokens = policy.front.encode_step(
                    {k: torch.from_numpy(v) for k, v in obs.items()}, language[tid].expand(LENGTH, -1)
                )
                meta = EpisodeMeta(tid, LENGTH, source, f"demo_{e}", success=True)
                actions = np.zeros((LENGTH, 7), np.float32)
                data = {
                    "latents": tokens.numpy().astype(np.float16),
                    "proprio": proprio_from_obs(obs).numpy(),
                    "actions": actions,
                }
                store.append_episode(meta, data)
    steps = np.array([0, 5, LENGTH + 1, 3 * LENGTH - 1])  # window starts padded, mid-episode and last steps
    index = store.window_index(steps, config.window)
    stored = LatentWindows(store, config.window).windows(index)
    raw = RawFrameWindows(store, policy.front, _raw_frames, language).windows(index)
    assert raw.shape == stored.shape
    torch.testing.assert_close(raw, stored, rtol=2e-3, atol=2e-3)


def test_cli_tasks_limit_the_protocol_to_the_tasks_kept(tmp_path, tiny_policy_ckpt):
    """LIBERO-GOAL without its stove task (no scripted expert): `--tasks` drops its stage; without it the
    run is refused before anything is written."""
    policy, config, ckpt = tiny_policy_ckpt
    goal = get_protocol("libero_goal")
    base = [task_name(t) for t in goal.base if t.index in (1, 2, 4)]
    lifelong = [task_name(t) for t in goal.lifelong if t.index != 7]
    store = _make_store(str(tmp_path / "goal.zarr"), policy, config, tasks=lifelong, suite="libero_goal")
    argv = ["lifelong", "--store", str(store.url), "--checkpoint", str(ckpt), "--algo", "mlr"]
    argv += ["--suite", "libero_goal", "--preset", "tiny", "--epochs", "1"]
    out = tmp_path / "run"
    assert cli_main([*argv, "--out", str(out)]) == 2
    assert not out.exists()  # nothing written: the retry below is not refused as another run's directory
    assert cli_main([*argv, "--out", str(out), "--tasks", ",".join(base + lifelong)]) == 0
    run = LifelongRunDir(out)
    assert run.meta["stages"] == [[t] for t in lifelong] and run.base_tasks == base
    assert [s.new_tasks for s in run.stages] == [[t] for t in lifelong]
    # what the lifelong tasks trained on: the store's demo counts and demos per task
    assert run.meta["demos"] == store.attrs["demos"] == {"base": None, "lifelong": None}
    assert run.meta["demo_keys"] == {t: [f"demo_{e}" for e in range(EPISODES_PER_TASK)] for t in lifelong}


def _back_weights(policy: Policy) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in policy.back.state_dict().items()}


def _two_stages_each(algos, store, tiny_policy_ckpt, tmp_path):
    """Per algorithm, from the same pretrained back, two stages (task_a, task_b): (stage 1's back, the final
    back, the stage summaries)."""
    from train.lifelong.rundir import read_stage_checkpoint, stage_checkpoint_path

    policy, _, ckpt = tiny_policy_ckpt
    pretrained = _back_weights(policy)
    ends = {}
    for algo in algos:
        policy.back.load_state_dict(pretrained)
        summaries = train_lifelong(
            store, policy, ckpt, _config(algo), tmp_path / algo, [["task_a"], ["task_b"]], []
        )
        first = read_stage_checkpoint(stage_checkpoint_path(tmp_path / algo, 0))["back"]
        ends[algo] = (first, _back_weights(policy), summaries)
    return ends


def test_ewc_pulls_the_second_stage_toward_the_first_stages_weights(tmp_path, tiny_policy_ckpt):
    """No penalty in stage 1 (the same weights as sequential_frozen, i.e. mlr without replay); in stage 2 the
    Fisher-weighted drift from stage 1's weights is far smaller than sequential_frozen's; the anchor and Fisher
    travel in the stage checkpoint; only ewc runs record their settings."""
    from train.lifelong.rundir import read_stage_checkpoint, stage_checkpoint_path

    policy, config, ckpt = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    ends = _two_stages_each(("ewc", "sequential_frozen"), store, tiny_policy_ckpt, tmp_path)
    for key, value in ends["ewc"][0].items():
        assert torch.equal(value, ends["sequential_frozen"][0][key]), key
    summaries = ends["ewc"][2]
    assert all(x is None for x in summaries[0].epoch_extra_losses["ewc"])
    assert all(x is not None and x > 0 for x in summaries[1].epoch_extra_losses["ewc"])
    state = read_stage_checkpoint(stage_checkpoint_path(tmp_path / "ewc", 0))["algorithm"]
    anchor = {k.split(".", 1)[1]: v for k, v in state.items() if k.startswith("anchor.")}
    fisher = {k.split(".", 1)[1]: v for k, v in state.items() if k.startswith("fisher.")}
    assert anchor.keys() == fisher.keys() == {n for n, p in policy.back.named_parameters() if p.requires_grad}
    assert all(torch.equal(anchor[n], ends["ewc"][0][n]) for n in anchor)
    assert all(bool((f >= 0).all()) for f in fisher.values()) and any(bool(f.any()) for f in fisher.values())

    def drift(weights: dict[str, torch.Tensor]) -> float:
        return float(sum((fisher[n] * (weights[n] - anchor[n]) ** 2).sum() for n in anchor))

    assert drift(ends["ewc"][1]) < 0.5 * drift(ends["sequential_frozen"][1])
    assert "ewc" not in LifelongRunDir(tmp_path / "sequential_frozen").config
    assert LifelongRunDir(tmp_path / "ewc").config["ewc"] == {"strength": 5e4, "gamma": 0.9}


@pytest.mark.parametrize("algo", ["ewc", "m2distill"])
def test_penalised_algorithms_resume_bit_identical_from_their_stage_checkpoints(
    algo, tmp_path, tiny_policy_ckpt
):
    """ewc reads its anchor and Fisher from the last stage checkpoint; m2distill's teacher is the back restored
    from it."""
    policy, config, ckpt = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    stages = [["task_a"], ["task_b"], ["task_c"]]
    pretrained = _back_weights(policy)
    train_lifelong(store, policy, ckpt, _config(algo), tmp_path / "full", stages, [])
    full = _back_weights(policy)
    # killed after stage 2: the resumed third stage starts from stage 2's checkpoint
    policy.back.load_state_dict(pretrained)
    train_lifelong(store, policy, ckpt, _config(algo), tmp_path / "part", stages[:2], [])
    meta = json.loads((tmp_path / "part" / "run.json").read_text())
    meta["stages"], meta["lifelong_tasks"] = stages, [s[0] for s in stages]
    meta["demo_keys"]["task_c"] = [f"demo_{e}" for e in range(EPISODES_PER_TASK)]
    (tmp_path / "part" / "run.json").write_text(json.dumps(meta))
    policy.back.load_state_dict(pretrained)
    train_lifelong(store, policy, ckpt, _config(algo), tmp_path / "part", stages, [])
    for key, value in policy.back.state_dict().items():
        assert torch.equal(value, full[key]), key


def test_m2distill_keeps_the_replayed_windows_latents_near_the_previous_stages(tmp_path, tiny_policy_ckpt):
    """Stage 1 has no buffer, so no term (the same weights as mlr); stage 2 distils the stage-1 back on the
    replayed windows, whose decoder latents end closer to stage 1's than mlr leaves them."""
    from train.lifelong.data import LatentWindows

    policy, config, ckpt = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    ends = _two_stages_each(("m2distill", "mlr"), store, tiny_policy_ckpt, tmp_path)
    for key, value in ends["m2distill"][0].items():
        assert torch.equal(value, ends["mlr"][0][key]), key
    summaries = ends["m2distill"][2]
    terms = summaries[1].epoch_extra_losses
    assert list(terms) == ["distill_latent", "distill_policy"]
    assert all(x is None for means in summaries[0].epoch_extra_losses.values() for x in means)
    assert all(x is not None for means in terms.values() for x in means)
    kept = ReplayBuffer.load(tmp_path / "m2distill" / "stages" / "buffer_00.npz", store=store).steps()
    H = LatentWindows(store, config.window).windows(store.window_index(kept, config.window))

    def latents(weights: dict[str, torch.Tensor]) -> torch.Tensor:
        policy.back.load_state_dict(weights)
        policy.back.eval()
        with torch.no_grad():
            return policy.back.step_latents(H)

    before = latents(ends["m2distill"][0])
    drift = {algo: float(((latents(end[1]) - before) ** 2).mean()) for algo, end in ends.items()}
    assert drift["m2distill"] < 0.5 * drift["mlr"], drift
    assert LifelongRunDir(tmp_path / "m2distill").config["m2distill"]["samples"] == 8
    assert "m2distill" not in LifelongRunDir(tmp_path / "mlr").config


def test_ewc_from_the_cli_and_in_a_planned_run(tmp_path, tiny_policy_ckpt):
    from pipeline.run import RunConfig, plan_stages

    policy, config, ckpt = tiny_policy_ckpt
    lifelong = [task_name(t) for t in get_protocol("libero_object").lifelong]
    store = _make_store(tmp_path / "store.zarr", policy, config, tasks=lifelong)
    argv = [
        "lifelong",
        "--store",
        str(store.url),
        "--checkpoint",
        str(ckpt),
        "--algo",
        "ewc",
        "--preset",
        "tiny",
    ]
    argv += ["--epochs", "1", "--stages", "2", "--ewc-lambda", "10", "--out", str(tmp_path / "run")]
    assert cli_main(argv) == 0
    run = LifelongRunDir(tmp_path / "run")
    assert run.config["ewc"] == {"strength": 10.0, "gamma": 0.9}
    assert [s.index for s in run.stages] == [0, 1] and set(run.stage_state(1)["algorithm"])
    planned = {s.name: s for s in plan_stages(RunConfig(algos=("ewc",), seeds=(0,)))}
    assert planned["lifelong:ewc:seed0"].config.lifelong.algo == "ewc"


def _files(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("algo", ["mlr_ifa", "ewc"])
def test_a_version_1_run_dir_is_refused_then_migrated_to_what_this_code_writes(
    algo, tmp_path, tiny_policy_ckpt, capsys
):
    """A run directory in format 1 (``epoch_ifa_loss``, no version) is refused with the command that upgrades
    it; `pipeline migrate` on a directory of runs turns it, file for file and byte for byte, into the directory
    this code writes, a second time changes nothing, and the run then resumes bit-identical to an uninterrupted
    one."""
    from run_dir_v1 import rewrite_as_v1

    from featurestore.errors import InputError

    policy, config, ckpt = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    stages = [["task_a"], ["task_b"], ["task_c"]]
    pretrained = _back_weights(policy)
    train_lifelong(store, policy, ckpt, _config(algo), tmp_path / "full", stages, [])
    full = _back_weights(policy)
    part = tmp_path / "out" / "lifelong" / f"{algo}_seed0"
    policy.back.load_state_dict(pretrained)
    summaries = train_lifelong(store, policy, ckpt, _config(algo), part, stages[:2], [])
    assert set(summaries[1].epoch_extra_losses) == set(ALGORITHMS[algo].loss_terms)
    current = _files(part)
    rewrite_as_v1(part)
    assert "epoch_ifa_loss" in json.loads((part / "stages" / "stage_01.json").read_text())
    with pytest.raises(InputError, match=rf"{part}: .*format version 1.*`pipeline migrate {part}`"):
        train_lifelong(store, policy, ckpt, _config(algo), part, stages[:2], [])

    assert cli_main(["migrate", str(tmp_path / "out")]) == 0
    assert "upgraded (5 files)" in capsys.readouterr().out  # 2 summaries, 2 checkpoints, run.json
    assert _files(part) == current
    assert cli_main(["migrate", str(part)]) == 0 and "already current" in capsys.readouterr().out
    assert _files(part) == current

    meta = json.loads((part / "run.json").read_text())  # killed after stage 2, now asked for all three
    meta["stages"], meta["lifelong_tasks"] = stages, [s[0] for s in stages]
    meta["demo_keys"]["task_c"] = [f"demo_{e}" for e in range(EPISODES_PER_TASK)]
    (part / "run.json").write_text(json.dumps(meta))
    policy.back.load_state_dict(pretrained)
    train_lifelong(store, policy, ckpt, _config(algo), part, stages, [])
    for key, value in policy.back.state_dict().items():
        assert torch.equal(value, full[key]), key


def test_migrate_refuses_unknown_versions_and_terms_it_cannot_split(tmp_path, tiny_policy_ckpt, capsys):
    """A format this code does not know, and an m2distill run of format 1 (its two terms logged as one sum),
    are refused by name, leaving every file as it was."""
    from run_dir_v1 import summary_v1

    policy, config, ckpt = tiny_policy_ckpt
    store = _make_store(tmp_path / "store.zarr", policy, config)
    run = tmp_path / "run"
    train_lifelong(store, policy, ckpt, _config("m2distill"), run, [["task_a"], ["task_b"]], [])
    meta = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps({**meta, "schema_version": 4}))
    assert cli_main(["migrate", str(run)]) == 2
    assert "format version 4 is not one this code knows" in capsys.readouterr().err

    (run / "run.json").write_text(json.dumps({k: v for k, v in meta.items() if k != "schema_version"}))
    summary = json.loads((run / "stages" / "stage_01.json").read_text())
    terms = summary["epoch_extra_losses"]
    summary["epoch_extra_losses"] = {"sum": [a + b for a, b in zip(*terms.values(), strict=True)]}
    (run / "stages" / "stage_01.json").write_text(json.dumps(summary_v1(summary)))
    before = _files(run)
    assert cli_main(["migrate", str(run)]) == 2
    err = capsys.readouterr().err
    assert (
        "stage_01.json: --algo m2distill's extra loss cannot be migrated" in err
        and "train the run anew" in err
    )
    assert _files(run) == before
    assert cli_main(["migrate", str(tmp_path / "store.zarr")]) == 0  # a store: its own format, current
    assert "feature store already current" in capsys.readouterr().out


def test_the_reports_row_order_is_the_registrys():
    """Each algorithm places its own row (``table_position``): the paper's Table 1 methods, the other prior
    methods, the multitask reference, the frozen-front ablations, then unplaced ones by name."""
    from train.lifelong.algorithms import table_order

    assert table_order() == [
        "sequential",
        "er",
        "mlr",
        "mlr_ifa",
        "ewc",
        "m2distill",
        "multitask",
        "sequential_frozen",
        "er_frozen",
    ]
