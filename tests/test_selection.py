"""Checkpoint selection within a stage (``--keep best``): which epochs are validated, that the kept weights
are the best epoch's, and that validation leaves the training stream alone (a ``best`` run's last epoch is the
``last`` run's checkpoint)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_lifelong import _config, _make_store
from test_lifelong import tiny_policy_ckpt as tiny_policy_ckpt  # noqa: F401 (a fixture)

from featurestore.errors import InputError
from train.lifelong.rundir import LifelongRunDir
from train.lifelong.settings import SelectionConfig
from train.lifelong.trainer import train_lifelong


def test_validated_epochs_follow_libero_and_the_authors_release():
    assert SelectionConfig().epochs(100) == []  # "last" validates nothing
    best = SelectionConfig(rule="best")
    assert best.epochs(100) == [70, 75, 80, 85, 90, 95, 100]
    assert best.epochs(30) == [25, 30]
    assert best.epochs(3) == [3]
    assert SelectionConfig(rule="best", validate_every=1, validate_from=0.0).epochs(3) == [1, 2, 3]


@pytest.mark.parametrize(
    ("field", "value", "option"),
    [
        ("rule", "first", "--keep"),
        ("validate_every", 0, "--validate-every"),
        ("validate_from", 1.5, "--validate-from"),
    ],
)
def test_bad_selection_settings_name_their_option(field, value, option):
    with pytest.raises(InputError, match=option):
        SelectionConfig(**{field: value})


class ScriptedValidator:
    """Returns the given success rates in turn, and records the weights it was shown and the RNG it drew."""

    def __init__(self, rates: list[float]) -> None:
        self.rates = list(rates)
        self.seen: list[dict[str, torch.Tensor]] = []

    def __call__(self, policies, stage):
        (policy,) = set(policies.values())  # the algorithm (mlr) acts on every task with the stage's policy
        assert not policy.back.training, "validation must see the policy in eval mode"
        self.seen.append({k: v.clone() for k, v in policy.back.state_dict().items()})
        torch.rand(1000)  # a rollout draws from torch's generator: training's stream must not move
        return self.rates.pop(0)


def _train(tmp_path, policy, ckpt, name, selection, validator):
    store = _make_store(tmp_path / f"{name}.zarr", policy, policy.config)
    config = dataclasses.replace(_config("mlr", epochs=3), selection=selection)
    state = {k: v.clone() for k, v in policy.back.state_dict().items()}
    try:
        return train_lifelong(
            store, policy, ckpt, config, tmp_path / name, [["task_a"], ["task_b"]], [], validator=validator
        )
    finally:
        policy.back.load_state_dict(state)


def test_best_keeps_the_best_epoch_and_its_last_epoch_is_the_last_run(tmp_path, tiny_policy_ckpt):
    policy, _config_, ckpt = tiny_policy_ckpt
    every_epoch = SelectionConfig(rule="best", validate_every=1, validate_from=0.0)
    validator = ScriptedValidator([0.2, 0.8, 0.8, 0.0, 0.4, 1.0])  # stage 1: epoch 2 best; stage 2: epoch 3
    best = _train(tmp_path, policy, ckpt, "best", every_epoch, validator)
    last = _train(tmp_path, policy, ckpt, "last", SelectionConfig(), None)
    assert [s.validation_epochs for s in best] == [[1, 2, 3], [1, 2, 3]]
    assert [s.validation_success for s in best] == [[0.2, 0.8, 0.8], [0.0, 0.4, 1.0]]
    assert [s.kept_epoch for s in best] == [2, 3] and [s.kept_epoch for s in last] == [3, 3]
    assert all(s.validation_seconds > 0 for s in best) and last[0].validation_epochs == []
    kept = LifelongRunDir(tmp_path / "best").stage_state(0)["back"]
    for key, value in validator.seen[1].items():  # stage 1 kept epoch 2's weights
        assert torch.equal(kept[key], value), key
    last_epoch_1 = LifelongRunDir(tmp_path / "last").stage_state(0)["back"]
    for key, value in validator.seen[2].items():  # ... and its epoch 3 is the last run's stage-1 checkpoint
        assert torch.equal(last_epoch_1[key], value), key


def test_best_without_a_validator_is_refused_before_anything_is_written(tmp_path, tiny_policy_ckpt):
    policy, _config_, ckpt = tiny_policy_ckpt
    with pytest.raises(InputError, match="--keep best"):
        _train(tmp_path, policy, ckpt, "none", SelectionConfig(rule="best"), None)
    assert not (tmp_path / "none").exists()


def test_validation_seeds_are_fixed_and_apart_from_the_evaluations():
    from eval.plan import episode_seed
    from eval.validation import validation_seed

    seeds = [validation_seed(0, 1, "task_a", k) for k in range(20)]
    assert seeds == [validation_seed(0, 1, "task_a", k) for k in range(20)]
    assert len(set(seeds)) == 20
    assert not set(seeds) & {episode_seed(0, 1, "task_a", k) for k in range(20)}


@pytest.mark.sim
def test_rollout_validator_runs_the_policy_on_sampled_placements(tiny_policy_ckpt):
    from eval.validation import RolloutValidator
    from sim.envs import EnvConfig

    policy, _config_, _ckpt = tiny_policy_ckpt
    task = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
    validator = RolloutValidator({task: "libero_object"}, EnvConfig(), 2, 0, {"libero_object": 3})
    try:
        assert validator({task: policy.eval()}, 0) == 0.0  # three steps never finish the task
        env = validator._envs[task]
        placements = []
        for k in (0, 1, 0):
            env.reset_sampled(validation_seed_of(k, task))
            placements.append(env.sim.data.qpos.copy())
        assert np.array_equal(placements[0], placements[2]) and not np.array_equal(
            placements[0], placements[1]
        )
    finally:
        validator.close()


def validation_seed_of(k: int, task: str) -> int:
    from eval.validation import validation_seed

    return validation_seed(0, 0, task, k)
