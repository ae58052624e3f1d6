"""Open a drawer, then put an object inside it: ``DrawerOpenExpert`` composed with a rim pick-and-place."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from sim.experts import motion
from sim.experts.articulated import DrawerOpenExpert, body_boxes, joint_state
from sim.experts.base import Expert, Waypoint, WaypointFollower
from sim.experts.pick_place import RIM_INSET, PickPlaceExpert, PlaceTarget, rim_direction
from sim.experts.scene import eef_pose, geom_corners, object_footprint, subtree_geoms

BACK_OFF = 0.05  # how far the open hand backs off the let-go handle along the pull direction, metres
CLEARANCE = 0.04  # grip site above the drawer's top while the hand turns down over the object, metres
# the hand comes down this far outside the rim grasp, then reaches in below the drawer's handle, metres
RIM_OUT = 0.015
PLAY = 0.004  # drop-point jitter allowed along the pull, metres
SLIDE = 0.06  # how far the grasped object slides along the pull direction before it rises, metres
MARGIN = 0.004  # a drawer closed after: the object's edges clear the front wall and the overhang by this much
OVERHANG_HEIGHT = 0.08  # what lies this far above the drawer's walls overhangs it (the next drawer's handle)


def site_world_box(env: Any, site: str) -> tuple[np.ndarray, np.ndarray]:
    """World centre and world-axis-aligned half sizes of a box site (LIBERO turns some region sites)."""
    import mujoco

    model, data = env.sim.model._model, env.sim.data._data
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    if sid < 0:
        raise KeyError(f"no site {site!r} in the scene")
    rot = data.site_xmat[sid].reshape(3, 3)
    return data.site_xpos[sid].copy(), np.abs(rot) @ model.site_size[sid]


def overhang(env: Any, fixture: str, joint: str, region: str, pull: np.ndarray) -> float | None:
    """How far along ``pull`` (a coordinate, world xy dot ``pull``) the fixture reaches out over its open drawer
    (``joint``'s): the front-most of its collision geoms not on the drawer that lie just above the drawer's
    walls, over its region (the handle of the drawer above); None where nothing does."""
    model = env.sim.model._model
    body = joint_state(env, joint).body
    walls_top = max(float(b.center[2] + b.world_half[2]) for b in body_boxes(env, body))
    centre, half = site_world_box(env, region)
    reach = None
    for g in subtree_geoms(env, fixture):
        if int(model.geom_bodyid[g]) == body:
            continue
        corners = geom_corners(env, [g])
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        over = np.all(hi[:2] > centre[:2] - half[:2]) and np.all(lo[:2] < centre[:2] + half[:2])
        if over and walls_top - 0.002 < lo[2] < walls_top + OVERHANG_HEIGHT:
            s = float(np.max(corners[:, :2] @ pull[:2]))
            reach = s if reach is None else max(reach, s)
    return reach


class _IntoDrawer(PickPlaceExpert):
    """Pick-and-place into a drawer's region site: the object first slides out from under the opened drawer
    (along ``pull``), then rises; it is lowered ``inset`` behind the region's front face, towards its floor.
    With ``inside`` (the fixture and the drawer's joint, where the drawer is closed after), the object must come
    to lie inside the drawer's walls, clear of what overhangs the drawer (``overhang``): the drop point moves
    along the pull to keep ``MARGIN`` from both, or to the middle of the space between them where the object
    does not fit with that. (Leaning on the front wall, a bowl's rim catches under the drawer above as the
    drawer is pushed shut.)"""

    def __init__(
        self, obj: str, region: str, seed: int, inset: float, inside: tuple[str, str] | None = None
    ) -> None:
        super().__init__(obj, PlaceTarget("site", region, release_gap=0.015), seed)
        # faster and lower than the pick-and-place's own draw: the drawer has used a third of the step limit
        self.p = replace(
            self.p,
            speed=float(self.rng.uniform(0.85, 1.0)),
            carry_margin=float(self.rng.uniform(0.04, 0.06)),
        )
        self.rim_out = RIM_OUT
        self.inset = inset
        self.inside = inside
        self.pull = np.zeros(3)  # set by the owner once the drawer's pull direction is known

    def _target_xy_top(self, env: Any) -> tuple[np.ndarray, float]:
        centre, half = site_world_box(env, self.target.name)
        u = self.pull[:2]
        front = centre[:2] + u * float(np.abs(u) @ half[:2])
        offset = np.asarray(self.p.place_offset)
        along = float(offset @ u)  # the opening leaves the object ~1 cm of play along the pull
        offset = offset + u * (float(np.clip(along, -PLAY, PLAY)) - along)
        drop = front - u * self.inset + offset
        over = None if self.inside is None else overhang(env, *self.inside, self.target.name, self.pull)
        if over is not None:
            fp = object_footprint(env, self.obj)
            ahead = float(np.abs(fp.axes @ u) @ fp.half_extents)  # the object's half length along the pull
            lo, hi = over + ahead + MARGIN, float(front @ u) - ahead - MARGIN
            s = float(drop @ u)
            target = float(np.clip(s, lo, hi)) if lo <= hi else 0.5 * (lo + hi)
            drop = drop + u * (target - s)
        return drop, float(centre[2] - half[2])

    def _place_plan(self, env: Any) -> list[Waypoint]:
        plan = super()._place_plan(env)
        pos, _ = eef_pose(env)
        slid = pos + np.array([*(self.pull[:2] * SLIDE), 0.015])
        lift = plan[0]
        slide = Waypoint("slide", slid, lift.quat, motion.GRIP_CLOSE, lift.speed, tol=0.015, timeout=30)
        return [slide, replace(lift, pos=np.array([*slid[:2], lift.pos[2]])), *plan[1:]]


@dataclass(frozen=True)
class DrawerPlaceParams:
    open_depth: float  # how far the drawer is pulled open, metres of slide
    inset: float  # drop point behind the region's front face, metres

    @staticmethod
    def sample(rng: np.random.Generator) -> DrawerPlaceParams:
        return DrawerPlaceParams(
            open_depth=float(rng.uniform(0.105, 0.11)),
            inset=float(rng.uniform(0.045, 0.048)),
        )


class DrawerPlaceExpert(Expert):
    """Pull a drawer partly open, let go of the handle, then pick ``obj`` by its rim and lower it into the
    drawer's region site; LIBERO's ``In`` holds once the object's origin is inside the region.

    The drawer opens ``open_depth`` (~11 cm), enough for a bowl: opened past LIBERO's "open" threshold
    (14 cm) it overhangs the bowl, and the hand reaching for the rim runs into it. ``inside``: the drawer is
    closed after, so the object must end inside its walls (``_IntoDrawer``).
    """

    def __init__(
        self, fixture: str, joint: str, obj: str, region: str, seed: int, inside: bool = False
    ) -> None:
        super().__init__(seed)
        drawer_seed, place_seed = (int(s) for s in self.rng.integers(2**31, size=2))
        self.p = DrawerPlaceParams.sample(self.rng)
        self.joint = joint
        self.obj = obj
        self.drawer = DrawerOpenExpert(fixture, joint, drawer_seed)
        self.place = _IntoDrawer(obj, region, place_seed, self.p.inset, (fixture, joint) if inside else None)

    @property
    def params(self) -> dict[str, Any]:
        return {
            "expert": "drawer_place",
            **asdict(self.p),
            "drawer": self.drawer.params,
            "place": self.place.params,
        }

    def reset(self, env: Any) -> None:
        self.failed = False
        self.stage = "drawer"
        self.pulled = False  # whether the drawer expert has acted (holds the handle)
        self.drawer.reset(env)
        self.place.pull = self.drawer.pull_dir(env)

    def _opened(self, env: Any) -> bool:
        return self.drawer.sign * joint_state(env, self.joint).qpos >= self.p.open_depth

    def _let_go_plan(self, env: Any) -> list[Waypoint]:
        """Open the gripper, back off the handle, draw back above the rim grasp clear of the drawer's top (hand
        still horizontal: the arm, stretched by the pull, bends first), then turn the hand down."""
        pos, quat = eef_pose(env)
        u = self.drawer.pull_dir(env)
        js = joint_state(env, self.joint)
        top = max(float(b.center[2] + b.world_half[2]) for b in body_boxes(env, js.body))
        fp = object_footprint(env, self.obj)
        d = rim_direction(env, fp)
        over = np.array([*(fp.center + d * (fp.half_extents[1] - RIM_INSET + RIM_OUT)), top + CLEARANCE])
        back = pos + u * BACK_OFF
        down = motion.down_quat(motion.yaw_for_axis(d))
        grip = motion.GRIP_OPEN
        return [
            Waypoint("let_go", pos, quat, grip, 0.5, tol=0.02, hold=6, timeout=10),
            Waypoint("back_off", back, quat, grip, 1.0, tol=0.02, timeout=30),
            Waypoint(
                "retract",
                np.array([over[0], back[1], over[2]]),
                quat,
                grip,
                tol=0.03,
                rot_tol=0.3,
                timeout=40,
            ),
            Waypoint("over", over, down, grip, 1.0, tol=0.03, rot_tol=0.3, timeout=40),
        ]

    def act(self, env: Any) -> np.ndarray:
        if self.stage == "drawer" and self._opened(env):
            self.stage = "let_go"
            # a drawer open before this expert came (LIBERO-90's drawer tasks start so): no handle to let go
            plan = self._let_go_plan(env) if self.pulled else []
            self.follower = WaypointFollower(plan)
        if self.stage == "let_go" and self.follower.done:
            self.stage = "place"
            self.place.reset(env)
        if self.stage == "drawer":
            self.pulled = True
            action = self.drawer.act(env)
            self.failed = self.drawer.failed
        elif self.stage == "let_go":
            action = self.follower.step(env)
        else:
            action = self.place.act(env)
            self.failed = self.place.failed
        return action
