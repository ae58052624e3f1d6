"""The front's start fit (``train.start_fit``) and the pretraining gate that reads it
(``train.pretrain_attempts``), on a small learnable backbone store: no simulator."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from synthetic_stores import learnable_backbone_store

from featurestore.errors import InputError
from train.checkpoint import load_checkpoint
from train.config import preset
from train.policy import Policy
from train.pretrain import StepData
from train.pretrain_attempts import RECORD_NAME, RESEED_STRIDE, pretrain_gated, rejected_checkpoint
from train.start_fit import GATE_PHASE, PHASES, gate_value, phase_rows, start_fit

torch.set_num_threads(1)
LENGTH = 30  # steps per episode: every phase of PHASES has steps


def _config(gate: float, reseeds: int = 1, seed: int = 3, lr: float = 1e-3):
    """The tiny preset, 2 epochs: at its own rate it fits the store's first steps fully (start fit 1.0), at
    ``lr=1e-7`` hardly at all."""
    config = preset("tiny")
    train = dataclasses.replace(
        config.train, epochs=2, batch_size=16, seed=seed, lr=lr, start_fit_min=gate, reseeds=reseeds
    )
    return dataclasses.replace(config, train=train)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return learnable_backbone_store(tmp_path_factory.mktemp("stores") / "backbone.zarr", length=LENGTH)


def test_start_fit_reads_each_phase_of_every_episode_and_leaves_the_mode(store):
    policy = Policy(_config(0.0))
    policy.train()
    fits = start_fit(policy, StepData(store, [0, 2], policy.config.window))
    assert policy.training
    episodes = 2 * 2  # two of the store's three tasks, two episodes each
    assert [f.phase for f in fits] == [name for name, _ in PHASES]
    assert [f.steps for f in fits] == [episodes * 10, episodes * 15, episodes * 1]  # the last: step 25 only
    assert all(0.0 <= f.translation <= 1.0 and 0.0 <= f.gripper <= 1.0 for f in fits)
    first = fits[0]
    assert first.phase == GATE_PHASE and gate_value(fits) == min(first.translation, first.gripper)
    rows = phase_rows(store, [1], range(0, 10))
    starts = store.episodes().start[store.episodes().task_id == 1]
    np.testing.assert_array_equal(rows, np.concatenate([s + np.arange(10) for s in starts]))


def test_without_a_gate_nothing_is_measured_or_set_aside(store, tmp_path):
    result = pretrain_gated(_config(0.0), store, [0, 1, 2], tmp_path, resume=False, progress=False, meta={})
    assert load_checkpoint(result.checkpoint)[2]["seed"] == 3
    assert not (tmp_path / RECORD_NAME).exists() and not (tmp_path / "rejected").exists()


def test_a_front_below_the_gate_is_set_aside_and_trained_again_from_another_seed(store, tmp_path):
    """Fronts that hardly train: attempt 0 (seed 3) is set aside, the last allowed one (seed 1003) is kept
    whatever its fit; a second start of the command trains nothing and records the same."""
    config = _config(0.5, reseeds=1, lr=1e-7)
    result = pretrain_gated(config, store, [0, 1, 2], tmp_path, resume=False, progress=False, meta={"x": 1})
    kept = load_checkpoint(result.checkpoint)[2]
    assert kept["seed"] == 3 + RESEED_STRIDE and kept["attempt"] == 1 and kept["requested_seed"] == 3
    assert kept["x"] == 1 and kept["complete"]
    rejected = rejected_checkpoint(tmp_path, 3)
    assert load_checkpoint(rejected)[2]["seed"] == 3
    assert sorted(p.name for p in rejected.parent.iterdir()) == [
        "loss.png",
        "policy.json",
        "policy.pt",
        "policy.safetensors",
    ]
    record = json.loads((tmp_path / RECORD_NAME).read_text())
    assert record["gate"]["start_fit_min"] == 0.5 and record["gate"]["phase"] == GATE_PHASE
    assert [(a["seed"], a["accepted"], a["checkpoint"]) for a in record["attempts"]] == [
        (3, False, "rejected/seed3/policy.pt"),
        (1003, True, "policy.pt"),
    ]
    assert record["attempts"][0]["gate_value"] < 0.5

    stamp = result.checkpoint.stat().st_mtime_ns
    again = pretrain_gated(config, store, [0, 1, 2], tmp_path, resume=True, progress=False, meta={"x": 1})
    assert again.checkpoint.stat().st_mtime_ns == stamp  # complete: not trained again
    assert json.loads((tmp_path / RECORD_NAME).read_text()) == record


def test_a_front_that_passes_the_gate_is_kept_as_trained(store, tmp_path):
    config = _config(0.95)
    result = pretrain_gated(config, store, [0, 1, 2], tmp_path, resume=False, progress=False, meta={})
    record = json.loads((tmp_path / RECORD_NAME).read_text())
    assert [(a["seed"], a["accepted"], a["gate_value"]) for a in record["attempts"]] == [(3, True, 1.0)]
    assert load_checkpoint(result.checkpoint)[2]["seed"] == 3 and not (tmp_path / "rejected").exists()


def test_the_gates_settings_are_checked_and_do_not_block_a_resume(store, tmp_path):
    with pytest.raises(InputError, match="--start-fit-min"):
        _config(1.5)
    with pytest.raises(InputError, match="--reseeds"):
        _config(0.5, reseeds=-1)
    pretrain_gated(_config(0.0), store, [0, 1, 2], tmp_path, resume=False, progress=False, meta={})
    resumed = pretrain_gated(_config(0.95), store, [0, 1, 2], tmp_path, resume=True, progress=False, meta={})
    assert load_checkpoint(resumed.checkpoint)[2]["seed"] == 3
