"""LIBERO-50's BDDL-planned experts (``sim.experts.composite.GoalExpert``, through ``make_expert``) succeed in
real MuJoCo scenes: one task per skill combination the LIBERO-50 plans use, run as ``pipeline demos`` runs
attempt ``a`` (fixed init state 20 + a, expert seed ``_attempt_seed(0, task, a)``, the suite's step limit)."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.sim


def _attempt(suite: str, task: int, attempt: int) -> tuple[bool, list[str], str]:
    """Run the registered expert of the task on one attempt: whether it succeeded, the skills of its stages, and
    where it stopped."""
    from pipeline.demos.generate import _attempt_seed
    from sim.envs import EnvConfig, make_env
    from sim.experts import make_expert
    from sim.experts.composite import GoalExpert

    with make_env(suite, task, EnvConfig(cameras=False)) as env:
        expert = make_expert(env.task, _attempt_seed(0, task, attempt))
        assert isinstance(expert, GoalExpert)
        env.reset(20 + attempt)
        expert.reset(env)
        success = False
        while not success and env.steps < env.max_steps and not expert.failed:
            _, success = env.step(expert.act(env))
        where = f"{env.task.name}: failed after {env.steps} steps in stage {expert.index}"
        return success, [st.step.skill.value for st in expert.stages], where


def _run_planned(suite: str, task: int, attempt: int = 0, tries: int = 1) -> list[str]:
    """Run the registered expert of the task from ``attempt`` on, until one of ``tries`` attempts succeeds;
    returns the skills of its stages."""
    failures = []
    for a in range(attempt, attempt + tries):
        success, skills, where = _attempt(suite, task, a)
        if success:
            return skills
        failures.append(where)
    raise AssertionError("; ".join(failures))


def test_pick_place_onto_an_object():
    """libero_90 13: the front black bowl onto the plate (rim grasp, the plate's top)."""
    assert _run_planned("libero_90", 13) == ["pick_place"]


def test_pick_place_by_a_top_handle_into_a_region():
    """libero_90 19: the moka pot, too wide to straddle, by its lid knob onto the stove's cook region."""
    assert _run_planned("libero_90", 19) == ["pick_place"]


def test_two_placements_share_one_region():
    """libero_10 8: both moka pots on the stove, the second beside the first."""
    assert _run_planned("libero_10", 8) == ["pick_place", "pick_place"]


def test_place_in_a_drawer_open_at_the_start():
    """libero_90 26: the wine bottle into the open bottom drawer."""
    assert _run_planned("libero_90", 26) == ["place_in_drawer"]


def test_open_a_drawer():
    """libero_90 7: pull the top drawer open past LIBERO's threshold."""
    assert _run_planned("libero_90", 7) == ["open_drawer"]


def test_close_a_bottom_drawer():
    """libero_90 22: push the white cabinet's low bottom drawer shut."""
    assert _run_planned("libero_90", 22) == ["close_drawer"]


def test_close_a_drawer_then_put_a_bowl_on_the_cabinet():
    """libero_90 1: close the top drawer, then the bowl onto the cabinet's top."""
    assert _run_planned("libero_90", 1) == ["close_drawer", "pick_place"]


def test_close_a_drawer_then_open_another():
    """libero_90 23: push the bottom drawer shut, then pull the top one open past LIBERO's threshold. Its expert
    succeeds in 16-19 of 20 attempts and episodes are not bit-exact from run to run, so one of three must."""
    assert _run_planned("libero_90", 23, attempt=1, tries=3) == ["close_drawer", "open_drawer"]


def test_place_in_a_drawer_then_close_it():
    """libero_90 4: the front butter into the open top drawer, then push it shut."""
    assert _run_planned("libero_90", 4) == ["place_in_drawer", "close_drawer"]


def test_open_a_drawer_part_way_to_place_then_fully():
    """libero_90 8: open the top drawer and put the bowl in: DrawerPlaceExpert opens it part way and places,
    then the goal's own Open pulls it past LIBERO's threshold."""
    assert _run_planned("libero_90", 8, attempt=1) == ["place_in_drawer", "open_drawer"]


def test_turn_the_stove_on():
    assert _run_planned("libero_90", 20) == ["turn_on"]


def test_turn_the_stove_off():
    """libero_90 39: twist the knob back from about 1.5 rad into LIBERO's off range (below 0)."""
    assert _run_planned("libero_90", 39) == ["turn_off"]


def test_turn_the_stove_on_then_put_the_moka_pot_on_it():
    assert _run_planned("libero_10", 2) == ["turn_on", "pick_place"]


def test_close_the_microwave_door():
    """libero_90 33: push the open door round its hinge until LIBERO's Close holds."""
    assert _run_planned("libero_90", 33) == ["close_door"]


def test_open_the_microwave_door():
    """libero_90 35: grip the handle's bar and swing the door open past LIBERO's threshold."""
    assert _run_planned("libero_90", 35) == ["open_door"]


def test_place_from_side_onto_a_shelf_layer_under_a_board():
    """libero_90 40: the frying pan, held by its handle and sagging, goes into the two-layer shelf's upper layer
    from its open side, low end first, the hand outside."""
    assert _run_planned("libero_90", 40) == ["place_from_side"]
