"""LIBERO task goals read from their BDDL files, and plans of skill steps that reach them, without simulation.

``parse_bddl(path)`` reads a task file into a :class:`BddlTask`: its instruction, fixtures and objects
(name -> category), regions (target and ranges), initial state and goal, a conjunction of typed predicates.
``scene_info(task)`` adds what the fixtures' MJCF files say about their joints (which drawer a region site moves
with, a door's or a knob's hinge), and ``plan(goal, scene)`` turns the goal into :class:`Step` s, each naming
a skill, the BDDL names it acts on and the existing scripted expert that performs that skill, if any.

The goals of LIBERO-90 and LIBERO-10 use six predicates: ``On``, ``In``, ``Open``, ``Close``, ``Turnon`` and
``Turnoff`` (LIBERO matches predicate names case-insensitively; its ``Up`` is used by no goal and not read here).
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from featurestore.errors import InputError
from sim.experts.articulated import (
    DoorCloseExpert,
    DoorOpenExpert,
    DrawerCloseExpert,
    DrawerOpenExpert,
    KnobTurnExpert,
)
from sim.experts.base import Expert
from sim.experts.drawer_place import DrawerPlaceExpert
from sim.experts.pick_place import PickPlaceExpert
from sim.experts.push import PlatePushExpert
from sim.experts.side_place import SidePlaceExpert

Sexp = str | list["Sexp"]


class BddlError(InputError):
    """A BDDL file that cannot be read into a goal, or a goal that cannot be planned; names the file."""


# -- predicates ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class On:
    """``obj`` rests on ``target`` (an object, or a region site)."""

    obj: str
    target: str


@dataclass(frozen=True)
class In:
    """``obj`` is inside ``target`` (a region site: a basket's, a drawer's, the microwave's)."""

    obj: str
    target: str


@dataclass(frozen=True)
class Open:
    """``obj`` (a drawer's region, or a fixture with a door) is open."""

    obj: str


@dataclass(frozen=True)
class Close:
    """``obj`` (a drawer's region, or a fixture with a door) is closed."""

    obj: str


@dataclass(frozen=True)
class TurnOn:
    """``obj`` (a fixture with a knob: the stove) is turned on."""

    obj: str


@dataclass(frozen=True)
class TurnOff:
    """``obj`` (a fixture with a knob) is turned off."""

    obj: str


Placement = On | In
Articulation = Open | Close | TurnOn | TurnOff
Predicate = Placement | Articulation
Goal = tuple[Predicate, ...]  # a conjunction

PREDICATES: dict[str, type[Predicate]] = {
    "on": On,
    "in": In,
    "open": Open,
    "close": Close,
    "turnon": TurnOn,
    "turnoff": TurnOff,
}


# -- the BDDL file -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Region:
    """A named region: ``target`` is the fixture or object it belongs to; ``ranges`` (x0, y0, x1, y1 boxes)
    are given for zones LIBERO lays out on a table, and absent for sites defined in the target's MJCF."""

    name: str  # as goals name it: "<target>_<site>"
    target: str
    site: str  # the region's own name in the file, the site's name in the target's MJCF
    ranges: tuple[tuple[float, float, float, float], ...] = ()


@dataclass(frozen=True)
class BddlTask:
    """One LIBERO task file."""

    path: Path
    language: str
    fixtures: Mapping[str, str]  # name -> category
    objects: Mapping[str, str]  # name -> category
    regions: Mapping[str, Region]  # full name -> region
    init: tuple[Predicate, ...]
    goal: Goal

    def category(self, name: str) -> str | None:
        """The category of a fixture or object, None for a region or an unknown name."""
        return self.fixtures.get(name, self.objects.get(name))


_TOKEN = re.compile(r"[()]|[^\s()]+")


def read_sexp(text: str, source: str) -> Sexp:
    """The one s-expression in ``text`` (``;`` comments dropped); unbalanced parentheses are a BddlError
    naming ``source``."""
    stack: list[list[Sexp]] = [[]]
    for token in _TOKEN.findall(re.sub(r";.*", "", text)):
        if token == "(":
            stack.append([])
        elif token == ")":
            if len(stack) == 1:
                raise BddlError(f"{source}: unbalanced ')'")
            done = stack.pop()
            stack[-1].append(done)
        else:
            stack[-1].append(token)
    if len(stack) != 1:
        raise BddlError(f"{source}: {len(stack) - 1} unclosed '('")
    if len(stack[0]) != 1:
        raise BddlError(f"{source}: expected one (define ...) expression, found {len(stack[0])}")
    return stack[0][0]


def parse_bddl(path: str | Path) -> BddlTask:
    """Read a LIBERO ``.bddl`` file. A missing section, an unknown predicate or a predicate naming something
    that is neither a fixture, an object nor a region is a BddlError naming the file."""
    path = Path(path)
    tree = read_sexp(path.read_text(), str(path))
    if not isinstance(tree, list) or not tree or tree[0] != "define":
        raise BddlError(f"{path}: not a (define ...) problem")
    sections = {s[0]: s[1:] for s in tree[1:] if isinstance(s, list) and s and isinstance(s[0], str)}
    missing = [
        k for k in (":language", ":fixtures", ":objects", ":regions", ":init", ":goal") if k not in sections
    ]
    if missing:
        raise BddlError(f"{path}: missing section(s) {', '.join(missing)}")
    regions = [_region(r, path) for r in sections[":regions"]]
    task = BddlTask(
        path=path,
        language=" ".join(_atoms(sections[":language"], path)),
        fixtures=_typed_names(sections[":fixtures"], path),
        objects=_typed_names(sections[":objects"], path),
        regions={r.name: r for r in regions},
        init=tuple(_predicate(p, path) for p in sections[":init"]),
        goal=_conjunction(sections[":goal"], path),
    )
    _check_names(task)
    return task


def _atoms(items: list[Sexp], path: Path) -> list[str]:
    if not all(isinstance(x, str) for x in items):
        raise BddlError(f"{path}: expected plain words, got {items}")
    return items


def _typed_names(items: list[Sexp], path: Path) -> dict[str, str]:
    """``a b - cat c - cat2`` -> {a: cat, b: cat, c: cat2}."""
    words, names, typed = _atoms(items, path), [], {}
    for i, word in enumerate(words):
        if word == "-":
            continue
        if i > 0 and words[i - 1] == "-":
            typed.update(dict.fromkeys(names, word))
            names = []
        else:
            names.append(word)
    if names:
        raise BddlError(f"{path}: names without a category: {names}")
    return typed


def _region(expr: Sexp, path: Path) -> Region:
    if not isinstance(expr, list) or not expr or not isinstance(expr[0], str):
        raise BddlError(f"{path}: malformed region {expr}")
    attrs = {a[0]: a[1:] for a in expr[1:] if isinstance(a, list) and a and isinstance(a[0], str)}
    target = attrs.get(":target")
    if not target or not isinstance(target[0], str):
        raise BddlError(f"{path}: region {expr[0]} has no :target")
    boxes = attrs.get(":ranges", [[]])[0]
    ranges = tuple(tuple(float(v) for v in _atoms(box, path)) for box in boxes)
    if any(len(box) != 4 for box in ranges):
        raise BddlError(f"{path}: region {expr[0]}: each range needs 4 numbers, got {ranges}")
    return Region(name=f"{target[0]}_{expr[0]}", target=target[0], site=expr[0], ranges=ranges)


def _conjunction(items: list[Sexp], path: Path) -> Goal:
    """``(:goal (And p ...))`` or ``(:goal p)`` -> (p, ...)."""
    if len(items) != 1 or not isinstance(items[0], list) or not items[0]:
        raise BddlError(f"{path}: (:goal ...) must hold one expression, got {items}")
    expr = items[0]
    conjuncts = expr[1:] if isinstance(expr[0], str) and expr[0].lower() == "and" else [expr]
    goal = tuple(_predicate(p, path) for p in conjuncts)
    if not goal:
        raise BddlError(f"{path}: empty goal")
    return goal


def _predicate(expr: Sexp, path: Path) -> Predicate:
    if not isinstance(expr, list) or not expr or not all(isinstance(x, str) for x in expr):
        raise BddlError(f"{path}: expected a predicate (Name arg ...), got {expr}")
    name, *args = expr
    cls = PREDICATES.get(name.lower())
    if cls is None:
        raise BddlError(f"{path}: unknown predicate {name!r} in {expr}; known: {', '.join(PREDICATES)}")
    arity = len(cls.__dataclass_fields__)
    if len(args) != arity:
        raise BddlError(f"{path}: {name} takes {arity} argument(s), got {args}")
    return cls(*args)


def arguments(p: Predicate) -> tuple[str, ...]:
    """The names a predicate refers to, in order."""
    return (p.obj, p.target) if isinstance(p, Placement) else (p.obj,)


def _check_names(task: BddlTask) -> None:
    """Every name a predicate uses is a fixture, an object or a region of one. (A region no predicate uses
    may target an absent object, as LIBERO-GOAL's ``bowl_drainer_1_right_region`` does: LIBERO ignores it.)"""
    known = set(task.fixtures) | set(task.objects)
    for p in task.init + task.goal:
        unknown = [
            a
            for a in arguments(p)
            if a not in known and (a not in task.regions or task.regions[a].target not in known)
        ]
        if unknown:
            raise BddlError(f"{task.path}: {p} names {unknown}: no such fixture, object or region of one")


# -- joints of articulated fixtures (from their MJCF) --------------------------------------------------------


@dataclass(frozen=True)
class Joint:
    """A joint of a fixture, its name as MuJoCo knows it ("<instance>_<joint>"), and the sites its body
    carries (a drawer's region moves with the drawer's slide joint)."""

    name: str
    kind: str  # MJCF joint type: "slide", "hinge"
    sites: tuple[str, ...]


@dataclass(frozen=True)
class Scene:
    """A task with the joints of its articulated fixtures (instance name -> joints)."""

    task: BddlTask
    joints: Mapping[str, tuple[Joint, ...]]


# Fixtures whose hinge is a door (LIBERO's ``default_open_ranges`` on a hinge, in its
# ``envs/objects/articulated_objects.py``): something goes in behind it. A stove's hinge is its knob
# (``default_turnon_ranges``).
DOOR_FIXTURES = frozenset({"microwave", "short_fridge"})

# Region sites under a board or a roof of their fixture, so reached from the front rather than from above
# (category -> sites; from the MJCF: the shelf's boards at z 0.07 and 0.21 over its regions at 0.01 and 0.14,
# the microwave's roof at 0.18 over its heating region at 0.10).
FROM_SIDE_SITES: dict[str, frozenset[str]] = {
    "microwave": frozenset({"heating_region"}),
    "wooden_two_layer_shelf": frozenset({"top_region", "bottom_region"}),
}


def articulated_assets() -> Path:
    """The directory of LIBERO's articulated-fixture MJCF files, ``<category>.xml``."""
    from libero.libero import get_libero_path

    return Path(get_libero_path("assets")) / "articulated_objects"


def fixture_joints(mjcf: Path, instance: str) -> tuple[Joint, ...]:
    """The joints of an articulated fixture's MJCF, named as in the scene (robosuite prefixes ``instance_``),
    each with the sites of its own body (direct children, as LIBERO's region sites are)."""
    joints = []
    for body in ET.parse(mjcf).getroot().iter("body"):
        sites = tuple(f"{instance}_{s.get('name')}" for s in body.findall("site"))
        for j in body.findall("joint"):
            joints.append(Joint(f"{instance}_{j.get('name')}", j.get("type", "hinge"), sites))
    return tuple(joints)


def scene_info(task: BddlTask, assets: Path | None = None) -> Scene:
    """``task`` with the joints of every fixture or object whose category has an articulated MJCF."""
    assets = articulated_assets() if assets is None else assets
    joints = {}
    for name, category in {**task.fixtures, **task.objects}.items():
        mjcf = assets / f"{category}.xml"
        if mjcf.is_file():
            joints[name] = fixture_joints(mjcf, name)
    return Scene(task, joints)


# -- skills and plans ----------------------------------------------------------------------------------------


class Skill(StrEnum):
    """What one step does; ``SKILL_EXPERTS`` names the expert for each."""

    PICK_PLACE = "pick_place"
    PUSH = "push"
    PLACE_IN_DRAWER = "place_in_drawer"
    PLACE_FROM_SIDE = "place_from_side"
    OPEN_DRAWER = "open_drawer"
    CLOSE_DRAWER = "close_drawer"
    OPEN_DOOR = "open_door"
    CLOSE_DOOR = "close_door"
    TURN_ON = "turn_on"
    TURN_OFF = "turn_off"


# The scripted expert that performs each skill, None where there is none yet (``sim.experts.composite.BUILDERS``
# builds them from a step). ``DrawerPlaceExpert`` opens the drawer part way and then places (an open_drawer +
# place_in_drawer pair); a drawer already open past its depth sends it straight to placing. Measured rates in
# LIBERO-90/LIBERO-10 scenes: docs/demos.md.
SKILL_EXPERTS: dict[Skill, type[Expert] | None] = {
    Skill.PICK_PLACE: PickPlaceExpert,
    Skill.PUSH: PlatePushExpert,
    Skill.PLACE_IN_DRAWER: DrawerPlaceExpert,
    Skill.PLACE_FROM_SIDE: SidePlaceExpert,
    Skill.OPEN_DRAWER: DrawerOpenExpert,
    Skill.CLOSE_DRAWER: DrawerCloseExpert,
    Skill.OPEN_DOOR: DoorOpenExpert,
    Skill.CLOSE_DOOR: DoorCloseExpert,
    Skill.TURN_ON: KnobTurnExpert,
    Skill.TURN_OFF: KnobTurnExpert,  # turn_off=True
}

# Objects the existing experts push rather than grasp (``PlatePushExpert``: the plate's rim cannot be pinched).
PUSHED_CATEGORIES = frozenset({"plate"})


@dataclass(frozen=True)
class Step:
    """One skill: ``obj`` is the object moved or the fixture worked, ``target`` where the object goes or the
    drawer region / fixture an articulation predicate names, ``joint`` the MuJoCo joint an articulated skill
    drives (for a placement into a drawer, the drawer's slide), ``goal`` the goal predicate the step achieves or (an opening before a placement) enables."""

    skill: Skill
    obj: str
    target: str
    goal: Predicate
    joint: str | None = None

    @property
    def expert(self) -> str | None:
        """The class name of the existing expert for this skill, None if there is none."""
        cls = SKILL_EXPERTS[self.skill]
        return None if cls is None else cls.__name__


@dataclass(frozen=True)
class Plan:
    """The steps for a goal, and the goal predicates already true in the task's initial state (no step)."""

    steps: tuple[Step, ...]
    holds_at_init: tuple[Predicate, ...]

    @property
    def unsupported(self) -> tuple[Skill, ...]:
        """Skills of the plan that no existing expert performs, in order of first use."""
        return tuple(dict.fromkeys(s.skill for s in self.steps if s.expert is None))

    @property
    def covered(self) -> bool:
        return not self.unsupported


@dataclass(frozen=True)
class _Container:
    """What must be open for a placement to go in: a drawer (its region) or a door (its fixture)."""

    name: str  # the argument Open/Close name it by
    fixture: str
    joint: str
    drawer: bool


def plan(goal: Goal, scene: Scene) -> Plan:
    """Skill steps that reach ``goal`` in ``scene``.

    Ordering rule:

    1. Goal predicates true in the initial state get no step.
    2. Articulations no placement depends on (closing a drawer nothing goes into, opening another, turning the
       stove on) come first, in goal order: the arm reaches the fixture before anything is put in front of or
       on it, as LIBERO's instructions order them ("turn on the stove and put the moka pot on it", "close the
       top drawer and put the bowl on top of it").
    3. Then the placements in goal order, except that a placement onto an object another placement moves comes
       after it (the support is in its final place first). Before the first placement into a closed drawer or
       behind a closed door, that drawer or door is opened (the goal's own ``Open`` of it, if it has one, is
       this step); after the last placement into it, it is closed if the goal asks ``Close``.
    """
    task = scene.task
    init = set(task.init)
    todo = [p for p in goal if p not in init]
    placements = _support_first([p for p in todo if isinstance(p, Placement)], task.path)
    containers = {p: _container(p, scene) for p in placements}
    used = {c.name for c in containers.values() if c is not None}
    steps = [
        _articulation_step(p, scene)
        for p in todo
        if isinstance(p, Articulation) and not (isinstance(p, Open | Close) and p.obj in used)
    ]
    for i, p in enumerate(placements):
        box = containers[p]
        if (
            box is not None
            and not any(containers[q] == box for q in placements[:i])
            and Open(box.name) not in init
        ):
            opened = Open(box.name) if Open(box.name) in goal else p
            steps.append(_container_step(box, opened, opening=True))
        steps.append(_placement_step(p, box, scene))
        if (
            box is not None
            and Close(box.name) in todo
            and not any(containers[q] == box for q in placements[i + 1 :])
        ):
            steps.append(_container_step(box, Close(box.name), opening=False))
    return Plan(tuple(steps), tuple(p for p in goal if p in init))


def _support_first(placements: list[Placement], path: Path) -> list[Placement]:
    """Goal order, each placement after any placement that moves the object it goes onto."""
    ordered, pending = [], list(placements)
    while pending:
        ready = next((p for p in pending if not any(q.obj == p.target for q in pending if q != p)), None)
        if ready is None:
            raise BddlError(f"{path}: placements stack in a cycle: {pending}")
        ordered.append(ready)
        pending.remove(ready)
    return ordered


def _drawer_joint(scene: Scene, region: str) -> Joint | None:
    """The slide joint whose body carries ``region``'s site, if the region lies in a drawer."""
    target = scene.task.regions[region].target
    return next((j for j in scene.joints.get(target, ()) if j.kind == "slide" and region in j.sites), None)


def _hinge(scene: Scene, fixture: str) -> Joint:
    hinges = [j for j in scene.joints.get(fixture, ()) if j.kind == "hinge"]
    if len(hinges) != 1:
        raise BddlError(
            f"{scene.task.path}: {fixture} has {len(hinges)} hinge joints in its MJCF, expected 1"
        )
    return hinges[0]


def _from_side(region: Region, task: BddlTask) -> bool:
    return region.site in FROM_SIDE_SITES.get(task.category(region.target) or "", frozenset())


def _container(p: Placement, scene: Scene) -> _Container | None:
    """What must be open for ``p``: the drawer its target region moves with, or the door of the fixture whose
    region it goes in through the front; None for an open placement (a table zone, a basket, a plate)."""
    region = scene.task.regions.get(p.target)
    if region is None:
        return None
    drawer = _drawer_joint(scene, p.target)
    if drawer is not None:
        return _Container(p.target, region.target, drawer.name, drawer=True)
    if _from_side(region, scene.task) and scene.task.category(region.target) in DOOR_FIXTURES:
        return _Container(region.target, region.target, _hinge(scene, region.target).name, drawer=False)
    return None


def _placement_step(p: Placement, box: _Container | None, scene: Scene) -> Step:
    task = scene.task
    region = task.regions.get(p.target)
    if box is not None and box.drawer:
        skill = Skill.PLACE_IN_DRAWER
    elif region is not None and _from_side(region, task):
        skill = Skill.PLACE_FROM_SIDE
    elif region is not None and region.ranges and task.category(p.obj) in PUSHED_CATEGORIES:
        skill = Skill.PUSH
    else:
        skill = Skill.PICK_PLACE
    return Step(skill, p.obj, p.target, p, box.joint if box is not None and box.drawer else None)


def _container_step(box: _Container, goal: Predicate, opening: bool) -> Step:
    if box.drawer:
        skill = Skill.OPEN_DRAWER if opening else Skill.CLOSE_DRAWER
    else:
        skill = Skill.OPEN_DOOR if opening else Skill.CLOSE_DOOR
    return Step(skill, box.fixture, box.name, goal, box.joint)


def _articulation_step(p: Articulation, scene: Scene) -> Step:
    """The step for an Open/Close/TurnOn/TurnOff predicate: a drawer region's slide, a door's or knob's hinge."""
    task = scene.task
    if isinstance(p, TurnOn | TurnOff):
        skill = Skill.TURN_ON if isinstance(p, TurnOn) else Skill.TURN_OFF
        return Step(skill, p.obj, p.obj, p, _hinge(scene, p.obj).name)
    opening = isinstance(p, Open)
    if p.obj in task.regions and (drawer := _drawer_joint(scene, p.obj)) is not None:
        box = _Container(p.obj, task.regions[p.obj].target, drawer.name, drawer=True)
    elif task.category(p.obj) in DOOR_FIXTURES:
        box = _Container(p.obj, p.obj, _hinge(scene, p.obj).name, drawer=False)
    else:
        raise BddlError(f"{task.path}: {p}: {p.obj} is neither a drawer's region nor a fixture with a door")
    return _container_step(box, p, opening)


# -- task files of the installed LIBERO ----------------------------------------------------------------------


def task_bddl_path(suite: str, index: int) -> Path:
    """The BDDL file of task ``index`` of a LIBERO suite in its default order (imports LIBERO's benchmark
    lazily; no simulator)."""
    from train.protocols import libero_benchmark

    return Path(libero_benchmark(suite).get_task_bddl_file_path(index))
