"""sim.osc_step: the cheaper env step gives robosuite's torques, states and observations on real LIBERO-OBJECT
scenes, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim


def _actions(n: int, seed: int) -> list[np.ndarray]:
    """Random OSC_POSE deltas over the whole action range; the gripper closes and opens every 10 steps."""
    rng = np.random.default_rng(seed)
    return [np.r_[rng.uniform(-1, 1, 6), 1.0 if (i // 10) % 2 else -1.0] for i in range(n)]


@pytest.fixture(scope="module")
def env():
    from sim.envs import EnvConfig, make_env

    with make_env("libero_object", 0, EnvConfig()) as env:
        yield env


def _episode(env, fast: bool, actions: list[np.ndarray]) -> list[tuple]:
    env.fast_step = fast
    env.reset(3, seed=11)
    steps = []
    for action in actions:
        obs, success = env.step(action)
        steps.append((obs, success, env.sim_state(), env.sim.data.ctrl.copy(), env.raw_obs))
    return steps


def test_fast_step_gives_robosuites_episode_bit_for_bit(env):
    actions = _actions(40, seed=0)
    reference, fast = _episode(env, False, actions), _episode(env, True, actions)
    assert env._osc_stepper() is not None  # the fast path ran
    for step, (ref, new) in enumerate(zip(reference, fast, strict=True)):
        assert ref[1] == new[1], step
        for name, a, b in (("state", ref[2], new[2]), ("ctrl", ref[3], new[3])):
            assert np.array_equal(a, b), (step, name, np.abs(a - b).max())
        for part in (0, 4):  # dataset-key observation (both cameras' frames) and robosuite's raw observation
            assert ref[part].keys() == new[part].keys()
            for key in ref[part]:
                assert np.array_equal(ref[part][key], new[part][key]), (step, key)


def test_torques_equal_robosuites_controller_on_reached_states(env):
    """At states reached by random actions (contacts, a moving gripper, goals far from the hand), the torques
    of ``OscStepper.torques`` equal ``controller.update(); controller.run_controller()``."""
    import mujoco

    env.fast_step = True
    env.reset(7, seed=3)
    stepper = env._osc_stepper()
    for action in _actions(30, seed=1):
        env.step(action)
        controller = env.robosuite_env.robots[0].controller
        mujoco.mj_forward(env.sim.model._model, env.sim.data._data)
        controller.update(force=True)
        reference = controller.run_controller().copy()
        ours = stepper.torques(controller)
        np.testing.assert_allclose(ours, reference, rtol=1e-9, atol=1e-9 * np.abs(reference).max())
        assert np.array_equal(ours, reference)


def test_stepper_refuses_unsupported_settings(env):
    from sim.osc_step import OscStepper, supported

    model = env.sim.model
    assert supported(env.robosuite_env) is None
    model.opt.integrator = 1  # not Euler: mj_step1 + mj_step2 would no longer be mj_step
    try:
        assert "Euler" in supported(env.robosuite_env)
        with pytest.raises(ValueError, match="Euler"):
            OscStepper(env.robosuite_env)
    finally:
        model.opt.integrator = 0
