"""Scripted experts for LIBERO tasks, driven by privileged simulator state.

``make_expert(task, seed)`` returns an :class:`Expert` for a supported task (``supported_tasks(suite)``)
and raises :class:`UnsupportedTaskError` for the others: LIBERO-OBJECT and LIBERO-GOAL by per-task tables,
LIBERO-50's kitchen tasks planned from their BDDL goals (``composite.GoalExpert``). Usage::

    env = sim.envs.make_env(suite, task)
    expert = make_expert(env.task, seed)
    env.reset(init_index); expert.reset(env)
    while not done: obs, done = env.step(expert.act(env))
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sim.experts.articulated import DrawerOpenExpert, KnobTurnExpert
from sim.experts.base import Expert, UnsupportedTaskError
from sim.experts.composite import GoalExpert
from sim.experts.drawer_place import DrawerPlaceExpert
from sim.experts.pick_place import PickPlaceExpert, PlaceTarget
from sim.experts.push import PlatePushExpert

__all__ = ["Expert", "UnsupportedTaskError", "make_expert", "supported_tasks", "is_supported"]

_OBJECT_TASKS = {
    "pick_up_the_alphabet_soup_and_place_it_in_the_basket": "alphabet_soup_1",
    "pick_up_the_cream_cheese_and_place_it_in_the_basket": "cream_cheese_1",
    "pick_up_the_salad_dressing_and_place_it_in_the_basket": "salad_dressing_1",
    "pick_up_the_bbq_sauce_and_place_it_in_the_basket": "bbq_sauce_1",
    "pick_up_the_ketchup_and_place_it_in_the_basket": "ketchup_1",
    "pick_up_the_tomato_sauce_and_place_it_in_the_basket": "tomato_sauce_1",
    "pick_up_the_butter_and_place_it_in_the_basket": "butter_1",
    "pick_up_the_milk_and_place_it_in_the_basket": "milk_1",
    "pick_up_the_chocolate_pudding_and_place_it_in_the_basket": "chocolate_pudding_1",
    "pick_up_the_orange_juice_and_place_it_in_the_basket": "orange_juice_1",
}
_BASKET = PlaceTarget("site", "basket_1_contain_region", top_object="basket_1", release_gap=0.02)


_GOAL_PICK_PLACE = {
    "put_the_bowl_on_the_stove": (
        "akita_black_bowl_1",
        PlaceTarget("site", "flat_stove_1_cook_region", top_object="flat_stove_1", release_gap=0.02),
    ),
    "put_the_wine_bottle_on_top_of_the_cabinet": (
        "wine_bottle_1",
        PlaceTarget("site", "wooden_cabinet_1_top_side", release_gap=0.015),
    ),
    "put_the_bowl_on_top_of_the_cabinet": (
        "akita_black_bowl_1",
        PlaceTarget("site", "wooden_cabinet_1_top_side", release_gap=0.015),
    ),
    "put_the_cream_cheese_in_the_bowl": ("cream_cheese_1", PlaceTarget("object", "akita_black_bowl_1")),
    "put_the_bowl_on_the_plate": ("akita_black_bowl_1", PlaceTarget("object", "plate_1", release_gap=0.015)),
    "put_the_wine_bottle_on_the_rack": (
        "wine_bottle_1",
        PlaceTarget("site", "wine_rack_1_top_region", release_gap=0.02),
    ),
}


# Articulated fixtures: LIBERO's own joint thresholds (``default_open_ranges``, ``default_turnon_ranges``) decide
# when the drawer counts as open and the stove as on; the top drawer is opened only partly, for the bowl.
_GOAL_ARTICULATED: dict[str, Callable[[int], Expert]] = {
    "open_the_middle_drawer_of_the_cabinet": lambda seed: DrawerOpenExpert(
        "wooden_cabinet_1", "wooden_cabinet_1_middle_level", seed
    ),
    "turn_on_the_stove": lambda seed: KnobTurnExpert("flat_stove_1", "flat_stove_1_button", seed),
    "open_the_top_drawer_and_put_the_bowl_inside": lambda seed: DrawerPlaceExpert(
        "wooden_cabinet_1",
        "wooden_cabinet_1_top_level",
        "akita_black_bowl_1",
        "wooden_cabinet_1_top_region",
        seed,
    ),
}

# Pushing: the plate is a shallow dish with a sloped rim the gripper cannot pinch, so it is pushed from inside,
# round the cream cheese that sits on the direct route.
_GOAL_PUSH: dict[str, Callable[[int], Expert]] = {
    "push_the_plate_to_the_front_of_the_stove": lambda seed: PlatePushExpert(
        "plate_1", "main_table_stove_front_region", "cream_cheese_1", seed
    ),
}


def _pick_place(obj: str, target: PlaceTarget) -> Callable[[int], Expert]:
    return lambda seed: PickPlaceExpert(obj, target, seed)


_REGISTRY: dict[tuple[str, str], Callable[[int], Expert]] = {
    **{("libero_object", name): _pick_place(obj, _BASKET) for name, obj in _OBJECT_TASKS.items()},
    **{("libero_goal", name): _pick_place(obj, target) for name, (obj, target) in _GOAL_PICK_PLACE.items()},
    **{("libero_goal", name): factory for name, factory in _GOAL_ARTICULATED.items()},
    **{("libero_goal", name): factory for name, factory in _GOAL_PUSH.items()},
}


# LIBERO-50's kitchen tasks (LIBERO-90 and LIBERO-10 files): each expert is planned from the task's own BDDL goal
# (``composite.GoalExpert``). Listed are those whose expert succeeded in >= 80% of 20 attempts (docs/demos.md).
_PLANNED: frozenset[tuple[str, str]] = frozenset(
    [
        ("libero_90", "KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet"),
        (
            "libero_90",
            "KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet_and_put_the_black_bowl_on_top_of_it",
        ),
        ("libero_90", "KITCHEN_SCENE10_put_the_black_bowl_in_the_top_drawer_of_the_cabinet"),
        (
            "libero_90",
            "KITCHEN_SCENE10_put_the_butter_at_the_back_in_the_top_drawer_of_the_cabinet_and_close_it",
        ),
        (
            "libero_90",
            "KITCHEN_SCENE10_put_the_butter_at_the_front_in_the_top_drawer_of_the_cabinet_and_close_it",
        ),
        ("libero_90", "KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet_and_put_the_bowl_in_it"),
        ("libero_90", "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate"),
        ("libero_90", "KITCHEN_SCENE1_put_the_black_bowl_on_top_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE2_open_the_top_drawer_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE2_put_the_black_bowl_at_the_back_on_the_plate"),
        ("libero_90", "KITCHEN_SCENE2_put_the_black_bowl_at_the_front_on_the_plate"),
        ("libero_90", "KITCHEN_SCENE2_put_the_middle_black_bowl_on_the_plate"),
        ("libero_90", "KITCHEN_SCENE2_put_the_middle_black_bowl_on_top_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE2_stack_the_black_bowl_at_the_front_on_the_black_bowl_in_the_middle"),
        ("libero_90", "KITCHEN_SCENE2_stack_the_middle_black_bowl_on_the_back_black_bowl"),
        ("libero_90", "KITCHEN_SCENE3_put_the_frying_pan_on_the_stove"),
        ("libero_90", "KITCHEN_SCENE3_put_the_moka_pot_on_the_stove"),
        ("libero_90", "KITCHEN_SCENE3_turn_on_the_stove"),
        ("libero_90", "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_frying_pan_on_it"),
        ("libero_90", "KITCHEN_SCENE4_close_the_bottom_drawer_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE4_close_the_bottom_drawer_of_the_cabinet_and_open_the_top_drawer"),
        ("libero_90", "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE4_put_the_black_bowl_on_top_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE4_put_the_wine_bottle_in_the_bottom_drawer_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE4_put_the_wine_bottle_on_the_wine_rack"),
        ("libero_90", "KITCHEN_SCENE5_close_the_top_drawer_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE5_put_the_black_bowl_in_the_top_drawer_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE5_put_the_black_bowl_on_the_plate"),
        ("libero_90", "KITCHEN_SCENE5_put_the_black_bowl_on_top_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE6_close_the_microwave"),
        ("libero_90", "KITCHEN_SCENE6_put_the_yellow_and_white_mug_to_the_front_of_the_white_mug"),
        ("libero_90", "KITCHEN_SCENE7_open_the_microwave"),
        ("libero_90", "KITCHEN_SCENE7_put_the_white_bowl_on_the_plate"),
        ("libero_90", "KITCHEN_SCENE7_put_the_white_bowl_to_the_right_of_the_plate"),
        ("libero_90", "KITCHEN_SCENE8_put_the_right_moka_pot_on_the_stove"),
        ("libero_90", "KITCHEN_SCENE8_turn_off_the_stove"),
        ("libero_90", "KITCHEN_SCENE9_put_the_frying_pan_on_the_cabinet_shelf"),
        ("libero_90", "KITCHEN_SCENE9_put_the_frying_pan_on_top_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE9_put_the_frying_pan_under_the_cabinet_shelf"),
        ("libero_90", "KITCHEN_SCENE9_put_the_white_bowl_on_top_of_the_cabinet"),
        ("libero_90", "KITCHEN_SCENE9_turn_on_the_stove"),
        ("libero_90", "KITCHEN_SCENE9_turn_on_the_stove_and_put_the_frying_pan_on_it"),
        ("libero_10", "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"),
        (
            "libero_10",
            "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
        ),
        ("libero_10", "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove"),
    ]
)


def is_supported(task: Any) -> bool:
    key = (task.problem_folder, task.name)
    return key in _REGISTRY or key in _PLANNED


def supported_tasks(suite: str) -> list[int]:
    """Indices of the tasks of ``suite`` with a reliable scripted expert."""
    from sim.envs import suite_tasks

    return [t.index for t in suite_tasks(suite) if is_supported(t)]


def make_expert(task: Any, seed: int) -> Expert:
    """The scripted expert of ``task`` (an ``sim.envs.TaskSpec``), its perturbations drawn from ``seed``."""
    key = (task.problem_folder, task.name)
    if key in _PLANNED:
        return GoalExpert.from_bddl(task.bddl_file, seed)
    factory = _REGISTRY.get(key)
    if factory is None:
        raise UnsupportedTaskError(
            f"no reliable scripted expert for {task.problem_folder} task {task.name!r}; "
            f"supported in {task.suite}: {supported_tasks(task.suite)}"
        )
    return factory(seed)
