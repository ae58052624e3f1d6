"""LIBERO BDDL files read into typed goals and planned into skill steps (``sim.experts.goal``), without MuJoCo:
every LIBERO-90 / LIBERO-10 file parses, every LIBERO-50 goal plans, and the step order on hand-checked tasks."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest
from libero.libero import get_libero_path

from sim.experts import make_expert
from sim.experts.goal import (
    DOOR_FIXTURES,
    FROM_SIDE_SITES,
    PREDICATES,
    BddlError,
    BddlTask,
    Close,
    In,
    On,
    Open,
    Plan,
    Skill,
    TurnOn,
    arguments,
    articulated_assets,
    parse_bddl,
    plan,
    scene_info,
    task_bddl_path,
)
from train.protocols import PROTOCOLS

BDDL_ROOT = Path(get_libero_path("bddl_files"))
LIBERO_100_FILES = sorted((BDDL_ROOT / "libero_90").glob("*.bddl")) + sorted(
    (BDDL_ROOT / "libero_10").glob("*.bddl")
)
LIBERO_50 = PROTOCOLS["libero_50"].base + PROTOCOLS["libero_50"].lifelong
ARTICULATED = {
    Skill.OPEN_DRAWER,
    Skill.CLOSE_DRAWER,
    Skill.OPEN_DOOR,
    Skill.CLOSE_DOOR,
    Skill.TURN_ON,
    Skill.TURN_OFF,
}


def _plan_of(path: Path) -> tuple[BddlTask, Plan]:
    task = parse_bddl(path)
    return task, plan(task.goal, scene_info(task))


def _libero_90(name: str) -> Path:
    return BDDL_ROOT / "libero_90" / f"{name}.bddl"


def _libero_10(name: str) -> Path:
    return BDDL_ROOT / "libero_10" / f"{name}.bddl"


def _steps(p: Plan) -> list[tuple[str, str, str]]:
    return [(s.skill.value, s.obj, s.target) for s in p.steps]


def test_libero_50_files_are_fifty_kitchen_files_among_libero_90_and_10():
    paths = {task_bddl_path(t.suite, t.index).resolve() for t in LIBERO_50}
    assert len(paths) == 50 and all(p.name.startswith("KITCHEN_SCENE") for p in paths)
    assert paths <= {p.resolve() for p in LIBERO_100_FILES}
    assert len(LIBERO_100_FILES) == 100


@pytest.mark.parametrize("path", LIBERO_100_FILES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_every_libero_90_and_10_file_parses_into_known_predicates_on_names_it_defines(path: Path):
    task = parse_bddl(path)
    assert task.goal and task.language
    known = set(task.fixtures) | set(task.objects)
    for p in task.goal:
        assert type(p) in PREDICATES.values()
        for name in arguments(p):
            assert name in known or task.regions[name].target in known, (path.name, p)


def test_the_goals_use_exactly_the_six_predicates():
    used = {type(p) for path in LIBERO_100_FILES for p in parse_bddl(path).goal}
    assert used == set(PREDICATES.values())


def test_typed_names_regions_and_init_are_read():
    task = parse_bddl(
        _libero_90("KITCHEN_SCENE10_put_the_butter_at_the_back_in_the_top_drawer_of_the_cabinet_and_close_it")
    )
    assert task.objects["butter_1"] == task.objects["butter_2"] == "butter"  # "butter_1 butter_2 - butter"
    assert task.fixtures == {"kitchen_table": "kitchen_table", "wooden_cabinet_1": "wooden_cabinet"}
    zone = task.regions["kitchen_table_butter_back_init_region"]
    assert zone.target == "kitchen_table" and zone.ranges == (
        (-0.125, 0.17500000000000002, -0.07500000000000001, 0.225),
    )
    drawer = task.regions["wooden_cabinet_1_top_region"]
    assert drawer.target == "wooden_cabinet_1" and drawer.site == "top_region" and drawer.ranges == ()
    assert Open("wooden_cabinet_1_top_region") in task.init
    assert task.goal == (In("butter_2", "wooden_cabinet_1_top_region"), Close("wooden_cabinet_1_top_region"))


@pytest.mark.parametrize("ref", LIBERO_50, ids=lambda t: f"{t.suite}_{t.index}")
def test_every_libero_50_goal_plans_each_open_predicate_to_a_step(ref):
    task, p = _plan_of(task_bddl_path(ref.suite, ref.index))
    assert p.steps
    achieved = {s.goal for s in p.steps}
    assert set(task.goal) == achieved | set(p.holds_at_init)
    for s in p.steps:
        assert s.obj in set(task.fixtures) | set(task.objects)
        assert (s.joint is not None) == (s.skill in ARTICULATED or s.skill == Skill.PLACE_IN_DRAWER)
    assert p.covered == all(s.expert is not None for s in p.steps)


def test_in_a_closed_drawer_opens_it_first_and_the_goals_open_is_that_step():
    _, p = _plan_of(_libero_90("KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet_and_put_the_bowl_in_it"))
    assert _steps(p) == [
        ("open_drawer", "wooden_cabinet_1", "wooden_cabinet_1_top_region"),
        ("place_in_drawer", "akita_black_bowl_1", "wooden_cabinet_1_top_region"),
    ]
    assert p.steps[0].joint == "wooden_cabinet_1_top_level" and p.steps[0].goal == Open(
        "wooden_cabinet_1_top_region"
    )
    assert [s.expert for s in p.steps] == ["DrawerOpenExpert", "DrawerPlaceExpert"] and p.covered


def test_in_an_open_drawer_then_close_places_before_closing_whatever_the_goal_order():
    task, p = _plan_of(
        _libero_10("KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it")
    )
    assert isinstance(task.goal[0], Close)  # the file lists Close first
    assert _steps(p) == [
        ("place_in_drawer", "akita_black_bowl_1", "white_cabinet_1_bottom_region"),
        ("close_drawer", "white_cabinet_1", "white_cabinet_1_bottom_region"),
    ]
    assert [s.expert for s in p.steps] == ["DrawerPlaceExpert", "DrawerCloseExpert"] and p.covered


def test_two_on_keep_goal_order_and_a_goal_true_at_init_gets_no_step():
    _, p = _plan_of(_libero_10("KITCHEN_SCENE8_put_both_moka_pots_on_the_stove"))
    assert _steps(p) == [
        ("pick_place", "moka_pot_1", "flat_stove_1_cook_region"),
        ("pick_place", "moka_pot_2", "flat_stove_1_cook_region"),
    ]
    assert p.holds_at_init == (TurnOn("flat_stove_1"),) and p.covered


def test_turn_on_comes_before_putting_the_pot_on_the_stove():
    _, p = _plan_of(_libero_10("KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"))
    assert _steps(p) == [
        ("turn_on", "flat_stove_1", "flat_stove_1"),
        ("pick_place", "moka_pot_1", "flat_stove_1_cook_region"),
    ]
    assert p.steps[0].joint == "flat_stove_1_button" and p.steps[0].expert == "KnobTurnExpert"


def test_close_a_drawer_nothing_goes_into_comes_first():
    _, p = _plan_of(
        _libero_90("KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet_and_put_the_black_bowl_on_top_of_it")
    )
    assert [s.skill for s in p.steps] == [Skill.CLOSE_DRAWER, Skill.PICK_PLACE]
    assert p.steps[1].target == "wooden_cabinet_1_top_side"


def test_the_support_is_placed_before_what_is_stacked_on_it():
    task, p = _plan_of(
        _libero_90("LIVING_ROOM_SCENE4_stack_the_left_bowl_on_the_right_bowl_and_place_them_in_the_tray")
    )
    assert task.goal == (
        On("akita_black_bowl_1", "akita_black_bowl_2"),
        In("akita_black_bowl_2", "wooden_tray_1_contain_region"),
    )
    assert _steps(p) == [
        ("pick_place", "akita_black_bowl_2", "wooden_tray_1_contain_region"),
        ("pick_place", "akita_black_bowl_1", "akita_black_bowl_2"),
    ]


def test_microwave_and_shelf_regions_are_reached_from_the_side():
    _, p = _plan_of(_libero_10("KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it"))
    assert _steps(p) == [
        ("place_from_side", "white_yellow_mug_1", "microwave_1_heating_region"),
        ("close_door", "microwave_1", "microwave_1"),
    ]
    assert p.steps[1].joint == "microwave_1_microjoint"
    assert p.covered and p.steps[0].expert == "SidePlaceExpert"
    _, shelf = _plan_of(_libero_90("KITCHEN_SCENE9_put_the_frying_pan_under_the_cabinet_shelf"))
    assert [s.skill for s in shelf.steps] == [Skill.PLACE_FROM_SIDE]


@pytest.mark.parametrize("index", range(10))
def test_libero_goal_plans_name_the_registered_experts_objects_and_targets(index: int):
    """Each LIBERO-GOAL task's registered expert is the plan's last step's expert, on the same names."""
    path = task_bddl_path("libero_goal", index)
    _, p = _plan_of(path)
    expert = make_expert(
        SimpleNamespace(problem_folder="libero_goal", name=path.stem, suite="libero_goal"), seed=0
    )
    last = p.steps[-1]
    assert p.covered and type(expert).__name__ == last.expert
    params = expert.params
    if params["expert"] == "pick_place":
        assert (params["object"], params["target"]["name"]) == (last.obj, last.target)
    elif params["expert"] == "drawer_place":
        assert (params["drawer"]["joint"], params["place"]["object"]) == (p.steps[0].joint, last.obj)
        assert params["place"]["target"]["name"] == last.target
    elif params["expert"] == "plate_push":
        assert (params["object"], params["region"]) == (last.obj, last.target) and last.skill == Skill.PUSH
    else:  # drawer_open, knob_turn
        assert (params["fixture"], params["joint"]) == (last.obj, last.joint)


def test_door_and_from_side_tables_match_the_fixtures_mjcf():
    assets = articulated_assets().parent
    for category in DOOR_FIXTURES:
        text = (assets / "articulated_objects" / f"{category}.xml").read_text()
        assert text.count('type="hinge"') == 1, category
    for category, sites in FROM_SIDE_SITES.items():
        (mjcf,) = [*assets.glob(f"*/{category}.xml"), *assets.glob(f"*/{category}/{category}.xml")]
        assert all(f'name="{s}"' in mjcf.read_text() for s in sites), category


def _write(tmp_path: Path, goal: str, objects: str = "bowl_1 - akita_black_bowl") -> Path:
    path = tmp_path / "bad_task.bddl"
    path.write_text(
        "(define (problem P) (:domain robosuite) (:language do it)\n"
        "  (:regions (r (:target table_1))) (:fixtures table_1 - kitchen_table)\n"
        f"  (:objects {objects}) (:init (On bowl_1 table_1_r))\n  (:goal {goal}))\n"
    )
    return path


def test_a_tiny_written_file_parses(tmp_path: Path):
    task = parse_bddl(_write(tmp_path, "(And (On bowl_1 table_1_r))"))
    assert task.goal == (On("bowl_1", "table_1_r"),) and task.language == "do it"


@pytest.mark.parametrize(
    ("goal", "objects", "says"),
    [
        ("(And (Stack bowl_1 table_1_r))", "bowl_1 - akita_black_bowl", "unknown predicate 'Stack'"),
        ("(And (On bowl_1))", "bowl_1 - akita_black_bowl", "On takes 2 argument(s)"),
        ("(And (On cup_1 table_1_r))", "bowl_1 - akita_black_bowl", "['cup_1']"),
        ("(And (On bowl_1 table_1_r)", "bowl_1 - akita_black_bowl", "unclosed"),
        ("(And (On bowl_1 table_1_r))", "bowl_1 -", "names without a category"),
    ],
)
def test_a_bad_file_is_an_error_naming_the_file_and_the_problem(
    tmp_path: Path, goal: str, objects: str, says: str
):
    path = _write(tmp_path, goal, objects)
    with pytest.raises(BddlError) as err:
        parse_bddl(path)
    assert str(path) in str(err.value) and says in str(err.value)
