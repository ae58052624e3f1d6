"""Put an object into a region under a board or a roof of its fixture (a shelf's lower or upper layer) from the
side the fixture leaves open: ``SidePlaceExpert``.

The open side is the face of the region's site box beyond which none of the fixture's collision geoms lie; the
object is grasped from above as ``PickPlaceExpert`` grasps it, and goes in with its far end first while the hand
stays outside the fixture. An object held by a handle sags (a frying pan ~40 degrees) and is then taller than the
layer: it goes in low end first, over the layer's floor, as far as its parts above the layer's ceiling allow;
lowered, it comes level on the floor, and the hand pushes it in to its place.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sim.experts import motion
from sim.experts.base import Waypoint, WaypointFollower
from sim.experts.pick_place import WRIST_REACH, PickPlaceExpert, PlaceTarget, _yaw_of
from sim.experts.scene import (
    body_pos,
    eef_pose,
    object_footprint,
    part_boxes,
    ray_hit,
    robot_geoms,
    subtree_geoms,
)

PROBE = 0.03  # how far beyond a face of the region the fixture's geoms are looked for, metres
BAND = 0.8  # the probe's width: this fraction of the region's other half sizes
FRONT_INSET = 0.03  # the object's origin at least this far inside the region's open face, metres
BACK_GAP = 0.015  # the object's back end clears the region's far face by this much, metres
ENTRY_GAP = 0.02  # before going in, the object's leading end stops this far outside the fixture, metres
CEILING_GAP = 0.01  # parts of the held object above the ceiling less this stay outside the fixture, metres
HAND_CLEAR = 0.05  # the grip site stays this far outside the fixture's front, metres
RELEASE_GAP = 0.005  # the object's bottom above the layer's floor when lowered and pushed, metres
OFF_ORIGIN = 0.03  # a grasp further than this from the object's origin turns the object's far end inwards


@dataclass(frozen=True)
class Opening:
    """A region's open side in world terms: ``out`` (xy unit) points out of the region through it; ``face`` and
    ``back`` are the region's open and far faces and ``front`` the fixture's front, as coordinates along ``out``;
    ``across`` (xy unit) and ``half_across`` span the region's width; ``centre`` is the site's centre."""

    out: np.ndarray
    across: np.ndarray
    centre: np.ndarray
    face: float
    back: float
    front: float
    half_across: float
    z_lo: float
    z_hi: float


def _site_frame(env: Any, site: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World centre, rotation (columns: the site box's axes) and half sizes of a box site."""
    import mujoco

    model, data = env.sim.model._model, env.sim.data._data
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    if sid < 0:
        raise KeyError(f"no site {site!r} in the scene")
    return data.site_xpos[sid].copy(), data.site_xmat[sid].reshape(3, 3).copy(), model.site_size[sid].copy()


def _interval(pts: np.ndarray, axis: np.ndarray) -> tuple[float, float]:
    proj = pts @ axis
    return float(proj.min()), float(proj.max())


def opening(env: Any, fixture: str, site: str) -> Opening:
    """The open side of region ``site`` of ``fixture``: of the site box's four side faces, the one beyond which
    (within ``PROBE``, over ``BAND`` of the face) no collision box of the fixture lies; among several, the one
    facing the robot most. ``front`` is how far out the fixture's boxes beside the region (across its width, within
    ``PROBE``, and at its heights) reach: the shelf's side walls stand 1 cm out of its layers' faces."""
    centre, rot, half = _site_frame(env, site)
    vertical = int(np.argmax(np.abs(rot[2])))
    z_half = float(np.abs(rot[2]) @ half)
    boxes = [b - centre for b in part_boxes(env, fixture)]
    base = np.asarray(env.robosuite_env.robots[0].base_pos)[:2] - centre[:2]
    best: Opening | None = None
    best_score = -math.inf
    for k in (k for k in range(3) if k != vertical):
        other = next(j for j in range(3) if j not in (k, vertical))
        for sign in (1.0, -1.0):
            out = sign * rot[:2, k] / np.linalg.norm(rot[:2, k])
            across = rot[:2, other] / np.linalg.norm(rot[:2, other])
            out3, across3 = np.array([*out, 0.0]), np.array([*across, 0.0])
            z3 = np.array([0.0, 0.0, 1.0])
            blocked, front = False, float(half[k])
            for b in boxes:
                lo_a, hi_a = _interval(b, across3)
                lo_z, hi_z = _interval(b, z3)
                lo_o, hi_o = _interval(b, out3)
                reach = (
                    half[other] + PROBE
                )  # the fixture's front: its boxes beside and over the region's width
                if hi_a > -reach and lo_a < reach and hi_z > -z_half and lo_z < z_half:
                    front = max(front, hi_o)
                inside = hi_a > -BAND * half[other] and lo_a < BAND * half[other]
                if inside and hi_z > -BAND * z_half and lo_z < BAND * z_half:
                    blocked |= hi_o > half[k] and lo_o < half[k] + PROBE
            score = float(out @ base) / (np.linalg.norm(base) + 1e-9) - (2.0 if blocked else 0.0)
            if score > best_score:
                best_score = score
                best = Opening(
                    out=out,
                    across=across,
                    centre=centre,
                    face=float(centre[:2] @ out + half[k]),
                    back=float(centre[:2] @ out - half[k]),
                    front=float(centre[:2] @ out) + front,
                    half_across=float(half[other]),
                    z_lo=float(centre[2] - z_half),
                    z_hi=float(centre[2] + z_half),
                )
    assert best is not None
    return best


@dataclass(frozen=True)
class SidePlaceParams:
    """Seeded perturbations of the way in (recorded with the demo)."""

    clearance: float  # the held object's lowest point above the layer's floor on the way in, metres
    inset: float  # extra depth of the drop point behind the region's open face, metres
    push_speed: float

    @staticmethod
    def sample(rng: np.random.Generator) -> SidePlaceParams:
        return SidePlaceParams(
            clearance=float(rng.uniform(0.012, 0.02)),
            inset=float(rng.uniform(0.0, 0.015)),
            push_speed=float(rng.uniform(0.4, 0.6)),
        )


class SidePlaceExpert(PickPlaceExpert):
    """Grasp ``obj`` from above (``PickPlaceExpert``'s grasp, retried alike), lift it clear of the layer's floor,
    turn it far end inwards, carry it to the fixture's open side (``opening``), put it in with the hand outside,
    lower it onto the floor and push it in until its origin, which LIBERO's ``In`` tests, is in the region."""

    def __init__(self, obj: str, region: str, fixture: str, seed: int) -> None:
        super().__init__(obj, PlaceTarget("site", region), seed)
        self.fixture = fixture
        self.side = SidePlaceParams.sample(self.rng)

    @property
    def params(self) -> dict[str, Any]:
        return {
            "expert": "side_place",
            "object": self.obj,
            "region": self.target.name,
            "fixture": self.fixture,
            **asdict(self.p),
            **asdict(self.side),
        }

    # -- planning ---------------------------------------------------------------------------------------
    def _turn(self, env: Any, out: np.ndarray) -> float:
        """The wrist turn that puts the object's origin inwards (along -out) of the hand, within the wrist's
        reach; none for an object grasped near its origin."""
        pos, quat = eef_pose(env)
        offset = body_pos(env, self.obj)[:2] - pos[:2]
        if np.linalg.norm(offset) < OFF_ORIGIN:
            return 0.0
        turn = math.atan2(-out[1], -out[0]) - math.atan2(offset[1], offset[0])
        turn = (turn + math.pi) % (2 * math.pi) - math.pi
        yaw = _yaw_of(quat)
        return float(np.clip(yaw + turn, -WRIST_REACH, WRIST_REACH) - yaw)

    def _lift_plan(self, env: Any) -> list[Waypoint]:
        """Fix the drop point and the layer's floor and ceiling there, and lift the object clear of the floor."""
        pos, quat = eef_pose(env)
        o = opening(env, self.fixture, self.target.name)
        self.o = o
        self.yaw = _yaw_of(quat) + self._turn(env, o.out)
        origin = body_pos(env, self.obj)[:2]
        fp = object_footprint(env, self.obj)
        self.below = float(pos[2] - fp.z_min)  # grip site above the object's bottom, as grasped (level)
        corners = np.array(
            [
                fp.center + sx * fp.axes[0] * fp.half_extents[0] + sy * fp.axes[1] * fp.half_extents[1]
                for sx in (-1, 1)
                for sy in (-1, 1)
            ]
        )
        turn = self.yaw - _yaw_of(quat)
        c, s = math.cos(turn), math.sin(turn)
        rel = (corners - origin) @ np.array([[c, s], [-s, c]])  # turned with the wrist
        behind = float(np.max(-(rel @ o.out)))  # the object's extent behind its origin, inwards
        depth = min(o.face - FRONT_INSET - self.side.inset, o.back + behind + BACK_GAP)
        across = float(np.clip(self.p.place_offset[0], -0.4 * o.half_across, 0.4 * o.half_across))
        self.goal = o.centre[:2] + o.across * across + o.out * (depth - float(o.centre[:2] @ o.out))
        # the layer's floor and ceiling over the drop point: rays from the region's centre (from its top, a ray
        # may start inside the board above)
        skip = subtree_geoms(env, self.obj) | robot_geoms(env)
        floor = ray_hit(
            env, np.array([*self.goal, o.centre[2]]), np.array([0.0, 0.0, -1.0]), lambda g: g not in skip
        )
        self.floor = o.z_lo if floor is None else float(floor[2])
        own = subtree_geoms(env, self.fixture)
        ceiling = ray_hit(
            env, np.array([*self.goal, self.floor + 0.01]), np.array([0.0, 0.0, 1.0]), own.__contains__
        )
        self.ceiling = math.inf if ceiling is None else float(ceiling[2])
        z = pos[2] + max(self.floor + self.side.clearance - fp.z_min, 0.0) + self._hang
        quat_turned = motion.down_quat(self.yaw)
        return [
            Waypoint("lift", np.array([*pos[:2], z]), quat_turned, motion.GRIP_CLOSE, self.p.speed, tol=0.02)
        ]

    def _enter_plan(self, env: Any) -> list[Waypoint]:
        """Carry the object (as it hangs now) to the open side, put it in as far as its parts above the ceiling
        allow with the hand outside, and lower it onto the floor."""
        o = self.o
        pos, _ = eef_pose(env)
        pts = np.concatenate(part_boxes(env, self.obj))
        turn = self.yaw - _yaw_of(eef_pose(env)[1])
        c, s = math.cos(turn), math.sin(turn)
        rel_xy = (pts[:, :2] - pos[:2]) @ np.array([[c, s], [-s, c]])
        along = rel_xy @ o.out  # the held object's points along the way out, from the hand
        raise_z = max(self.floor + self.side.clearance - float(pts[:, 2].min()), 0.0)
        z_carry = pos[2] + raise_z
        origin_rel = (body_pos(env, self.obj)[:2] - pos[:2]) @ np.array([[c, s], [-s, c]])
        hand_goal = self.goal - origin_rel
        goal_s = float(hand_goal @ o.out)
        high = pts[:, 2] + raise_z > self.ceiling - CEILING_GAP
        stop_s = max(goal_s, o.front + HAND_CLEAR)
        if high.any():
            stop_s = max(stop_s, o.front + CEILING_GAP - float(along[high].min()))
        entry_s = max(stop_s, o.front + ENTRY_GAP - float(along.min()))
        side = hand_goal - o.out * goal_s
        z_level = self.floor + RELEASE_GAP + self.below
        q = motion.down_quat(self.yaw)
        sp = self.p.speed
        return [
            Waypoint(
                "carry",
                np.array([*(side + o.out * entry_s), z_carry]),
                q,
                motion.GRIP_CLOSE,
                sp,
                tol=0.015,
                timeout=120,
            ),
            Waypoint(
                "insert",
                np.array([*(side + o.out * stop_s), z_carry]),
                q,
                motion.GRIP_CLOSE,
                0.6 * sp,
                tol=0.012,
                timeout=60,
            ),
            Waypoint(
                "lower",
                np.array([*(side + o.out * stop_s), z_level]),
                q,
                motion.GRIP_CLOSE,
                0.5 * sp,
                tol=0.01,
                timeout=60,
            ),
        ]

    def _push_plan(self, env: Any) -> list[Waypoint]:
        """Slide the object, level on the floor now, until its origin is at the drop point."""
        pos, _ = eef_pose(env)
        origin = body_pos(env, self.obj)[:2]
        target = pos[:2] + (self.goal - origin)
        z = self.floor + RELEASE_GAP + self.below
        return [
            Waypoint(
                "push",
                np.array([*target, z]),
                motion.down_quat(self.yaw),
                motion.GRIP_CLOSE,
                self.side.push_speed,
                tol=0.01,
                timeout=80,
            ),
        ]

    def _release_plan(self, env: Any) -> list[Waypoint]:
        """Let go, back out of the fixture along its open side, then rise."""
        pos, quat = eef_pose(env)
        back = pos + np.array([*(self.o.out * HAND_CLEAR), 0.0])
        up = back + np.array([0.0, 0.0, self.p.hover])
        return [
            Waypoint("release", pos, quat, motion.GRIP_OPEN, 0.5, tol=0.02, hold=10),
            Waypoint("back_out", back, quat, motion.GRIP_OPEN, self.p.speed, tol=0.02, timeout=40),
            Waypoint("retreat", up, quat, motion.GRIP_OPEN, self.p.speed, tol=0.02, timeout=60),
        ]

    # -- acting -----------------------------------------------------------------------------------------
    _NEXT = {"grasp": "lift", "lift": "enter", "enter": "push", "push": "release"}

    def act(self, env: Any) -> np.ndarray:
        if self.follower.done and self.stage in self._NEXT:
            self.stage = self._NEXT[self.stage]
            plans = {
                "lift": self._lift_plan,
                "enter": self._enter_plan,
                "push": self._push_plan,
                "release": self._release_plan,
            }
            self.follower = WaypointFollower(plans[self.stage](env))
        wp = self.follower.current
        if self.stage == "enter" and wp is not None and wp.name == "carry" and not self._holding(env):
            self._retry(env)
        return self.follower.step(env)
