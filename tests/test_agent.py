"""The policy entry point ``eval.agent``: the actions ``pipeline eval``'s runner gives, on raw LIBERO
observations too, lifelong-run stages, refusals, and docs/policy.md's example on a real LIBERO env."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from test_rollout import _fake_obs
from test_rollout import tiny_policy as tiny_policy  # noqa: F401 (a fixture)
from test_rollout import tiny_run as tiny_run  # noqa: F401 (a fixture)

from eval.agent import load_policy
from eval.rollout import PolicyRunner
from featurestore.errors import InputError
from train.checkpoint import load_checkpoint
from train.lifelong.rundir import LifelongRunDir

REPO = Path(__file__).resolve().parents[1]
INSTRUCTION = "pick the alphabet soup and place it in the basket"


def _runner_actions(policy, trajectory, instruction=INSTRUCTION) -> list[np.ndarray]:
    runner = PolicyRunner(policy, policy.config.window)
    runner.start(instruction)
    return [runner.act(obs) for obs in trajectory]


def test_actions_are_the_eval_runners_and_reset_restarts_the_window(tiny_run):
    ckpt, _run, _tasks = tiny_run
    rng = np.random.default_rng(1)
    trajectory = [_fake_obs(rng) for _ in range(10)]  # longer than the window (8)
    agent = load_policy(ckpt)
    first = [agent.act(obs, INSTRUCTION) for obs in trajectory]
    expected = _runner_actions(load_checkpoint(ckpt)[0], trajectory)
    np.testing.assert_array_equal(np.stack(first), np.stack(expected))
    assert all(a.shape == (7,) and np.all(np.abs(a) <= 1) for a in first)
    agent.reset()
    again = [agent.act(obs, INSTRUCTION) for obs in trajectory[5:]]
    fresh = _runner_actions(load_checkpoint(ckpt)[0], trajectory[5:])
    np.testing.assert_array_equal(np.stack(again), np.stack(fresh))
    assert not np.array_equal(again[0], first[5])  # a fresh window, not the running one


def test_a_lifelong_run_gives_its_stages_policies(tiny_run):
    ckpt, run, _tasks = tiny_run
    obs = _fake_obs(np.random.default_rng(2))
    actions = []
    for stage in (0, 1):
        actions.append(load_policy(run, stage=stage).act(obs, INSTRUCTION))
        expected = _runner_actions(LifelongRunDir(run).load_policy(stage), [obs])[0]
        np.testing.assert_array_equal(actions[-1], expected)
    assert not np.array_equal(actions[0], actions[1])  # the stages' decoders differ
    last = load_policy(run)  # the last finished stage: 1 (of stages 0, 1)
    np.testing.assert_array_equal(last.act(obs, INSTRUCTION), actions[1])
    assert last.render_lod == "full"  # the tiny checkpoint records no LOD: data of that time was full detail


def test_refusals_name_the_path_or_option(tiny_run, tmp_path):
    ckpt, run, _tasks = tiny_run
    with pytest.raises(InputError, match=re.escape(str(tmp_path / "none.pt"))):
        load_policy(tmp_path / "none.pt")
    with pytest.raises(InputError, match="stage=1 needs a lifelong run directory"):
        load_policy(ckpt, stage=1)
    with pytest.raises(InputError, match="stage 2 is not a finished stage"):
        load_policy(run, stage=2)
    with pytest.raises(InputError, match="mode"):
        load_policy(ckpt, mode="median")
    with pytest.raises(InputError, match="missing key"):
        load_policy(ckpt).act({"agentview_rgb": np.zeros((128, 128, 3), np.uint8)}, INSTRUCTION)


@pytest.mark.sim
def test_raw_robosuite_observations_give_the_actions_of_pipeline_evals_steps(tiny_run):
    from sim.envs import make_env

    ckpt, _run, _tasks = tiny_run
    agent = load_policy(ckpt)
    runner = PolicyRunner(load_checkpoint(ckpt)[0], agent.config.window)
    with make_env("libero_object", 0) as env:
        obs = env.reset(0, seed=0)
        runner.start(env.instruction)
        agent.reset()
        for _ in range(4):
            action = agent.act(env.raw_obs, env.instruction)  # what OffScreenRenderEnv returns
            np.testing.assert_array_equal(action, runner.act(obs))  # what pipeline eval's actor is given
            obs, _success = env.step(action)


def _doc_example() -> str:
    """The python block of docs/policy.md's section on running a policy in one's own loop."""
    text = (REPO / "docs/policy.md").read_text()
    section = text.split("## Running a trained policy in your own LIBERO loop", 1)[1]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


@pytest.mark.sim
def test_the_documented_example_runs_on_a_real_libero_env(tiny_checkpoint):
    code = _doc_example()
    assert len(code.strip().splitlines()) <= 30
    settings = 'CHECKPOINT, TASK, MAX_STEPS = "runs/libero_object/pretrain/policy.pt", 0, 280'
    assert settings in code
    code = code.replace(settings, f'CHECKPOINT, TASK, MAX_STEPS = "{tiny_checkpoint}", 0, 12')
    out = io.StringIO()
    namespace: dict = {}
    with contextlib.redirect_stdout(out), torch.inference_mode():
        exec(compile(code, "docs/policy.md", "exec"), namespace)
    assert "success: False after 12 steps" in out.getvalue()  # an untrained policy runs all 12 steps
    assert namespace["obs"]["agentview_image"].shape == (128, 128, 3)
    assert namespace["policy"].runner.encode_calls == 12  # one front pass per step
