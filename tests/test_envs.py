"""sim.envs: the numpy-2 compat patch, the task catalogue, and a real LIBERO-OBJECT env."""

from __future__ import annotations

import math

import numpy as np
import pytest

from featurestore.errors import InputError


def test_numpy2_compat_patches_transform_utils():
    import robosuite.utils.transform_utils as T

    import sim.compat  # noqa: F401  (sim.envs applies it on import too)
    from sim.compat import apply_numpy2_compat

    apply_numpy2_compat()
    assert apply_numpy2_compat() == []  # idempotent
    c, s = math.cos(0.3), math.sin(0.3)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # float64: needs a copy to float32
    np.testing.assert_allclose(T.mat2euler(rz), [0.0, 0.0, 0.3], atol=1e-6)
    m = T.rotation_matrix(math.pi / 2, [0, 0, 1], point=[1.0, 0.0, 0.0])  # list point
    np.testing.assert_allclose(m[:3, 3], [1.0, -1.0, 0.0], atol=1e-6)
    out = np.zeros(3)
    T.unit_vector([3.0, 4.0, 0.0], out=out)  # list data with out=
    np.testing.assert_allclose(out, [0.6, 0.8, 0.0])


def test_suite_tasks_match_libero_order():
    from sim.envs import EXPECTED_LIFELONG_TASKS, suite_tasks

    for suite in ("libero_object", "libero_goal"):
        tasks = suite_tasks(suite)
        assert len(tasks) == 10
        assert tuple(t.name for t in tasks[6:]) == EXPECTED_LIFELONG_TASKS[suite]
        assert all(t.bddl_file.is_file() and t.instruction for t in tasks)
    assert suite_tasks("libero_object")[0].instruction == "pick the alphabet soup and place it in the basket"
    l100 = suite_tasks("libero_100")
    assert len(l100) == 100 and [t.index for t in l100] == list(range(100))
    assert l100[90].name == suite_tasks("libero_10")[0].name and l100[90].problem_folder == "libero_10"
    assert suite_tasks("libero_goal")[7].init_states().shape[0] == 50


def test_resolve_task_and_bad_input():
    from sim.envs import resolve_task

    assert resolve_task("libero_goal", 7).name == "turn_on_the_stove"
    assert resolve_task("libero_goal", "turn on the stove").index == 7
    assert resolve_task("libero_object", "9").name.startswith("pick_up_the_orange_juice")
    with pytest.raises(InputError, match="unknown suite"):
        resolve_task("libero_nope", 0)
    with pytest.raises(InputError, match="out of range"):
        resolve_task("libero_object", 10)
    with pytest.raises(InputError, match="no task named"):
        resolve_task("libero_object", "fly to the moon")


@pytest.mark.sim
def test_make_env_reset_step_observation():
    from sim.envs import EnvConfig, make_env

    with make_env("libero_object", 0, EnvConfig()) as env:
        assert env.instruction == "pick the alphabet soup and place it in the basket"
        assert env.max_steps == 280
        assert env.sim.model.vis.quality.offsamples == 0  # RenderConfig applied
        obs = env.reset(0)
        shapes = {k: v.shape for k, v in obs.items()}
        assert shapes == {
            "agentview_rgb": (128, 128, 3),
            "eye_in_hand_rgb": (128, 128, 3),
            "joint_states": (7,),
            "gripper_states": (2,),
            "ee_states": (6,),
            "ee_pos": (3,),
            "ee_ori": (3,),
        }
        assert obs["agentview_rgb"].dtype == np.uint8 and obs["agentview_rgb"].std() > 10
        np.testing.assert_array_equal(obs["ee_states"][:3], obs["ee_pos"])
        state0 = env.sim_state()
        assert state0.shape == env.init_states[0].shape
        obs2, success = env.step(np.zeros(7))
        assert success is False and env.steps == 1
        assert not np.array_equal(env.sim_state(), state0)
        # init states cycle modulo their count, and a reset reproduces the same settled state
        env.reset(len(env.init_states))
        np.testing.assert_allclose(env.sim_state(), state0, atol=1e-9)
        with pytest.raises(InputError, match="shape"):
            env.step(np.zeros(6))


@pytest.mark.sim
def test_several_envs_in_one_process_render_their_own_frames():
    """A worker caches one env per task: an earlier env's frames must not change once a later one exists
    (robosuite 1.4 renders through whichever GL context is current), nor once another env is closed while the
    earlier one's context is current (robosuite frees GL objects in the current context)."""
    from sim.envs import EnvConfig, make_env

    with make_env("libero_object", 0, EnvConfig()) as first:
        before = first.reset(0)["agentview_rgb"].copy()
        with make_env("libero_object", 1, EnvConfig()) as second:
            second.reset(0)
            after = first.reset(0)["agentview_rgb"]
            np.testing.assert_array_equal(after, before)
        np.testing.assert_array_equal(first.reset(0)["agentview_rgb"], before)  # second closed just now


@pytest.mark.sim
def test_sampled_placements_are_seeded_and_new():
    """Demonstrations beyond the fixed init states start from LIBERO's own placement samplers: the same seed
    gives the same scene, and no sampled scene is one of the 50 fixed states (which evaluation uses)."""
    from sim.envs import EnvConfig, make_env

    with make_env("libero_object", 0, EnvConfig(cameras=False)) as env:
        states = []
        for seed in (7, 7, 8):
            env.reset_sampled(seed)
            states.append(env.sim_state())
        a, b, c = states
        np.testing.assert_array_equal(a, b)
        assert np.abs(a - c).max() > 1e-3
        fixed = env.init_states
        objects = slice(1 + 9, 1 + env.sim.model.nq)  # after time and the robot's 9 joints
        assert np.abs(fixed[:, objects] - a[objects]).max(axis=1).min() > 1e-3
