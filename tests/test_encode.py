"""`pipeline encode`: stored latents equal the online front, resume after SIGKILL is bitwise, bad input is clear.

Uses the shared real demo fixture ``tiny_demo_dir`` (LIBERO-OBJECT task 0, 2 demos, cut short) and the ``tiny`` policy
preset (real EfficientNet-Lite0 and MiniLM encoders, small head) saved as a checkpoint.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from featurestore.errors import FingerprintMismatch, InputError
from featurestore.store import FeatureStore
from featurestore.verify import verify
from pipeline.cli import main

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    from train.checkpoint import save_checkpoint
    from train.config import PRESETS
    from train.policy import Policy

    torch.set_num_threads(1)
    torch.manual_seed(0)
    config = PRESETS["tiny"]
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, Policy(config), config, {"seed": 0})
    return path


def encode_config(kind, checkpoint, data, store, workers=0, **kw):
    from pipeline.encode import EncodeConfig
    from pipeline.encoders import EncoderSpec

    spec = EncoderSpec(kind, str(checkpoint) if checkpoint else None, kw.pop("preset", None), batch=16)
    return EncodeConfig(spec, str(data), str(store), "libero_object", ("0",), workers=workers, **kw)


SHORT_STEPS = 40


@pytest.fixture(scope="module")
def short_demo_dir(tiny_demo_dir, tmp_path_factory) -> Path:
    """The shared real demos cut to their first SHORT_STEPS steps, each written twice (real frames, LIBERO's
    layout): 4 short episodes keep the encodes fast."""
    from pipeline.demos import DemoFileWriter, Episode, find_demo_files, open_demo_file

    out = tmp_path_factory.mktemp("short_demos")
    for path in find_demo_files(tiny_demo_dir, "libero_object").values():
        source = open_demo_file(path)
        header = {k: v for k, v in source.attrs.items() if k not in ("num_demos", "total")}
        writer = DemoFileWriter(out / "libero_object" / path.name, header)
        for demo in [*source.demos(), *source.demos()]:  # 4 episodes: room to kill an encode mid-way
            cut = slice(0, SHORT_STEPS)
            writer.append(
                Episode(
                    {k: v[cut] for k, v in demo.obs.items()},
                    demo.actions[cut],
                    demo.states[cut],
                    demo.robot_states[cut],
                    demo.model_file,
                )
            )
        writer.finish()
    return out


@pytest.fixture(scope="module")
def latent_store(checkpoint, short_demo_dir, tmp_path_factory) -> Path:
    from pipeline.encode import run_encode

    path = tmp_path_factory.mktemp("stores") / "latents.zarr"
    run_encode(encode_config("latents", checkpoint, short_demo_dir, path))
    return path


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_latents_equal_online_front(latent_store, checkpoint, short_demo_dir):
    from pipeline.demos import open_demo_file
    from train.checkpoint import load_checkpoint

    policy, _, _ = load_checkpoint(checkpoint)
    store = FeatureStore.open(latent_store)
    assert verify(store) == []
    assert store.fingerprint == policy.front.fingerprint()
    assert store.attrs["token_layout"] == ["agentview", "eye_in_hand", "state", "language"]
    eps = store.episodes()
    assert len(eps) == 4 and store.complete and store.tasks[0].split == "base"
    for i in range(len(eps)):
        demo = open_demo_file(eps.source_file[i]).demo(eps.demo_key[i])
        obs = {
            k: torch.as_tensor(np.asarray(demo.obs[k]))
            for k in ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states", "ee_pos")
        }
        with torch.no_grad():
            lang = policy.front.language_features([store.tasks[0].instruction])
            online = policy.front.encode_step(obs, lang.expand(len(demo.actions), -1)).numpy()
            reference = policy.front.language_proj(lang)[0].numpy()
        stored = store.read("latents", store.steps_of(episode_ids=[eps.id[i]])).astype(np.float32)
        np.testing.assert_allclose(stored, online, rtol=2e-3, atol=2e-3)  # float16 storage
        np.testing.assert_allclose(
            store.read("actions", store.steps_of(episode_ids=[eps.id[i]])), demo.actions, rtol=1e-6
        )
        np.testing.assert_allclose(store.task_language[0], reference, rtol=1e-5, atol=1e-6)
    # windows at an episode start repeat the first step (the rollout ring buffer's initial state)
    first = int(eps.start[1])
    window = store.read_windows("latents", np.array([first + 1]), 4)[0]
    np.testing.assert_array_equal(window[:3], np.repeat(window[:1], 3, axis=0))


def test_raw_replay_from_demo_files_rebuilds_the_encoded_windows(latent_store, checkpoint):
    """ER's path (HDF5 frames -> frozen front) gives the windows `pipeline encode` stored, up to float16."""
    from pipeline.raw_frames import HDF5FrameLoader
    from train.checkpoint import load_checkpoint
    from train.lifelong.data import LatentWindows, RawFrameWindows

    policy, _, _ = load_checkpoint(checkpoint)
    store = FeatureStore.open(latent_store)
    with torch.no_grad():
        language = policy.front.language_features([t.instruction for t in store.tasks])
    first = int(store.episodes().start[2])
    index = store.window_index(np.array([0, 7, first + 1, store.n_steps - 1]), policy.config.window)
    loader = HDF5FrameLoader()
    raw = RawFrameWindows(store, policy.front, loader, language).windows(index)
    stored = LatentWindows(store, policy.config.window).windows(index)
    torch.testing.assert_close(raw, stored, rtol=2e-3, atol=2e-3)
    assert loader.frames_read == len(np.unique(index))


def test_rerun_skips_and_other_fingerprint_refused(latent_store, checkpoint, short_demo_dir, tmp_path):
    from pipeline.encode import run_encode
    from train.checkpoint import save_checkpoint
    from train.config import PRESETS
    from train.policy import Policy

    before = tree_digest(latent_store)
    run_encode(encode_config("latents", checkpoint, short_demo_dir, latent_store))  # nothing left to do
    assert tree_digest(latent_store) == before
    torch.manual_seed(1)
    other = tmp_path / "other.pt"
    save_checkpoint(other, Policy(PRESETS["tiny"]), PRESETS["tiny"], {"seed": 1})
    with pytest.raises(FingerprintMismatch):
        run_encode(encode_config("latents", other, short_demo_dir, latent_store))
    assert tree_digest(latent_store) == before


def test_sigkill_midway_then_rerun_is_bitwise_identical(latent_store, checkpoint, short_demo_dir, tmp_path):
    """Kill a dask encode (1 worker process) after its first committed episode, re-run (inline): same bytes
    as the uninterrupted inline run."""
    target = tmp_path / "killed.zarr"
    cmd = [
        sys.executable,
        "-m",
        "pipeline.cli",
        "encode",
        "--kind",
        "latents",
        "--checkpoint",
        str(checkpoint),
        "--data",
        str(short_demo_dir),
        "--store",
        str(target),
        "--suite",
        "libero_object",
        "--tasks",
        "0",
        "--workers",
        "2",  # the dask cluster's path (0 or 1 encode in the driver); the re-run encodes in the driver
        "--batch",
        "16",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    log_file = (tmp_path / "encode.log").open("w")  # a file, not a pipe: a full pipe would block the job
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log_file, stderr=log_file, start_new_session=True)
    killed_with_partial = False
    deadline = time.time() + 600  # generous: CI machines are shared
    try:
        while time.time() < deadline and proc.poll() is None:
            if (target / "zarr.json").exists():
                try:
                    committed = FeatureStore.open(target).committed
                except InputError:
                    committed = np.zeros(0, dtype=bool)
                if committed.any():
                    os.killpg(proc.pid, signal.SIGKILL)
                    killed_with_partial = not committed.all()
                    break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        log_file.close()
    assert killed_with_partial, "the encode was not caught mid-way"
    partial = FeatureStore.open(target)
    assert not partial.complete and len(partial.episodes()) >= 1
    assert any("not committed" in p for p in verify(partial))
    rerun = subprocess.run(
        [*cmd[:-4], "--workers", "0", *cmd[-2:]],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert tree_digest(target) == tree_digest(latent_store)


@pytest.fixture(scope="module")
def backbone_store(checkpoint, short_demo_dir, tmp_path_factory) -> Path:
    from pipeline.encode import run_encode

    path = tmp_path_factory.mktemp("stores") / "backbone.zarr"
    run_encode(encode_config("backbone", checkpoint, short_demo_dir, path))
    return path


def test_backbone_store_matches_backbone(checkpoint, backbone_store):
    from pipeline.demos import open_demo_file
    from train.checkpoint import load_checkpoint

    policy, _, _ = load_checkpoint(checkpoint)
    store = FeatureStore.open(backbone_store, fingerprint=policy.front.backbone_fingerprint())
    assert set(store.specs) == {"backbone/agentview", "backbone/eye_in_hand", "proprio", "actions"}
    assert verify(store) == []
    eps = store.episodes()
    demo = open_demo_file(eps.source_file[0]).demo(eps.demo_key[0])
    steps = store.steps_of(episode_ids=[eps.id[0]])[:8]
    with torch.no_grad():
        frames = torch.as_tensor(np.asarray(demo.obs["eye_in_hand_rgb"][:8]))
        online = policy.front.backbone_features(frames).numpy()
    np.testing.assert_allclose(
        store.read("backbone/eye_in_hand", steps).astype(np.float32), online, rtol=2e-3, atol=2e-3
    )
    proprio = np.concatenate([demo.obs[k][:8] for k in ("joint_states", "gripper_states", "ee_pos")], axis=1)
    np.testing.assert_allclose(store.read("proprio", steps), proprio, rtol=1e-6)
    assert store.task_language.shape == (1, policy.front.language_dim)


def test_latents_from_cached_backbone_features_match_the_frames_path(
    latent_store, backbone_store, checkpoint, short_demo_dir, tmp_path, monkeypatch
):
    """With --backbone-store every episode takes its features from the cache (no frame is read) and gives the
    latents of the frames path, up to the cache's float16; a resume with other stores, or a store that is not
    backbone features, is refused before anything is written."""
    import pipeline.encode as encode

    def no_frames(*_):
        raise AssertionError("a frame was read although the backbone store holds the episode")

    monkeypatch.setattr(encode, "read_episode", no_frames)
    path = tmp_path / "cached.zarr"
    config = encode_config(
        "latents", checkpoint, short_demo_dir, path, backbone_stores=(str(backbone_store),)
    )
    store = encode.run_encode(config)
    assert verify(store) == [] and store.complete
    assert store.attrs["encode"]["backbone_stores"] == [str(backbone_store)]
    reference = FeatureStore.open(latent_store)
    assert store.fingerprint == reference.fingerprint
    steps = reference.steps_of()
    np.testing.assert_array_equal(store.steps_of(), steps)
    np.testing.assert_allclose(
        store.read("latents", steps).astype(np.float32),
        reference.read("latents", steps).astype(np.float32),
        rtol=5e-3,
        atol=5e-3,
    )
    for name in ("actions", "proprio"):
        np.testing.assert_array_equal(store.read(name, steps), reference.read(name, steps))

    before = tree_digest(path)
    with pytest.raises(InputError, match="encoded with --backbone-store"):
        encode.run_encode(encode_config("latents", checkpoint, short_demo_dir, path))
    assert tree_digest(path) == before
    other = tmp_path / "other.zarr"
    with pytest.raises(InputError, match="--backbone-store .*not backbone features"):
        encode.run_encode(
            encode_config("latents", checkpoint, short_demo_dir, other, backbone_stores=(str(latent_store),))
        )
    assert not other.exists()
    with pytest.raises(InputError, match="only for --kind latents"):
        encode_config("backbone", checkpoint, short_demo_dir, other, backbone_stores=(str(backbone_store),))


def test_bad_inputs_fail_clearly_and_write_nothing(checkpoint, short_demo_dir, tmp_path):
    from pipeline.encode import run_encode
    from pipeline.encoders import EncoderSpec

    with pytest.raises(InputError, match="--checkpoint"):
        EncoderSpec("latents")
    with pytest.raises(InputError, match="--kind"):
        EncoderSpec("pixels", preset="tiny")
    store = tmp_path / "s.zarr"
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no demo files"):
        run_encode(encode_config("latents", checkpoint, empty, store))
    broken = tmp_path / "broken" / "libero_object"
    broken.mkdir(parents=True)
    (src,) = (Path(short_demo_dir) / "libero_object").glob("*_demo.hdf5")
    (broken / src.name).write_bytes(src.read_bytes()[:4096])  # truncated HDF5
    assert _cli_encode(checkpoint, broken.parent, store) == 2
    assert not store.exists()
    assert _cli_encode(tmp_path / "missing.pt", short_demo_dir, store) == 2
    assert not store.exists()


def _cli_encode(checkpoint, data, store) -> int:
    """`pipeline encode` of task 0, inline; returns the exit code."""
    argv = ["encode", "--checkpoint", str(checkpoint), "--data", str(data), "--store", str(store)]
    return main([*argv, "--tasks", "0", "--workers", "0"])


def test_a_finished_store_is_opened_read_only_and_any_pending_work_is_not(
    checkpoint, backbone_store, short_demo_dir, tmp_path
):
    """``finished_store`` hands back a finished store only read (so several pretrainings share it, one front
    per seed) and None where ``run_encode`` would still write: another demo count, a changed demo file, an
    uncommitted episode, or no store."""
    import shutil

    from pipeline.encode import finished_store
    from train.protocols import DemoCounts

    config = encode_config("backbone", checkpoint, short_demo_dir, backbone_store)
    before = tree_digest(backbone_store)
    store = finished_store(config)
    assert store is not None and store.mode == "r" and tree_digest(backbone_store) == before
    assert finished_store(dataclasses.replace(config, demos=DemoCounts(base=1))) is None
    assert finished_store(dataclasses.replace(config, store=str(tmp_path / "none.zarr"))) is None
    changed = tmp_path / "demos"
    shutil.copytree(short_demo_dir, changed)
    demo_file = next((changed / "libero_object").glob("*.hdf5"))
    demo_file.write_bytes(demo_file.read_bytes() + b"\0")  # another file than the one the store recorded
    assert finished_store(dataclasses.replace(config, data=str(changed))) is None
    copy = tmp_path / "copy.zarr"
    shutil.copytree(backbone_store, copy)
    FeatureStore.open(copy, mode="a").invalidate([0])
    assert finished_store(dataclasses.replace(config, store=str(copy))) is None
