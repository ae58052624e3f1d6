"""Pick an object and place it in/on a target (a region site or another object), from privileged state."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sim.experts import motion
from sim.experts.base import Expert, Waypoint, WaypointFollower
from sim.experts.scene import (
    Footprint,
    body_pos,
    eef_pose,
    footprint_of_points,
    object_footprint,
    part_boxes,
    scene_objects,
    site_box,
    support_top,
)

FINGER_REACH = 0.055  # half distance between the open fingers' outer faces, metres
MAX_GRASP_WIDTH = 0.075  # widest object section the open Panda gripper fits around
EITHER_SIDE_WIDTH = 0.06  # a footprint no longer than this fits the open gripper across either side
FINGER_TIP_DEPTH = 0.03  # how far below the grip site the finger tips reach, with a margin
RIM_INSET = 0.012  # rim grasps: how far inside the outer edge the fingers close, metres
RIM_DEPTH = 0.02  # rim grasps: how far below the rim top
TOP_PART = 0.01  # a wide object's parts reaching this close to its top may be a handle or a knob to grasp
HANDLE_INSET = 0.015  # a long handle is grasped this far from its end nearest the object's origin, metres
PART_WIDTH_PLAY = 0.005  # a geom under a handle no wider than it by this much is the handle's own root
SPREAD_GAP = 0.01  # a spread drop clears the objects already in the region by this much, metres
WRIST_REACH = 2.5  # rad of gripper yaw either way from LIBERO's reset the wrist turns to, with a margin
OFF_ORIGIN = 0.03  # a handle grasped further than this from the object's origin: the object hangs off it, m
HANG = 0.5  # an object held by a handle off its origin sags: carried this much higher per metre of offset
FINGER_BELOW = 0.012  # the open fingers' tips below the grip site, with a margin, metres
SPOT_STEP = 0.002  # grid of the drop points searched for one where LIBERO's region test holds, metres
SPOT_MARGIN = 0.004  # ... and holds this far round it, each way
SPOT_RADIUS = 0.03  # ... within this distance of the drop point wanted
REST_GAP = 0.003  # an origin resting on a support is tested this far above the support's surface, metres


@dataclass(frozen=True)
class PlaceTarget:
    """Where the held object goes: a MuJoCo site (``site``) or the top of an object/fixture (``object``).

    ``top_object`` names the object whose highest point the held object must clear on the way down
    (e.g. the basket for ``basket_1_contain_region``); ``support`` names the fixture a site belongs to, whose
    surface under the drop point gives the top (``scene.support_top``: a stove's burner); ``release_gap`` is how far
    above that top the object's bottom is when the gripper opens; ``xy_offset`` shifts the drop point in xy.
    """

    kind: str
    name: str
    top_object: str | None = None
    release_gap: float = 0.02
    xy_offset: tuple[float, float] = (0.0, 0.0)
    top_z: float | None = None
    support: str | None = None
    origin: bool = False  # put the held object's body origin (what LIBERO's On and In test) over the target
    spread: bool = False  # a site target: drop where the held object clears the objects already in the region
    slot: tuple[int, int] = (0, 1)  # a site target: this is object k of n going into it (``slot_offset``)
    predicate: str = ""  # a site target: the goal's "on" or "in", whose LIBERO test the drop point must pass


@dataclass(frozen=True)
class PickPlaceParams:
    """Seeded perturbations of one episode (recorded with the demo)."""

    speed: float
    grasp_offset: tuple[float, float]
    grasp_depth: float
    hover: float
    carry_margin: float
    place_offset: tuple[float, float]
    yaw_jitter: float

    @staticmethod
    def sample(rng: np.random.Generator) -> PickPlaceParams:
        return PickPlaceParams(
            speed=float(rng.uniform(0.6, 1.0)),
            grasp_offset=tuple(float(v) for v in rng.uniform(-0.004, 0.004, size=2)),
            grasp_depth=float(rng.uniform(0.028, 0.04)),
            hover=float(rng.uniform(0.07, 0.11)),
            carry_margin=float(rng.uniform(0.04, 0.08)),
            place_offset=tuple(float(v) for v in rng.uniform(-0.012, 0.012, size=2)),
            yaw_jitter=float(rng.uniform(-0.15, 0.15)),
        )


def choose_yaw(target: Footprint, neighbours: list[Footprint], jitter: float = 0.0) -> float:
    """Gripper yaw whose open fingers stay clearest of neighbouring objects.

    A long object is grasped across its short axis, a small one (both sides within ``EITHER_SIDE_WIDTH``,
    the bottles) across either; a round one at whichever angle leaves most room. ``neighbours`` are the
    objects the fingers could touch (``reachable_neighbours``). Ties go to the smallest wrist turn, so that
    a grasp turns the wrist only for a reason a policy can see. The yaw is chosen on a fixed grid wrapped
    into [-pi/2, pi/2) and only then perturbed by ``jitter``: the gripper is symmetric, so +85 and -95
    degrees are the same grasp, and scoring jittered candidates turned the wrist either way round at random
    across the demonstrations of one scene (about +-90 degrees on bbq sauce and ketchup), an action mode no
    policy can infer from what it sees.
    """
    if target.is_round:
        candidates = np.deg2rad(np.arange(-90, 90, 10))
    else:
        sides = [0.0] if 2 * target.half_extents[0] > EITHER_SIDE_WIDTH else [0.0, math.pi / 2]
        candidates = (
            motion.yaw_for_axis(target.axes[1]) + np.add.outer(sides, np.deg2rad([-10, 0, 10]))
        ).ravel()
    best, best_score = 0.0, -math.inf
    for yaw in (candidates + math.pi / 2) % math.pi - math.pi / 2:
        axis = motion.closing_axis(float(yaw))
        fingers = [target.center + s * FINGER_REACH * axis for s in (-1.0, 1.0)]
        clearance = min(
            (
                np.linalg.norm(f - n.center) - n.radius
                for f in fingers
                for n in neighbours
                if np.linalg.norm(n.center - target.center) < 0.3
            ),
            default=1.0,
        )
        score = min(clearance, 0.05) - 0.01 * abs(yaw)
        if score > best_score:
            best, best_score = float(yaw), score
    return best + jitter


def reachable_neighbours(neighbours: list[Footprint], grasp_z: float) -> list[Footprint]:
    """The neighbours tall enough to meet the open fingers: a low box beside a tall bottle is not in the way
    of a grasp at the bottle's neck."""
    return [n for n in neighbours if n.z_max > grasp_z - FINGER_TIP_DEPTH]


class PickPlaceExpert(Expert):
    """Approach from above, grasp, lift clear of every object, carry, lower, release, retreat.

    A failed grasp (object not lifted) is retried from the approach up to ``max_retries`` times.
    """

    rim_out = 0.0  # rim grasps: come down this far outside the grasp point, then reach in (metres)

    def __init__(self, obj: str, target: PlaceTarget, seed: int, max_retries: int = 2) -> None:
        super().__init__(seed)
        self.obj = obj
        self.target = target
        self.p = PickPlaceParams.sample(self.rng)
        self.max_retries = max_retries

    @property
    def params(self) -> dict[str, Any]:
        return {"expert": "pick_place", "object": self.obj, "target": asdict(self.target), **asdict(self.p)}

    def reset(self, env: Any) -> None:
        self.failed = False
        self.retries = 0
        self.stage = "grasp"
        self.follower = WaypointFollower(self._grasp_plan(env))

    # -- planning ---------------------------------------------------------------------------------------
    def _others(self, env: Any) -> list[Footprint]:
        return [object_footprint(env, n) for n in scene_objects(env) if n != self.obj]

    def _grasp_plan(self, env: Any) -> list[Waypoint]:
        fp = object_footprint(env, self.obj)
        others = self._others(env)
        handle = top_handle(env, self.obj, fp) if 2 * fp.half_extents[1] > MAX_GRASP_WIDTH else None
        self._hang = 0.0
        if handle is not None:
            # Too wide to straddle, with a narrow top part (a moka pot's knob, a pan's handle): grasp that.
            xy, yaw, floor = handle
            off = float(np.linalg.norm(xy - body_pos(env, self.obj)[:2]))
            self._hang = HANG * off if off > OFF_ORIGIN else 0.0
            xy = xy + np.asarray(self.p.grasp_offset)
            yaw += 0.3 * self.p.yaw_jitter
            z = max(fp.z_max - self.p.grasp_depth, floor + FINGER_BELOW)
            out = None
        elif 2 * fp.half_extents[1] > MAX_GRASP_WIDTH:
            # Too wide to straddle (a bowl): pinch the rim on the side facing the robot, fingers radial.
            direction = rim_direction(env, fp)
            xy = fp.center + direction * (fp.half_extents[1] - RIM_INSET) + np.asarray(self.p.grasp_offset)
            yaw = motion.yaw_for_axis(direction) + 0.3 * self.p.yaw_jitter
            z = fp.z_max - RIM_DEPTH
            out = xy + direction * self.rim_out if self.rim_out > 0 else None
        else:
            xy = fp.center + np.asarray(self.p.grasp_offset)
            z = max(fp.z_max - min(self.p.grasp_depth, 0.5 * fp.height), fp.z_min + 0.01)
            yaw = choose_yaw(fp, reachable_neighbours(others, z), self.p.yaw_jitter)
            out = None
        quat = motion.down_quat(yaw)
        hover = np.array([*(xy if out is None else out), fp.z_max + self.p.hover])
        pos, _ = eef_pose(env)
        s = self.p.speed
        self._obj_z0 = float(body_pos(env, self.obj)[2])
        plan = []
        if pos[2] < hover[2] - 0.02:
            plan.append(Waypoint("rise", np.array([*pos[:2], hover[2]]), quat, motion.GRIP_OPEN, s, tol=0.03))
        plan.append(Waypoint("approach", hover, quat, motion.GRIP_OPEN, s, tol=0.01, timeout=100))
        if out is not None:
            plan.append(
                Waypoint("descend_out", np.array([*out, z]), quat, motion.GRIP_OPEN, 0.5 * s, tol=0.008)
            )
        plan += [
            Waypoint("descend", np.array([*xy, z]), quat, motion.GRIP_OPEN, 0.5 * s, tol=0.006, timeout=60),
            Waypoint(
                "close", np.array([*xy, z]), quat, motion.GRIP_CLOSE, 0.5, tol=0.02, hold=12, timeout=20
            ),
        ]
        return plan

    def _target_xy_top(self, env: Any) -> tuple[np.ndarray, float]:
        t = self.target
        if t.kind == "site":
            centre, half = site_box(env, t.name)
            xy = centre[:2] + slot_offset(half, *t.slot)
            top = centre[2] + half[2]
        else:
            fp = object_footprint(env, t.name)
            xy, top = fp.center, fp.z_max
        if t.top_object is not None:
            top = object_footprint(env, t.top_object).z_max
        if t.support is not None:
            surface = support_top(env, t.support, xy)
            top = top if surface is None else surface
        if t.top_z is not None:
            top = t.top_z
        jitter = np.asarray(self.p.place_offset)
        if t.kind == "site" and t.origin:  # the origin must land in the region: a wine rack's slot is 2.4 cm
            jitter = np.clip(jitter, -0.4 * half[:2], 0.4 * half[:2])
        xy = xy + np.asarray(t.xy_offset) + jitter
        if t.kind == "site" and t.origin and t.predicate:
            xy = region_spot(env, t, xy)
            if t.support is not None:
                surface = support_top(env, t.support, xy)
                top = top if surface is None else surface
        return xy, float(top)

    def _place_plan(self, env: Any) -> list[Waypoint]:
        pos, quat = eef_pose(env)
        held = object_footprint(env, self.obj)
        below = pos[2] - held.z_min  # eef height above the held object's bottom
        xy, top = self._target_xy_top(env)
        # put the held object's centre (or origin), not the gripper, over the target
        centre = body_pos(env, self.obj)[:2] if self.target.origin else held.center
        if self.target.spread and self.target.kind == "site":
            others = [object_footprint(env, n) for n in env.robosuite_env.objects_dict if n != self.obj]
            xy = free_spot(*site_box(env, self.target.name), held, held.center - centre, others, xy)
        yaw = _yaw_of(quat)
        offset = centre - pos[:2]  # from the hand to the held object's centre (or origin)
        if self._hang > 0:
            turn = _far_side_turn(env, offset, xy, yaw)
            c, s = math.cos(turn), math.sin(turn)
            offset = np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]])
            yaw += turn
        xy = xy - offset
        path = [f.z_max for f in self._others(env) if _near_segment(f, pos[:2], xy)]
        obstacle_top = max([top, *path])
        carry_z = max(obstacle_top + self.p.carry_margin + below + self._hang, pos[2])
        release_z = top + self.target.release_gap + below
        quat_carry = motion.down_quat(yaw)
        s = self.p.speed
        return [
            Waypoint("lift", np.array([*pos[:2], carry_z]), quat_carry, motion.GRIP_CLOSE, s, tol=0.02),
            Waypoint(
                "carry", np.array([*xy, carry_z]), quat_carry, motion.GRIP_CLOSE, s, tol=0.015, timeout=120
            ),
            Waypoint("lower", np.array([*xy, release_z]), quat_carry, motion.GRIP_CLOSE, 0.5 * s, tol=0.01),
            Waypoint(
                "release", np.array([*xy, release_z]), quat_carry, motion.GRIP_OPEN, 0.5, tol=0.02, hold=10
            ),
            Waypoint(
                "retreat", np.array([*xy, carry_z]), quat_carry, motion.GRIP_OPEN, s, tol=0.02, timeout=200
            ),
        ]

    # -- acting -----------------------------------------------------------------------------------------
    def act(self, env: Any) -> np.ndarray:
        if self.follower.done and self.stage == "grasp":
            self.stage = "place"
            self.follower = WaypointFollower(self._place_plan(env))
        wp = self.follower.current
        if self.stage == "place" and wp is not None and wp.name == "carry" and not self._holding(env):
            self._retry(env)
        return self.follower.step(env)

    def _holding(self, env: Any) -> bool:
        lifted = float(body_pos(env, self.obj)[2]) - self._obj_z0 > 0.02
        gripper = np.abs(np.asarray(env.raw_obs["robot0_gripper_qpos"])).sum()
        return lifted and gripper > 0.002

    def _retry(self, env: Any) -> None:
        self.retries += 1
        if self.retries > self.max_retries:
            self.failed = True
            return
        self.stage = "grasp"
        self.follower = WaypointFollower(self._grasp_plan(env))


def top_handle(env: Any, obj: str, fp: Footprint) -> tuple[np.ndarray, float, float] | None:
    """Where to grasp a wide object by a narrow part at its top: the geoms reaching within ``TOP_PART`` of its
    top, if their footprint fits the open gripper across (a moka pot's lid knob, a frying pan's handle; a
    bowl's top is its whole rim, so None). Returns the grasp's xy (a long part: ``HANDLE_INSET`` from its end
    nearest the object's origin, where the load hangs least off the grasp), the yaw closing the fingers across
    the part, and the top of the object's wider geoms under the grasp, which the finger tips must stay above."""
    boxes = part_boxes(env, obj)
    top = [b for b in boxes if b[:, 2].max() > fp.z_max - TOP_PART]
    part = footprint_of_points(np.concatenate(top))
    if 2 * part.half_extents[1] > MAX_GRASP_WIDTH - 0.02:
        return None
    origin = body_pos(env, obj)[:2]
    along = float((origin - part.center) @ part.axes[0])
    reach = max(part.half_extents[0] - HANDLE_INSET, 0.0)
    xy = part.center + part.axes[0] * float(np.clip(along, -reach, reach))
    width = 2 * part.half_extents[1] + PART_WIDTH_PLAY
    floor = -np.inf
    for b in boxes:
        rel = (b[:, :2] - xy) @ part.axes.T  # along, across the part
        lo, hi = rel.min(axis=0), rel.max(axis=0)
        under = lo[0] < 0.01 and hi[0] > -0.01 and lo[1] < FINGER_REACH and hi[1] > -FINGER_REACH
        if under and hi[1] - lo[1] > width and b[:, 2].max() < fp.z_max - TOP_PART:
            floor = max(floor, float(b[:, 2].max()))
    return xy, motion.yaw_for_axis(part.axes[1]), floor


def region_test(env: Any, site: str, predicate: str) -> Callable[[np.ndarray], bool] | None:
    """LIBERO's own geometric test of an object's origin at a point for ``On`` ("on": ``SiteObject.under``) or
    ``In`` ("in": ``in_box``) of region ``site``, as its predicates make it; None where the site has none."""
    e = env.robosuite_env
    region = e.object_sites_dict.get(site)
    test = getattr(region, "under" if predicate == "on" else "in_box", None)
    if test is None:
        return None
    pos, mat = e.sim.data.get_site_xpos(site).copy(), e.sim.data.get_site_xmat(site).copy()
    return lambda point: bool(test(pos, mat, point))


def region_spot(env: Any, target: PlaceTarget, wanted: np.ndarray) -> np.ndarray:
    """The drop point nearest ``wanted`` (within ``SPOT_RADIUS``) where LIBERO's test of the target's predicate
    (``region_test``) holds for an origin resting on the support there, and ``SPOT_MARGIN`` round it each way;
    ``wanted`` if it does already, or if no point does. The wine rack's region centre lies over the gap in front
    of its 1.1 cm bar, where a bottle's origin comes to rest outside LIBERO's test."""
    test = region_test(env, target.name, target.predicate)
    if test is None:
        return wanted
    centre_z = float(site_box(env, target.name)[0][2])
    memo: dict[tuple[int, int], bool] = {}

    def holds(i: int, j: int) -> bool:
        if (i, j) not in memo:
            p = wanted + SPOT_STEP * np.array([i, j])
            surface = support_top(env, target.support, p) if target.support is not None else None
            z = (centre_z if surface is None else surface) + REST_GAP
            memo[i, j] = test(np.array([*p, z]))
        return memo[i, j]

    m = round(SPOT_MARGIN / SPOT_STEP)
    n = round(SPOT_RADIUS / SPOT_STEP)
    cells = sorted(
        ((i, j) for i in range(-n, n + 1) for j in range(-n, n + 1)), key=lambda c: c[0] ** 2 + c[1] ** 2
    )
    for i, j in cells:
        if all(holds(i + a, j + b) for a in (0, -m, m) for b in (0, -m, m)):
            return wanted + SPOT_STEP * np.array([i, j])
    return wanted


def slot_offset(site_half: np.ndarray, k: int, n: int) -> np.ndarray:
    """Where object k of n put in one region aims, from the region's centre: spread along the box's longer
    horizontal side over 60% of its half length each way (two moka pots on one burner: the first goes to one
    side, leaving the other side free for the second)."""
    if n < 2:
        return np.zeros(2)
    axis = 0 if site_half[0] >= site_half[1] else 1
    offset = np.zeros(2)
    offset[axis] = (2 * k / (n - 1) - 1) * 0.6 * site_half[axis]
    return offset


def footprint_gap(a: Footprint, b: Footprint) -> float:
    """Separation of two footprints' rectangles along the best of their four edge normals (negative: they
    overlap)."""
    d = b.center - a.center
    gaps = []
    for n in (*a.axes, *b.axes):
        reach = sum(float(np.abs(f.axes @ n) @ f.half_extents) for f in (a, b))
        gaps.append(abs(float(d @ n)) - reach)
    return max(gaps)


def free_spot(
    site_centre: np.ndarray,
    site_half: np.ndarray,
    held: Footprint,
    centre_offset: np.ndarray,
    others: list[Footprint],
    wanted: np.ndarray,
) -> np.ndarray:
    """The drop point in the site's xy box nearest ``wanted`` where the held object (its footprint's centre
    ``centre_offset`` from the point dropped) clears every one of ``others`` by ``SPREAD_GAP``; ``wanted`` if
    none does (a second moka pot beside the first on a stove's burner, not on top of it)."""
    lo, hi = site_centre[:2] - site_half[:2], site_centre[:2] + site_half[:2]
    xs, ys = (np.arange(lo[k] + 0.005, hi[k] - 0.004, 0.01) for k in (0, 1))
    best, best_d = wanted, np.inf
    for x in xs:
        for y in ys:
            p = np.array([x, y])
            moved = Footprint(p + centre_offset, held.axes, held.half_extents, held.z_min, held.z_max)
            if all(footprint_gap(moved, o) >= SPREAD_GAP for o in others):
                d = float(np.linalg.norm(p - wanted))
                if d < best_d:
                    best, best_d = p, d
    return best


def _far_side_turn(env: Any, offset: np.ndarray, target: np.ndarray, yaw: float) -> float:
    """The wrist turn (rad) that swings an object held by a handle (``offset`` from the hand to its origin) to
    the far side of the hand from the robot as it goes to ``target``: the hand then stops short of the target
    rather than a handle's length beyond it (a frying pan's handle pointing away from the robot put the hand
    at the arm's reach). Kept within ``WRIST_REACH`` of LIBERO's reset yaw."""
    base = np.asarray(env.robosuite_env.robots[0].base_pos)[:2]
    away = target - base
    turn = math.atan2(away[1], away[0]) - math.atan2(offset[1], offset[0])
    turn = (turn + math.pi) % (2 * math.pi) - math.pi
    return float(np.clip(yaw + turn, -WRIST_REACH, WRIST_REACH) - yaw)


def rim_direction(env: Any, fp: Footprint) -> np.ndarray:
    """Unit xy direction from a wide object's centre towards the robot base (the rim side to pinch)."""
    base = np.asarray(env.robosuite_env.robots[0].base_pos)[:2]
    d = base - fp.center
    return d / (np.linalg.norm(d) + 1e-9)


def _near_segment(fp: Footprint, a: np.ndarray, b: np.ndarray, margin: float = 0.08) -> bool:
    """Whether a footprint lies within ``margin`` of the straight carry path from ``a`` to ``b`` (xy)."""
    ab = b - a
    t = float(np.clip((fp.center - a) @ ab / (ab @ ab + 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(fp.center - (a + t * ab))) < fp.radius + margin


def _yaw_of(quat: np.ndarray) -> float:
    """Yaw of a downward-pointing gripper orientation (inverse of ``motion.down_quat``)."""
    rel = motion.quat_mul(quat, motion.quat_conj(motion.DOWN_QUAT))
    return 2.0 * math.atan2(rel[2], rel[3])
