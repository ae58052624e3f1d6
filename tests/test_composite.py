"""The BDDL-planned expert (``sim.experts.composite``): stages of a plan, the experts built for them, and how
``GoalExpert`` hands over from one stage to the next, without MuJoCo (fake env and fake stage experts)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from libero.libero import get_libero_path

from sim.experts import motion
from sim.experts.articulated import (
    DoorCloseExpert,
    DoorOpenExpert,
    DrawerCloseExpert,
    DrawerOpenExpert,
    KnobTurnExpert,
    _horizontal_quat,
)
from sim.experts.base import Expert, UnsupportedTaskError
from sim.experts.composite import (
    WITHDRAW,
    GoalExpert,
    Stage,
    _approach_axis,
    missing_skills,
    stages,
)
from sim.experts.drawer_place import DrawerPlaceExpert
from sim.experts.goal import Close, In, On, Open, Skill, TurnOff, parse_bddl, plan, scene_info, task_bddl_path
from sim.experts.pick_place import PickPlaceExpert
from sim.experts.side_place import SidePlaceExpert
from train.protocols import PROTOCOLS

BDDL_ROOT = Path(get_libero_path("bddl_files"))
LIBERO_50 = PROTOCOLS["libero_50"].base + PROTOCOLS["libero_50"].lifelong


def _stages_of(folder: str, name: str):
    task = parse_bddl(BDDL_ROOT / folder / f"{name}.bddl")
    return task, stages(plan(task.goal, scene_info(task)))


def _skills(stage_list) -> list[str]:
    return [st.step.skill.value for st in stage_list]


def test_opening_that_only_lets_the_object_in_joins_the_placement():
    """LIBERO-GOAL 3: the plan opens the top drawer for the bowl; DrawerPlaceExpert does both."""
    task = parse_bddl(task_bddl_path("libero_goal", 3))
    p = plan(task.goal, scene_info(task))
    assert [s.skill for s in p.steps] == [Skill.OPEN_DRAWER, Skill.PLACE_IN_DRAWER]
    st = stages(p)
    assert _skills(st) == ["place_in_drawer"]
    assert st[0].until == (In("akita_black_bowl_1", "wooden_cabinet_1_top_region"),)
    assert st[0].step.joint == "wooden_cabinet_1_top_level"


def test_a_placement_into_a_drawer_knows_whether_a_later_stage_closes_it():
    task, st = _stages_of(
        "libero_10", "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it"
    )
    assert [s.closed_after for s in st] == [True, False]
    expert = GoalExpert(task, st, seed=0)
    assert expert.experts[0].place.inside == ("white_cabinet_1", "white_cabinet_1_bottom_level")
    task, st = _stages_of(
        "libero_90", "KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet_and_put_the_bowl_in_it"
    )
    assert [s.closed_after for s in st] == [False, False]
    assert GoalExpert(task, st, seed=0).experts[0].place.inside is None


def test_the_goals_own_open_comes_after_the_placement_into_that_drawer():
    _, st = _stages_of(
        "libero_90", "KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet_and_put_the_bowl_in_it"
    )
    assert _skills(st) == ["place_in_drawer", "open_drawer"]
    assert st[1].until == (Open("wooden_cabinet_1_top_region"),)


def test_each_stage_ends_on_its_own_goal_predicate():
    _, st = _stages_of(
        "libero_10", "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it"
    )
    assert _skills(st) == ["place_in_drawer", "close_drawer"]
    assert [s.until for s in st] == [
        (In("akita_black_bowl_1", "white_cabinet_1_bottom_region"),),
        (Close("white_cabinet_1_bottom_region"),),
    ]


@pytest.mark.parametrize("ref", LIBERO_50, ids=lambda t: f"{t.suite}_{t.index}")
def test_every_libero_50_task_builds_its_stages_experts(ref):
    """Every goal's stages all have an expert, built on the plan's names."""
    path = task_bddl_path(ref.suite, ref.index)
    task = parse_bddl(path)
    st = stages(plan(task.goal, scene_info(task)))
    assert missing_skills(st) == ()
    expert = GoalExpert.from_bddl(path, seed=0)
    kinds = {
        Skill.PICK_PLACE: PickPlaceExpert,
        Skill.PLACE_FROM_SIDE: SidePlaceExpert,
        Skill.PLACE_IN_DRAWER: DrawerPlaceExpert,
        Skill.OPEN_DRAWER: DrawerOpenExpert,
        Skill.CLOSE_DRAWER: DrawerCloseExpert,
        Skill.CLOSE_DOOR: DoorCloseExpert,
        Skill.OPEN_DOOR: DoorOpenExpert,
        Skill.TURN_ON: KnobTurnExpert,
        Skill.TURN_OFF: KnobTurnExpert,
    }
    for stage, e in zip(st, expert.experts, strict=True):
        assert type(e) is kinds[stage.step.skill]
        params = e.params
        if stage.step.skill == Skill.PICK_PLACE:
            assert (params["object"], params["target"]["name"]) == (stage.step.obj, stage.step.target)
            region = task.regions.get(stage.step.target)
            assert params["target"]["kind"] == ("site" if region else "object")
            assert params["target"]["support"] == (region.target if region else None)
        elif stage.step.skill == Skill.PLACE_FROM_SIDE:
            assert (params["object"], params["region"]) == (stage.step.obj, stage.step.target)
            assert params["fixture"] == task.regions[stage.step.target].target
        elif stage.step.skill == Skill.PLACE_IN_DRAWER:
            assert params["drawer"]["joint"] == stage.step.joint
            assert params["place"]["target"]["name"] == stage.step.target
        else:
            assert (params["fixture"], params["joint"]) == (stage.step.obj, stage.step.joint)
            assert (
                params["expert"]
                == {
                    Skill.OPEN_DRAWER: "drawer_open",
                    Skill.CLOSE_DRAWER: "drawer_close",
                    Skill.CLOSE_DOOR: "door_close",
                    Skill.OPEN_DOOR: "door_open",
                    Skill.TURN_ON: "knob_turn",
                    Skill.TURN_OFF: "knob_turn_off",
                }[stage.step.skill]
            )
    assert [s["skill"] for s in expert.params["stages"]] == _skills(st)


def test_stage_experts_draw_their_own_seeds_from_the_goal_experts():
    path = BDDL_ROOT / "libero_10" / "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove.bddl"
    a, b, c = (GoalExpert.from_bddl(path, seed) for seed in (1, 1, 2))
    assert [e.seed for e in a.experts] == [e.seed for e in b.experts]
    assert a.experts[0].seed != a.experts[1].seed and a.experts[0].seed != c.experts[0].seed


def test_the_approach_axis_points_down_from_above_and_into_a_handle_from_the_front():
    assert np.allclose(_approach_axis(motion.DOWN_QUAT), [0, 0, -1])
    pull = np.array([0.0, -1.0])
    assert np.allclose(_approach_axis(_horizontal_quat(pull)), [0, 1, 0], atol=1e-9)


# -- GoalExpert's hand-over, on a fake env ------------------------------------------------------------------


class _FakeExpert(Expert):
    def __init__(self, name: str, log: list[str]) -> None:
        super().__init__(0)
        self.name = name
        self.log = log

    @property
    def params(self) -> dict[str, Any]:
        return {"expert": self.name}

    def reset(self, env: Any) -> None:
        self.log.append(f"reset {self.name}")

    def act(self, env: Any) -> np.ndarray:
        self.log.append(f"act {self.name}")
        return np.full(7, 0.5)


def _fake_env(true: set[tuple[str, ...]]) -> Any:
    """The pose of a gripper pointing down at the origin, and LIBERO's predicate check over ``true``."""
    raw = {"robot0_eef_pos": np.zeros(3), "robot0_eef_quat": motion.DOWN_QUAT}
    return SimpleNamespace(
        raw_obs=raw, robosuite_env=SimpleNamespace(_eval_predicate=lambda s: tuple(s) in true)
    )


def _goal_expert(log: list[str]) -> GoalExpert:
    expert = GoalExpert.from_bddl(
        BDDL_ROOT
        / "libero_90"
        / "KITCHEN_SCENE4_close_the_bottom_drawer_of_the_cabinet_and_open_the_top_drawer.bddl",
        seed=0,
    )
    assert _skills(expert.stages) == ["close_drawer", "open_drawer"]
    expert.experts = [_FakeExpert("close", log), _FakeExpert("open", log)]
    return expert


def test_a_stage_runs_until_its_predicate_holds_then_the_hand_lets_go_and_withdraws():
    log: list[str] = []
    true: set[tuple[str, ...]] = set()
    env = _fake_env(true)
    expert = _goal_expert(log)
    expert.reset(env)
    for _ in range(3):
        assert np.allclose(expert.act(env), 0.5)
    assert log == ["reset close"] + ["act close"] * 3
    true.add(("close", "white_cabinet_1_bottom_region"))
    action = expert.act(env)  # let go: hold still, gripper open
    assert action[-1] == motion.GRIP_OPEN and np.allclose(action[:3], 0)
    steps = 1
    while expert.index == 0:
        action = expert.act(env)
        steps += 1
        assert steps < 50
    # the fake hand never moves, so the withdrawal runs to its timeout, commanding a move up (away from the
    # way the gripper points) all along
    assert log[-2:] == ["reset open", "act open"] and log.count("act close") == 3
    assert np.allclose(action, 0.5)


def test_the_withdrawal_backs_off_up_when_the_gripper_points_down():
    env = _fake_env({("close", "white_cabinet_1_bottom_region")})
    expert = _goal_expert([])
    expert.reset(env)
    expert.act(env)
    for _ in range(10):  # past the let-go hold
        action = expert.act(env)
    assert action[2] > 0 and np.allclose(action[:2], 0) and action[-1] == motion.GRIP_OPEN
    assert WITHDRAW / motion.POS_SCALE > 1  # a full-speed step: the servo clips to 1
    assert action[2] == pytest.approx(1.0)


def test_a_stage_whose_goal_already_holds_is_skipped_without_a_hand_over():
    """Three stages; once the first ends, the second's predicate holds too: the third runs next."""
    log: list[str] = []
    task = parse_bddl(
        BDDL_ROOT
        / "libero_90"
        / "KITCHEN_SCENE4_close_the_bottom_drawer_of_the_cabinet_and_open_the_top_drawer.bddl"
    )
    close_bottom, open_top = stages(plan(task.goal, scene_info(task)))
    close_top = Stage(
        replace(close_bottom.step, goal=Close("white_cabinet_1_top_region")),
        (Close("white_cabinet_1_top_region"),),
    )
    expert = GoalExpert(task, (close_bottom, open_top, close_top), seed=0)
    expert.experts = [_FakeExpert(n, log) for n in ("a", "b", "c")]
    true: set[tuple[str, ...]] = set()
    env = _fake_env(true)
    expert.reset(env)
    expert.act(env)
    true |= {("close", "white_cabinet_1_bottom_region"), ("open", "white_cabinet_1_top_region")}
    while expert.index == 0:
        expert.act(env)
    assert expert.index == 2 and log == ["reset a", "act a", "reset c", "act c"]


def test_the_last_stage_never_hands_over():
    log: list[str] = []
    true = {("close", "white_cabinet_1_bottom_region"), ("open", "white_cabinet_1_top_region")}
    expert = _goal_expert(log)
    env = _fake_env(true)
    expert.reset(env)
    expert.index = 1
    for _ in range(5):
        assert np.allclose(expert.act(env), 0.5)
    assert expert.withdrawing is None


def test_failed_follows_the_running_stage():
    log: list[str] = []
    expert = _goal_expert(log)
    env = _fake_env(set())
    expert.reset(env)
    expert.experts[0].failed = True
    expert.act(env)
    assert expert.failed


def test_goal_predicate_types_map_to_libero_names():
    from sim.experts.composite import _PREDICATE_NAMES

    assert _PREDICATE_NAMES[On] == "on" and _PREDICATE_NAMES[TurnOff] == "turnoff"


# -- where placements into a shared region go ---------------------------------------------------------------


def test_placements_into_one_region_are_numbered():
    _, st = _stages_of("libero_10", "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove")
    assert [s.slot for s in st] == [(0, 2), (1, 2)]
    _, single = _stages_of("libero_10", "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it")
    assert [s.slot for s in single] == [(0, 1), (0, 1)]


def test_slots_spread_along_the_regions_longer_side():
    from sim.experts.pick_place import slot_offset

    half = np.array([0.075, 0.05, 0.002])
    assert np.allclose(slot_offset(half, 0, 1), 0)
    assert np.allclose(slot_offset(half, 0, 2), [-0.045, 0]) and np.allclose(
        slot_offset(half, 1, 2), [0.045, 0]
    )
    assert np.allclose(slot_offset(np.array([0.02, 0.1, 0.0]), 1, 2), [0, 0.06])


def _box(center, half, yaw=0.0):
    from sim.experts.scene import Footprint

    c, s = np.cos(yaw), np.sin(yaw)
    return Footprint(
        np.asarray(center, float), np.array([[c, s], [-s, c]]), np.asarray(half, float), 0.0, 0.1
    )


def test_footprint_gap_is_the_separation_of_the_rectangles():
    from sim.experts.pick_place import footprint_gap

    a = _box([0, 0], [0.05, 0.03])
    assert footprint_gap(a, _box([0.15, 0], [0.05, 0.03])) == pytest.approx(0.05)
    assert footprint_gap(a, _box([0, 0.1], [0.05, 0.03])) == pytest.approx(0.04)
    assert footprint_gap(a, _box([0.06, 0.0], [0.05, 0.03])) < 0  # overlapping
    # a rectangle turned 45 degrees: its corner reaches 0.05 * sqrt(2) along x
    assert footprint_gap(a, _box([0.2, 0], [0.05, 0.05], np.pi / 4)) == pytest.approx(
        0.15 - 0.05 * np.sqrt(2)
    )


def test_free_spot_keeps_the_wanted_point_when_clear_and_moves_beside_what_is_there():
    from sim.experts.pick_place import SPREAD_GAP, footprint_gap, free_spot

    held = _box([0, 0], [0.04, 0.03])
    centre, half = np.array([0.0, 0.0, 0.9]), np.array([0.075, 0.075, 0.002])
    wanted = np.array([0.01, 0.0])
    spot = free_spot(centre, half, held, np.zeros(2), [], wanted)
    assert np.allclose(spot, wanted)
    first = _box([-0.045, 0.0], [0.04, 0.03])
    spot = free_spot(centre, half, held, np.zeros(2), [first], wanted)
    moved = _box(spot, [0.04, 0.03])
    assert footprint_gap(moved, first) >= SPREAD_GAP and np.all(np.abs(spot - centre[:2]) <= half[:2])
    # nothing fits: the wanted point
    crowded = [_box([0, 0], [0.2, 0.2])]
    assert np.allclose(free_spot(centre, half, held, np.zeros(2), crowded, wanted), wanted)


def test_a_skill_without_an_expert_is_named_when_the_goal_expert_is_built():
    task, st = _stages_of("libero_90", "KITCHEN_SCENE4_put_the_wine_bottle_on_the_wine_rack")
    pushed = (replace(st[0], step=replace(st[0].step, skill=Skill.PUSH)),)
    assert missing_skills(pushed) == (Skill.PUSH,)
    with pytest.raises(UnsupportedTaskError, match="push"):
        GoalExpert(task, pushed, seed=0)


# -- where a placement's origin must land: LIBERO's own region test -----------------------------------------


def test_a_region_placement_carries_its_goals_predicate():
    from sim.experts.composite import _place_target

    task, st = _stages_of("libero_90", "KITCHEN_SCENE4_put_the_wine_bottle_on_the_wine_rack")
    target = _place_target(st[0], task)
    assert (target.name, target.predicate, target.support) == ("wine_rack_1_top_region", "on", "wine_rack_1")
    task, st = _stages_of("libero_90", "KITCHEN_SCENE9_put_the_frying_pan_on_the_cabinet_shelf")
    assert _place_target(st[0], task).predicate == "in"


def _spot(monkeypatch, holds, wanted):
    """``region_spot`` on a fake scene where LIBERO's test of a point is ``holds(x, y)``."""
    from sim.experts import pick_place

    monkeypatch.setattr(pick_place, "region_test", lambda env, site, predicate: lambda p: holds(p[0], p[1]))
    monkeypatch.setattr(pick_place, "site_box", lambda env, site: (np.zeros(3), np.full(3, 0.1)))
    target = pick_place.PlaceTarget("site", "rack_top_region", origin=True, predicate="on")
    return pick_place.region_spot(None, target, np.asarray(wanted, float))


def test_region_spot_keeps_a_drop_point_where_the_test_holds_all_round(monkeypatch):
    assert np.allclose(_spot(monkeypatch, lambda x, y: True, [0.01, 0.02]), [0.01, 0.02])


def test_region_spot_moves_the_drop_point_to_the_nearest_with_margin(monkeypatch):
    from sim.experts.pick_place import SPOT_MARGIN, SPOT_STEP

    # like the wine rack: the test holds only behind the bar's front edge at y = -0.231
    spot = _spot(monkeypatch, lambda x, y: y < -0.231, [0.0, -0.225])
    assert spot[0] == pytest.approx(0.0)
    assert -0.231 - SPOT_MARGIN - SPOT_STEP <= spot[1] < -0.231 - SPOT_MARGIN
    # nowhere within reach: the wanted point
    assert np.allclose(_spot(monkeypatch, lambda x, y: y < -0.5, [0.0, -0.225]), [0.0, -0.225])


# -- the open side of a region under a board (no simulator: a fake shelf) -----------------------------------


def _slab(lo, hi) -> np.ndarray:
    """The 8 corners of an axis-aligned box."""
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def test_opening_is_the_face_no_board_or_wall_of_the_fixture_blocks(monkeypatch):
    """A shelf's lower layer: walls at either x end, a back at -y, a board above; open towards +y, though the
    robot stands at -x."""
    from sim.experts import side_place

    centre, half = np.array([0.0, -0.27, 0.934]), np.array([0.156, 0.086, 0.035])
    walls = [
        _slab([-0.163, -0.362, 0.92], [-0.147, -0.172, 1.13]),
        _slab([0.147, -0.362, 0.92], [0.163, -0.172, 1.13]),
        _slab([-0.16, -0.362, 0.92], [0.16, -0.358, 1.13]),  # back
        _slab([-0.153, -0.358, 0.989], [0.153, -0.18, 0.991]),  # the board above
    ]
    monkeypatch.setattr(side_place, "_site_frame", lambda env, site: (centre, np.eye(3), half))
    monkeypatch.setattr(side_place, "part_boxes", lambda env, name: walls)
    env = SimpleNamespace(
        robosuite_env=SimpleNamespace(robots=[SimpleNamespace(base_pos=[-0.66, 0.0, 0.91])])
    )
    o = side_place.opening(env, "shelf", "shelf_bottom_region")
    assert np.allclose(o.out, [0, 1]) and abs(o.across @ o.out) < 1e-9
    assert o.face == pytest.approx(-0.184) and o.back == pytest.approx(-0.356)
    assert o.front == pytest.approx(-0.172)  # the walls stand 1.2 cm out of the region's face
    assert (o.z_lo, o.z_hi) == (pytest.approx(0.899), pytest.approx(0.969))
