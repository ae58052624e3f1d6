"""Push a plate to a table region from inside its rim, closed loop on the plate's measured position."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sim.experts import motion
from sim.experts.articulated import body_boxes
from sim.experts.base import Expert, Waypoint, WaypointFollower
from sim.experts.drawer_place import site_world_box
from sim.experts.scene import body_id, body_pos, eef_pose, object_footprint

FINGER_BELOW = 0.009  # the closed fingers' lowest point below the grip site (gripper pointing down), metres
RIM_START = 0.012  # the grip site comes down this far from the plate's centre, towards the push, metres
RIM_CONTACT = 0.032  # grip site's offset from the plate's centre when the leading finger meets the rim, m
LIFT = 0.005  # between legs the fingers rise this far off the plate's floor, metres
Z_GAIN = 3.0  # height servo gain while pushing (the position servo's is 1)
OUTSIDE = 0.06  # grip site this far from the plate's centre: the fingers are no longer inside the rim, metres
LEG_TOL = 0.01  # a corner of the route counts as reached within this distance, metres
FAR_MARGIN = 0.025  # the plate's edge beyond the obstacle at the route's far corner, metres


@dataclass(frozen=True)
class PushParams:
    """Seeded perturbations of one episode (recorded with the demo)."""

    speed: float
    hover: float  # approach height of the fingers above the plate's top, metres
    clearance: float  # the fingers' bottom above the plate's floor while pushing (below: pressing), metres
    lead: float  # how far past the rim contact the servo aims, metres
    corner_margin: float  # the plate edge's clearance from the obstacle along the route, metres
    goal_offset: tuple[float, float]  # final target's shift inside the region, metres
    yaw_jitter: float  # wrist yaw, radians

    @staticmethod
    def sample(rng: np.random.Generator) -> PushParams:
        return PushParams(
            speed=float(rng.uniform(0.45, 0.6)),
            hover=float(rng.uniform(0.03, 0.06)),
            clearance=float(rng.uniform(-0.004, -0.002)),
            lead=float(rng.uniform(0.025, 0.035)),
            corner_margin=float(rng.uniform(0.006, 0.012)),
            goal_offset=tuple(float(v) for v in rng.uniform(-0.006, 0.006, size=2)),
            yaw_jitter=float(rng.uniform(-0.1, 0.1)),
        )


def axis_aligned_bounds(env: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    """World xy lower and upper corners of an object's footprint."""
    fp = object_footprint(env, name)
    half = np.abs(fp.axes.T) @ fp.half_extents
    return fp.center - half, fp.center + half


def _clearance(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Least distance from the segment ``a``-``b`` to the axis-aligned box ``lo``-``hi`` (xy), sampled."""
    pts = a + np.linspace(0.0, 1.0, 41)[:, None] * (b - a)
    gap = np.maximum(np.maximum(lo - pts, pts - hi), 0.0)
    return float(np.linalg.norm(gap, axis=1).min())


class PlatePushExpert(Expert):
    """Push ``obj`` (a plate) into the table region ``region`` with the closed fingers inside its rim.

    The fingers come down into the plate's flat centre and push its rim from inside: a pin in a ring, so the
    plate cannot slip off the pusher sideways, and the hand stays over the plate, clear of the cabinet's handles
    and of the bowl beside it (a hand pushing the outer edge runs into them). The rim is a ring of 5 mm slabs
    sloping up ~20 degrees, standing on the table by their inner edges: a finger meeting a slab high on its
    slope presses it down outside that ring and tips the plate up over itself. So the fingers push as low as
    they go, the trailing finger pressing the floor lightly (``clearance`` < 0), which holds the plate down and
    drags it along by friction; the height has its own stiffer servo. The wrist keeps one yaw throughout:
    turning the 6 cm finger block inside the plate knocks the plate about.

    Route: out along +y until the plate's edge is past the ``obstacle`` (the cream cheese, whose top edge the rim
    rides up onto), then diagonally back into the region, arriving with the edge ``corner_margin`` beyond the
    obstacle; first along +x if the obstacle's end is level with the plate. Corners and goal come from the poses
    at reset. Each step the servo aims ``lead`` past the rim contact along the line from the plate's measured
    centre to the current corner, so the push steers the plate rather than replaying a path. Between legs the
    fingers draw back to the centre, just off the floor, and come down again behind the new direction (slid
    round the rim under load they work their way under it). Fingers that end up outside the rim go back up and
    start again, ``max_retries`` times.
    """

    def __init__(self, obj: str, region: str, obstacle: str, seed: int, max_retries: int = 2) -> None:
        super().__init__(seed)
        self.obj = obj
        self.region = region
        self.obstacle = obstacle
        self.max_retries = max_retries
        self.p = PushParams.sample(self.rng)

    @property
    def params(self) -> dict[str, Any]:
        return {
            "expert": "plate_push",
            "object": self.obj,
            "region": self.region,
            "obstacle": self.obstacle,
            **asdict(self.p),
        }

    # -- planning ---------------------------------------------------------------------------------------
    def reset(self, env: Any) -> None:
        self.failed = False
        self.retries = 0
        fp = object_footprint(env, self.obj)
        self.radius = float(fp.half_extents.max())
        self.floor_z = self._floor_z(env)
        self.top_z = fp.z_max
        self.route = self._route(env)
        self.leg = 0
        self.push_z = self.floor_z + self.p.clearance + FINGER_BELOW
        self.quat = motion.down_quat(self.p.yaw_jitter)  # fingers closing along world y, as at LIBERO's reset
        self._plan_approach(env)

    def _route(self, env: Any) -> list[np.ndarray]:
        """Corner points of the plate's path, ending at the goal inside the region.

        The plate goes out along +y past the obstacle's far side (the cream cheese, whose top edge the rim rides
        up onto), then diagonally back into the region, arriving with its edge ``corner_margin`` beyond the
        obstacle. If the obstacle's end is level with the plate, the plate first moves out along +x past it.
        """
        centre, half = site_world_box(env, self.region)
        lo, hi = axis_aligned_bounds(env, self.obstacle)
        plate = body_pos(env, self.obj)[:2]
        r, m = self.radius, self.p.corner_margin
        x_clear = max(float(plate[0]), float(hi[0]) + r + m)
        corner = np.array([x_clear, float(hi[1]) + r + FAR_MARGIN + m])
        goal = centre[:2] + np.array([0.35 * half[0], 0.0]) + np.asarray(self.p.goal_offset)
        goal[1] = np.clip(hi[1] + r + m, centre[1] - 0.5 * half[1], centre[1] + 0.75 * half[1])
        route = [corner, goal]
        if _clearance(plate, corner, lo, hi) < r + m:
            route.insert(0, np.array([x_clear, min(float(plate[1]) + 0.03, float(lo[1]) - r - m)]))
        return route

    def _floor_z(self, env: Any) -> float:
        """Top of the plate's floor: the highest point of its collision geom nearest the body's axis."""
        boxes = body_boxes(env, body_id(env, self.obj))
        c = body_pos(env, self.obj)
        floor = min(boxes, key=lambda b: float(np.linalg.norm(b.center[:2] - c[:2])))
        return float(floor.center[2] + floor.world_half[2])

    def _direction(self, env: Any) -> tuple[np.ndarray, float]:
        plate = body_pos(env, self.obj)[:2]
        e = self.route[self.leg] - plate
        d = float(np.linalg.norm(e))
        return e / (d + 1e-9), d

    def _plan_approach(self, env: Any) -> None:
        self.stage = "approach"
        u, _ = self._direction(env)
        xy = body_pos(env, self.obj)[:2] + u * RIM_START
        pos, _ = eef_pose(env)
        hover_z = self.top_z + self.p.hover + FINGER_BELOW
        s = self.p.speed
        grip = motion.GRIP_CLOSE
        plan = []
        if pos[2] < hover_z - 0.01:
            plan.append(Waypoint("rise", np.array([*pos[:2], hover_z]), self.quat, grip, 2 * s, tol=0.015))
        plan += [
            Waypoint("approach", np.array([*xy, hover_z]), self.quat, grip, 2.5 * s, tol=0.01, timeout=100),
            Waypoint("descend", np.array([*xy, self.push_z]), self.quat, grip, s, tol=0.004, timeout=60),
        ]
        self.follower = WaypointFollower(plan)

    def _plan_recontact(self, env: Any) -> None:
        """Between legs: fingers back to the plate's centre just off its floor, then down behind the new push."""
        self.stage = "recontact"
        u, _ = self._direction(env)
        plate = body_pos(env, self.obj)[:2]
        low = self.floor_z + LIFT + FINGER_BELOW
        xy = plate + u * RIM_START
        s, q, grip = self.p.speed, self.quat, motion.GRIP_CLOSE
        self.follower = WaypointFollower(
            [
                Waypoint("back", np.array([*plate, low]), q, grip, s, tol=0.006, timeout=15),
                Waypoint("over", np.array([*xy, low]), q, grip, s, tol=0.006, timeout=15),
                Waypoint("lower", np.array([*xy, self.push_z]), q, grip, s, tol=0.004, timeout=10),
            ]
        )

    # -- acting -----------------------------------------------------------------------------------------
    def act(self, env: Any) -> np.ndarray:
        if self.stage in ("approach", "recontact"):
            if not self.follower.done:
                return self.follower.step(env)
            self.stage = "push"
        u, d = self._direction(env)
        if d < LEG_TOL and self.leg + 1 < len(self.route):
            self.leg += 1
            self._plan_recontact(env)
            return self.follower.step(env)
        pos, quat = eef_pose(env)
        plate = body_pos(env, self.obj)[:2]
        if np.linalg.norm(pos[:2] - plate) > OUTSIDE:  # the fingers slipped over or under the rim
            self.retries += 1
            if self.retries > self.max_retries:
                self.failed = True
                return motion.servo_action(pos, quat, pos, self.quat, motion.GRIP_CLOSE)
            self._plan_approach(env)
            return self.follower.step(env)
        target = plate + u * (RIM_CONTACT + min(self.p.lead, d))
        action = motion.servo_action(
            pos, quat, np.array([*target, pos[2]]), self.quat, motion.GRIP_CLOSE, self.p.speed
        )
        # height on its own, stiffer gain: the arm rises as it pulls towards the base, and fingers lifted a few
        # millimetres meet the rim high on its slope, outside the ring the plate stands on, and tip the plate
        action[2] = float(np.clip(Z_GAIN * (self.push_z - pos[2]) / motion.POS_SCALE, -1.0, 1.0))
        return action
