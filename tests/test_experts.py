"""Scripted experts: servo maths, grasp-yaw choice, registry, and one real closed-loop success."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.experts import motion
from sim.experts.pick_place import choose_yaw, reachable_neighbours
from sim.experts.scene import footprint_of_points


def _box_points(center, size, yaw, z=(0.0, 0.05)):
    c, s = math.cos(yaw), math.sin(yaw)
    pts = []
    for dx in (-1, 1):
        for dy in (-1, 1):
            x, y = dx * size[0] / 2, dy * size[1] / 2
            for zz in z:
                pts.append([center[0] + c * x - s * y, center[1] + s * x + c * y, zz])
    return np.array(pts)


def test_rotation_error_takes_short_way_and_flips_sign():
    q = motion.down_quat(0.2)
    np.testing.assert_allclose(motion.rotation_error(q, q), 0.0, atol=1e-12)
    np.testing.assert_allclose(motion.rotation_error(q, -q), 0.0, atol=1e-12)  # same rotation, w < 0
    err = motion.rotation_error(motion.down_quat(0.0), motion.down_quat(0.3))
    np.testing.assert_allclose(err, [0.0, 0.0, 0.3], atol=1e-9)
    big = motion.rotation_error(
        motion.down_quat(-3.0), motion.down_quat(3.0)
    )  # 6 rad apart = 0.28 the short way
    assert abs(np.linalg.norm(big) - (2 * math.pi - 6.0)) < 1e-9


def test_yaw_axis_roundtrip_and_servo_clipping():
    for yaw in (-1.2, -0.3, 0.0, 0.7, 1.5):
        axis = motion.closing_axis(yaw)
        assert abs(motion.yaw_for_axis(axis) - yaw) < 1e-9
        assert abs(motion.yaw_for_axis(-axis) - yaw) < 1e-9
    a = motion.servo_action(np.zeros(3), motion.DOWN_QUAT, np.array([1.0, 0, 0]), motion.DOWN_QUAT, 1.0, 0.5)
    np.testing.assert_allclose(a, [0.5, 0, 0, 0, 0, 0, 1.0])


def test_footprint_axes_and_yaw_choice():
    fp = footprint_of_points(_box_points((0.1, 0.2), (0.08, 0.04), yaw=0.5))
    np.testing.assert_allclose(fp.center, [0.1, 0.2], atol=1e-9)
    np.testing.assert_allclose(sorted(fp.half_extents), [0.02, 0.04], atol=1e-9)
    assert not fp.is_round
    # a box is grasped across its short side
    yaw = choose_yaw(fp, [])
    axis = motion.closing_axis(yaw)
    assert abs(abs(axis @ fp.axes[1]) - 1.0) < 0.02
    # a round object next to a neighbour on +x: the fingers must not close along x
    can = footprint_of_points(_box_points((0.0, 0.0), (0.06, 0.06), 0.0))
    other = footprint_of_points(_box_points((0.09, 0.0), (0.05, 0.05), 0.0))
    axis = motion.closing_axis(choose_yaw(can, [other]))
    assert abs(axis[0]) < 0.5


def test_small_objects_are_grasped_across_either_side_and_low_neighbours_are_ignored():
    # a bottle-sized footprint (5 x 3.6 cm) whose short side lies along y: fingers closing along y (yaw 0)
    # span its long side, which still fits, so the wrist does not turn a quarter round
    bottle = footprint_of_points(_box_points((0.0, 0.0), (0.036, 0.05), 0.0, z=(0.0, 0.16)))
    assert not bottle.is_round
    assert abs(choose_yaw(bottle, [])) < 1e-9
    # a long box must still be grasped across its short side, however far the wrist has to turn
    box = footprint_of_points(_box_points((0.0, 0.0), (0.04, 0.08), 0.0))
    assert (
        abs(abs(choose_yaw(box, [])) - math.pi / 2) <= math.radians(10) + 1e-9
    )  # the grid allows 10 degrees off
    # a low box beside the bottle cannot meet fingers closing at the bottle's neck; a tall one can
    low = footprint_of_points(_box_points((0.0, 0.08), (0.05, 0.05), 0.0, z=(0.0, 0.02)))
    tall = footprint_of_points(_box_points((0.0, 0.08), (0.05, 0.05), 0.0, z=(0.0, 0.15)))
    assert reachable_neighbours([low, tall], grasp_z=0.13) == [tall]


def test_yaw_jitter_perturbs_the_chosen_grasp_and_never_flips_the_turn():
    # neighbours all round but clear along x: a quarter turn. +90 and -90 degrees are the same grasp; a
    # small jitter either way must not pick the other one (the demos of one scene would turn both ways)
    can = footprint_of_points(_box_points((0.0, 0.0), (0.06, 0.06), 0.0))
    others = [
        footprint_of_points(_box_points((0.07 * math.cos(a), 0.07 * math.sin(a)), (0.03, 0.03), 0.0))
        for a in np.deg2rad([90, -90, 45, 135, -45, -135])
    ]
    chosen = choose_yaw(can, others)
    assert abs(abs(chosen) - math.pi / 2) < 0.01
    for jitter in (-0.15, -0.05, 0.05, 0.15):
        assert choose_yaw(can, others, jitter) == pytest.approx(chosen + jitter)


def test_unsupported_task_raises():
    from sim.envs import resolve_task
    from sim.experts import UnsupportedTaskError, make_expert, supported_tasks

    assert supported_tasks("libero_object") == list(range(10))
    assert supported_tasks("libero_goal") == list(range(10))
    with pytest.raises(UnsupportedTaskError, match="no reliable scripted expert"):
        make_expert(resolve_task("libero_10", 0), seed=0)


@pytest.mark.sim
def test_expert_succeeds_closed_loop():
    from sim.envs import EnvConfig, make_env
    from sim.experts import make_expert

    with make_env("libero_object", 6, EnvConfig(cameras=False)) as env:  # butter: a flat box
        expert = make_expert(env.task, seed=3)
        env.reset(1)
        expert.reset(env)
        success = False
        while not success and env.steps < env.max_steps and not expert.failed:
            _, success = env.step(expert.act(env))
        assert success, f"expert failed after {env.steps} steps (params {expert.params})"


def _run_expert(suite: str, task: int, init: int, seed: int) -> None:
    from sim.envs import EnvConfig, make_env
    from sim.experts import make_expert

    with make_env(suite, task, EnvConfig(cameras=False)) as env:
        expert = make_expert(env.task, seed=seed)
        env.reset(init)
        expert.reset(env)
        success = False
        while not success and env.steps < env.max_steps and not expert.failed:
            _, success = env.step(expert.act(env))
        assert success, f"{env.task.name}: expert failed after {env.steps} steps (params {expert.params})"


@pytest.mark.sim
def test_drawer_expert_opens_the_middle_drawer():
    """LIBERO-GOAL 0: grasp the handle, pull until LIBERO's Open predicate holds."""
    _run_expert("libero_goal", 0, init=20, seed=1)


@pytest.mark.sim
def test_knob_expert_turns_on_the_stove():
    """LIBERO-GOAL 7: grip the knob's fin, twist until LIBERO's Turnon predicate holds."""
    _run_expert("libero_goal", 7, init=20, seed=1)


@pytest.mark.sim
def test_drawer_place_expert_puts_the_bowl_in_the_top_drawer():
    """LIBERO-GOAL 3: pull the top drawer partly open, let go, pick the bowl by its rim, lower it into the
    drawer until LIBERO's In predicate holds."""
    _run_expert("libero_goal", 3, init=20, seed=1)


@pytest.mark.sim
def test_push_expert_pushes_the_plate_to_the_front_of_the_stove():
    """LIBERO-GOAL 5: fingers inside the plate's rim push it out past the cream cheese and back into the stove's
    front region, until LIBERO's On predicate holds."""
    _run_expert("libero_goal", 5, init=20, seed=1)
