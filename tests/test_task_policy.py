"""The inference hook ``task_policy``: `pipeline eval`'s workers act on each task with what the run's algorithm
makes of the stage's policy, holding that stage's state; by default the stage's policy itself, one for every
task (one batched forward per lockstep batch)."""

from __future__ import annotations

import copy
import json
import shutil

import pytest
import torch
from test_rollout import tiny_policy as tiny_policy  # noqa: F401 (a fixture)
from test_rollout import tiny_run as tiny_run  # noqa: F401 (a fixture)

import eval.workers as workers
from eval.records import EpisodeSpec
from eval.workers import ActorSource, EpisodeJob
from train.lifelong.algorithms import ALGORITHMS
from train.lifelong.algorithms.base import LifelongAlgorithm
from train.lifelong.rundir import RUN_FILE, stage_checkpoint_path
from train.weights import load_weights, save_weights


class PerTask(LifelongAlgorithm):
    """A throwaway per-task method: the task's policy is the stage's with the head's first bias shifted by the
    stage's saved offset times the task's position in ``tasks``."""

    name = "per_task"
    tasks: tuple[str, ...] = ()

    def load_state_dict(self, tensors: dict[str, torch.Tensor]) -> None:
        self.offset = tensors["offset"]

    def task_policy(self, policy, task):
        shaped = copy.deepcopy(policy)
        bias = next(p for n, p in shaped.back.head.named_parameters() if n.endswith("bias"))
        with torch.no_grad():
            bias += self.offset * self.tasks.index(task)
        return shaped


def _job(run, stage: int, task: str) -> EpisodeJob:
    spec = EpisodeSpec(stage, "libero_object", task, "lifelong", 0, 0, 0)
    return EpisodeJob(spec, ActorSource("run", str(run.resolve())), None, 5)


def _first_bias(policy) -> torch.Tensor:
    return next(p for n, p in policy.back.head.named_parameters() if n.endswith("bias")).detach().clone()


def test_the_default_is_the_stages_policy_for_every_task(tiny_run, monkeypatch):
    _ckpt, run, lifelong = tiny_run
    monkeypatch.setattr(workers, "_POLICIES", {})
    actors = [workers._actor_for(_job(run, 1, task)) for task in lifelong[:2]]
    assert actors[0].policy is actors[1].policy  # one policy object: the stage's
    assert workers._one_policy_for_every_task(_job(run, 1, lifelong[0]).source, 1)


@pytest.fixture
def per_task_run(tiny_run, tmp_path, monkeypatch):
    """``tiny_run`` as a ``per_task`` run whose stage k saved the offset k + 1."""
    _ckpt, run, lifelong = tiny_run
    copied = tmp_path / "run"
    shutil.copytree(run, copied)
    meta = json.loads((copied / RUN_FILE).read_text())
    (copied / RUN_FILE).write_text(json.dumps({**meta, "algo": "per_task"}))
    for stage in range(2):
        path = stage_checkpoint_path(copied, stage)
        tensors, header = load_weights(path)
        tensors["algorithm.offset"] = torch.tensor(float(stage + 1))
        save_weights(path, tensors, header, readable_copy=False)
    monkeypatch.setattr(PerTask, "tasks", tuple(lifelong))
    monkeypatch.setitem(ALGORITHMS, "per_task", PerTask)
    monkeypatch.setattr(workers, "_POLICIES", {})
    return copied, lifelong


def test_a_per_task_algorithm_shapes_each_tasks_policy_from_the_stages_state(per_task_run):
    run, lifelong = per_task_run
    for stage in (0, 1):
        stage_policy, _window = workers._policy_for(_job(run, stage, lifelong[0]).source, stage)
        base = _first_bias(stage_policy)
        for position, task in enumerate(lifelong[:3]):
            actor = workers._actor_for(_job(run, stage, task))
            assert actor.policy is not stage_policy
            torch.testing.assert_close(_first_bias(actor.policy), base + (stage + 1) * position)
        torch.testing.assert_close(_first_bias(stage_policy), base)  # the stage's policy is left as it was
    assert not workers._one_policy_for_every_task(_job(run, 1, lifelong[0]).source, 1)


@pytest.mark.parametrize("per_task", [False, True])
def test_a_lockstep_batch_shares_one_batched_policy_unless_the_algorithm_shapes_it_per_task(
    per_task, tiny_run, tmp_path, monkeypatch
):
    import eval.rollout

    run = tiny_run[1]
    if per_task:
        run = tmp_path / "run"
        shutil.copytree(tiny_run[1], run)
        meta = json.loads((run / RUN_FILE).read_text())
        (run / RUN_FILE).write_text(json.dumps({**meta, "algo": "per_task"}))
        monkeypatch.setitem(
            ALGORITHMS, "per_task", type("Shaping", (PerTask,), {"load_state_dict": lambda s, t: None})
        )
    monkeypatch.setattr(workers, "_POLICIES", {})
    actors = []
    monkeypatch.setattr(
        eval.rollout, "run_lockstep", lambda episodes, env_for, actor, slots: actors.append(actor) or []
    )
    jobs = [_job(run, 1, task) for task in tiny_run[2][:2]]
    assert list(workers.iter_job_batch(jobs, slots=2)) == []
    (actor,) = actors
    assert isinstance(actor, eval.rollout.SlotActors if per_task else eval.rollout.BatchedPolicyRunner)


def test_validation_acts_on_each_new_task_with_the_algorithms_task_policy():
    from train.lifelong.selection import EpochSelection
    from train.lifelong.settings import SelectionConfig
    from train.lifelong.summary import StageSummary

    seen = []
    selection = EpochSelection(
        SelectionConfig(rule="best", validate_every=1, validate_from=0.0),
        2,
        lambda policies, stage: seen.append((policies, stage)) or 0.5,
        StageSummary(stage=1, new_tasks=["a", "b"]),
        lambda policy, task: (policy, task),
    )
    policy = torch.nn.Linear(2, 2)
    selection.after_epoch(1, policy, ["a", "b"])
    assert seen == [({"a": (policy, "a"), "b": (policy, "b")}, 1)]
