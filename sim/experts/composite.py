"""An expert for a LIBERO task planned from its own BDDL goal: ``sim.experts.goal.plan``'s steps run in turn,
each by the skill expert for it, built from the names the BDDL file and the scene give.

``stages(plan)`` turns the plan's steps into :class:`Stage` s (no simulator): the opening of a drawer that only
lets a placement in is done by ``DrawerPlaceExpert`` with that placement, and a goal's own ``Open`` of that
drawer comes after the placement (``DrawerPlaceExpert`` opens part way: fully open, the drawer overhangs the
object it reaches for). :class:`GoalExpert` runs the stages: a stage ends when LIBERO's own predicates for it
hold in the scene; then the hand lets go and withdraws along its approach axis, and the next stage's expert
is reset from the scene as it then is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from sim.experts import motion
from sim.experts.articulated import (
    DoorCloseExpert,
    DoorOpenExpert,
    DrawerCloseExpert,
    DrawerOpenExpert,
    KnobTurnExpert,
)
from sim.experts.base import Expert, UnsupportedTaskError, Waypoint, WaypointFollower
from sim.experts.drawer_place import DrawerPlaceExpert
from sim.experts.goal import (
    PREDICATES,
    BddlTask,
    In,
    Open,
    Plan,
    Predicate,
    Skill,
    Step,
    arguments,
    parse_bddl,
    plan,
    scene_info,
)
from sim.experts.pick_place import PickPlaceExpert, PlaceTarget
from sim.experts.scene import eef_pose
from sim.experts.side_place import SidePlaceExpert

WITHDRAW = 0.06  # how far the open hand backs off along its approach axis between stages, metres

_PREDICATE_NAMES = {cls: name for name, cls in PREDICATES.items()}


@dataclass(frozen=True)
class Stage:
    """One expert's turn: the step it performs, the goal predicates whose holding ends it, and for a placement
    into a region several placements share, which of them it is (k of n: ``pick_place.slot_offset``), and for a
    placement into a drawer, whether a later stage closes that drawer."""

    step: Step
    until: tuple[Predicate, ...]
    slot: tuple[int, int] = (0, 1)
    closed_after: bool = False  # a placement into a drawer that a later stage closes


def stages(p: Plan) -> tuple[Stage, ...]:
    """The plan's steps as stages, in order. An opening step followed by the placement into the same drawer
    joins it (``DrawerPlaceExpert`` opens the drawer itself); if the opening is the goal's own ``Open``, it
    becomes a stage of its own after the placement."""
    out: list[Stage] = []
    steps = list(p.steps)
    i = 0
    while i < len(steps):
        s = steps[i]
        nxt = steps[i + 1] if i + 1 < len(steps) else None
        if (
            s.skill == Skill.OPEN_DRAWER
            and nxt is not None
            and nxt.skill == Skill.PLACE_IN_DRAWER
            and nxt.target == s.target
        ):
            out.append(Stage(nxt, (nxt.goal,)))
            if isinstance(s.goal, Open):
                out.append(Stage(s, (s.goal,)))
            i += 2
            continue
        out.append(Stage(s, (s.goal,)))
        i += 1
    return _with_slots(_with_closing(out))


def _with_closing(stage_list: list[Stage]) -> list[Stage]:
    """Mark the placements into a drawer that a later stage closes."""
    out = []
    for i, st in enumerate(stage_list):
        later = stage_list[i + 1 :]
        closed = any(x.step.skill == Skill.CLOSE_DRAWER and x.step.target == st.step.target for x in later)
        out.append(
            replace(st, closed_after=True) if st.step.skill == Skill.PLACE_IN_DRAWER and closed else st
        )
    return out


def _with_slots(stage_list: list[Stage]) -> tuple[Stage, ...]:
    """Number the pick-and-place stages that go to one target (k of n)."""
    targets = [st.step.target if st.step.skill == Skill.PICK_PLACE else None for st in stage_list]
    out = []
    for i, (st, target) in enumerate(zip(stage_list, targets, strict=True)):
        n = targets.count(target)
        out.append(replace(st, slot=(targets[:i].count(target), n)) if target is not None and n > 1 else st)
    return tuple(out)


def _place_target(stage: Stage, task: BddlTask) -> PlaceTarget:
    """A region goes by its site (the support under it: its fixture's geoms, if the fixture is in the scene);
    an object target by its top. The held object's origin goes over the target: LIBERO's ``On`` and ``In``
    test origins. In a region, it goes where it clears what already stands there (``free_spot``)."""
    target = stage.step.target
    region = task.regions.get(target)
    if region is None:
        return PlaceTarget("object", target, release_gap=0.015, origin=True)
    return PlaceTarget(
        "site",
        target,
        release_gap=0.015,
        support=region.target,
        origin=True,
        spread=True,
        slot=stage.slot,
        predicate="in" if isinstance(stage.step.goal, In) else "on",
    )


def _joint(step: Step) -> str:
    if step.joint is None:
        raise UnsupportedTaskError(f"{step.skill.value} {step.obj}: the plan names no joint")
    return step.joint


def _drawer_place(stage: Stage, task: BddlTask, seed: int) -> Expert:
    step = stage.step
    fixture = task.regions[step.target].target
    return DrawerPlaceExpert(fixture, _joint(step), step.obj, step.target, seed, inside=stage.closed_after)


#: The expert for each skill, from the stage, the task file and a seed; a skill not here has no expert yet.
BUILDERS: dict[Skill, Callable[[Stage, BddlTask, int], Expert]] = {
    Skill.PICK_PLACE: lambda st, t, seed: PickPlaceExpert(st.step.obj, _place_target(st, t), seed),
    Skill.PLACE_IN_DRAWER: _drawer_place,
    Skill.PLACE_FROM_SIDE: lambda st, t, seed: SidePlaceExpert(
        st.step.obj, st.step.target, t.regions[st.step.target].target, seed
    ),
    Skill.OPEN_DRAWER: lambda st, t, seed: DrawerOpenExpert(st.step.obj, _joint(st.step), seed),
    Skill.CLOSE_DRAWER: lambda st, t, seed: DrawerCloseExpert(st.step.obj, _joint(st.step), seed),
    Skill.OPEN_DOOR: lambda st, t, seed: DoorOpenExpert(st.step.obj, _joint(st.step), seed),
    Skill.CLOSE_DOOR: lambda st, t, seed: DoorCloseExpert(st.step.obj, _joint(st.step), seed),
    Skill.TURN_ON: lambda st, t, seed: KnobTurnExpert(st.step.obj, _joint(st.step), seed),
    Skill.TURN_OFF: lambda st, t, seed: KnobTurnExpert(st.step.obj, _joint(st.step), seed, turn_off=True),
}


def missing_skills(stage_list: tuple[Stage, ...]) -> tuple[Skill, ...]:
    """The stages' skills that ``BUILDERS`` has no expert for, in order of first use."""
    return tuple(dict.fromkeys(st.step.skill for st in stage_list if st.step.skill not in BUILDERS))


def predicate_holds(env: Any, p: Predicate) -> bool:
    """LIBERO's own check of one goal predicate in the env's current state."""
    return bool(env.robosuite_env._eval_predicate([_PREDICATE_NAMES[type(p)], *arguments(p)]))


def _approach_axis(quat: np.ndarray) -> np.ndarray:
    """World direction the gripper points in (its z axis) for an (x, y, z, w) quaternion."""
    x, y, z, w = quat
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def withdraw_plan(env: Any) -> list[Waypoint]:
    """Open the gripper where it is, then back off ``WITHDRAW`` along the way it points (up from a grasp from
    above, out of a handle grasped from the front)."""
    pos, quat = eef_pose(env)
    back = pos - WITHDRAW * _approach_axis(quat)
    return [
        Waypoint("let_go", pos, quat, motion.GRIP_OPEN, 0.5, tol=0.02, hold=6, timeout=10),
        Waypoint("withdraw", back, quat, motion.GRIP_OPEN, 1.0, tol=0.02, timeout=30),
    ]


class GoalExpert(Expert):
    """Runs ``stage_list``'s experts in turn (``stages`` of a ``plan``). A stage ends once LIBERO's predicates
    for it hold; its hand then lets go and withdraws (``withdraw_plan``) before the next stage's expert is reset.
    A stage whose predicates already hold when its turn comes is skipped. ``failed`` follows the running
    stage's expert."""

    def __init__(self, task: BddlTask, stage_list: tuple[Stage, ...], seed: int) -> None:
        super().__init__(seed)
        missing = missing_skills(stage_list)
        if missing:
            raise UnsupportedTaskError(
                f"{task.path.name}: no scripted expert for skill(s) {', '.join(missing)} yet"
            )
        self.task = task
        self.stages = stage_list
        seeds = [int(v) for v in self.rng.integers(2**31, size=len(stage_list))]
        self.experts = [
            BUILDERS[st.step.skill](st, task, sd) for st, sd in zip(stage_list, seeds, strict=True)
        ]

    @classmethod
    def from_bddl(cls, path: str | Path, seed: int) -> GoalExpert:
        """The expert of the task in BDDL file ``path``, its stages from the file's goal."""
        task = parse_bddl(path)
        return cls(task, stages(plan(task.goal, scene_info(task))), seed)

    @property
    def params(self) -> dict[str, Any]:
        return {
            "expert": "goal",
            "stages": [
                {"skill": st.step.skill.value, **e.params}
                for st, e in zip(self.stages, self.experts, strict=True)
            ],
        }

    def reset(self, env: Any) -> None:
        self.failed = False
        self.index = 0
        self.withdrawing: WaypointFollower | None = None
        self.experts[0].reset(env)

    def _stage_done(self, env: Any) -> bool:
        return all(predicate_holds(env, p) for p in self.stages[self.index].until)

    def act(self, env: Any) -> np.ndarray:
        last = len(self.stages) - 1
        if self.withdrawing is None and self.index < last and self._stage_done(env):
            self.withdrawing = WaypointFollower(withdraw_plan(env))
        if self.withdrawing is not None and self.withdrawing.done:
            self.withdrawing = None
            self.index += 1
            while self.index < last and self._stage_done(env):
                self.index += 1
            self.experts[self.index].reset(env)
        if self.withdrawing is not None:
            return self.withdrawing.step(env)
        expert = self.experts[self.index]
        action = expert.act(env)
        self.failed = expert.failed
        return action
