"""Experts for articulated fixtures, from privileged joint state: pull a drawer open or push it shut, turn a
stove knob on or off.

They read the fixture's joint (``qpos``, world axis, anchor) and the collision geoms of the moving part, and
close the loop on the joint: a drawer is held by its handle and pulled until its slide joint is past LIBERO's
"open" threshold (or pushed until past "closed"), a knob is gripped by its fin and twisted until its hinge is
past the "turned on" (or "turned off") threshold. A grasp
that slips (the hand no longer where the grasped part is) is retried from the approach a bounded number of
times; then the expert gives up (``failed``).
"""

from __future__ import annotations

import abc
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sim.experts import motion
from sim.experts.base import Expert, Waypoint, WaypointFollower
from sim.experts.scene import eef_pose

WRIST_REACH = 2.5  # rad of gripper yaw either way from LIBERO's reset the wrist turns to, with a margin
PAD_BACK = 0.004  # finger pads' centres behind the grip site, towards the hand, metres
STUCK_MOVE = 0.001  # a pulled drawer that opens less than this in STUCK_STEPS steps is stuck, metres
STUCK_STEPS = 20
# steps the hand has to settle in front of a drawer's handle: after a push from above it can stop 1.5 cm low of
# it (libero_90 23) and then goes on to the handle from there
PRE_GRASP_STEPS = 50

# -- privileged joint / geometry queries ---------------------------------------------------------------------


@dataclass(frozen=True)
class JointState:
    """One hinge or slide joint in world terms."""

    qpos: float
    axis: np.ndarray  # (3,) world unit axis
    anchor: np.ndarray  # (3,) world point on the axis
    body: int  # MuJoCo id of the body the joint moves


def _model_data(env: Any) -> tuple[Any, Any]:
    return env.sim.model._model, env.sim.data._data


def joint_state(env: Any, joint: str) -> JointState:
    import mujoco

    model, data = _model_data(env)
    j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
    if j < 0:
        raise KeyError(f"no joint {joint!r} in the scene")
    return JointState(
        float(data.qpos[model.jnt_qposadr[j]]),
        data.xaxis[j].copy(),
        data.xanchor[j].copy(),
        int(model.jnt_bodyid[j]),
    )


@dataclass(frozen=True)
class Box:
    """A collision box in world terms: centre, rotation (columns: the box's axes) and half sizes."""

    center: np.ndarray
    rot: np.ndarray
    half: np.ndarray

    @property
    def world_half(self) -> np.ndarray:
        """Half sizes of the box's world-axis-aligned bounding box."""
        return np.abs(self.rot) @ self.half

    def longest_horizontal_axis(self) -> np.ndarray:
        """Unit xy direction of the box axis with the largest horizontal extent."""
        best, best_len = np.array([1.0, 0.0]), -1.0
        for k in range(3):
            a = self.rot[:, k]
            length = self.half[k] * float(np.linalg.norm(a[:2]))
            if length > best_len:
                best, best_len = a[:2] / (np.linalg.norm(a[:2]) + 1e-12), length
        return best


def body_boxes(env: Any, body: int) -> list[Box]:
    """The collision boxes attached directly to ``body``."""
    import mujoco

    model, data = _model_data(env)
    out = []
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) != body or model.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX:
            continue
        if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
            continue
        out.append(
            Box(data.geom_xpos[g].copy(), data.geom_xmat[g].reshape(3, 3).copy(), model.geom_size[g].copy())
        )
    return out


def articulation_ranges(env: Any, fixture: str) -> dict[str, list[float]]:
    """LIBERO's articulation ranges of a fixture (``default_open_ranges``, ``default_turnon_ranges`` ...)."""
    return dict(env.robosuite_env.get_object(fixture).object_properties["articulation"])


def joint_target(env: Any, fixture: str, joint: str, ranges: str, margin: float) -> tuple[float, float]:
    """The qpos direction (+1 or -1) from the joint's position now to LIBERO's ``ranges`` threshold of
    ``fixture`` (``default_open_ranges``, ``default_close_ranges``), and the position ``margin`` past it."""
    bounds = articulation_ranges(env, fixture)[ranges]
    sign = 1.0 if np.mean(bounds) > joint_state(env, joint).qpos else -1.0
    threshold = min(bounds) if sign > 0 else max(bounds)
    return sign, threshold + sign * margin


def _horizontal_quat(pull_xy: np.ndarray) -> np.ndarray:
    """Gripper pointing horizontally against ``pull_xy`` (into the fixture), fingers closing along world z."""
    pointing_neg_y = np.array([math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4)])  # 90 deg about x
    phi = math.atan2(pull_xy[1], pull_xy[0]) - math.pi / 2
    return motion.quat_mul(motion.yaw_quat(phi), pointing_neg_y)


def _gripper_closed_on_something(env: Any) -> bool:
    return float(np.abs(np.asarray(env.raw_obs["robot0_gripper_qpos"])).sum()) > 0.004


# -- drawer ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DrawerParams:
    speed: float
    standoff: float  # how far in front of the handle the gripper turns horizontal, metres
    grasp_shift: float  # along the handle bar, metres
    grasp_depth: float  # how far past the bar's centre line the finger pads' centres go, metres
    pull_lead: float  # how far ahead of the handle the pull servo aims, metres

    @staticmethod
    def sample(rng: np.random.Generator) -> DrawerParams:
        return DrawerParams(
            speed=float(rng.uniform(0.7, 1.0)),
            standoff=float(rng.uniform(0.07, 0.1)),
            grasp_shift=float(rng.uniform(-0.01, 0.01)),
            grasp_depth=float(rng.uniform(-0.002, 0.002)),
            pull_lead=float(rng.uniform(0.02, 0.03)),
        )


class GraspThenMove(Expert):
    """Grasp a fixture's part with a waypoint plan (``_plan_grasp`` sets ``stage = "grasp"``), then drive
    it closed loop (``_start_motion`` once the plan is done, ``_motion_action`` every step after); a lost grip
    calls ``_retry``, which grasps again at most ``max_retries`` times before giving up."""

    max_retries: int

    @abc.abstractmethod
    def _plan_grasp(self, env: Any) -> None: ...

    @abc.abstractmethod
    def _start_motion(self, env: Any) -> None: ...

    @abc.abstractmethod
    def _motion_action(self, env: Any) -> np.ndarray: ...

    def _retry(self, env: Any) -> None:
        self.retries += 1
        if self.retries > self.max_retries:
            self.failed = True
            return
        self._plan_grasp(env)

    def act(self, env: Any) -> np.ndarray:
        if self.stage == "grasp" and self.follower.done:
            self._start_motion(env)
        if self.stage != "grasp":
            return self._motion_action(env)
        return self.follower.step(env)


class DrawerOpenExpert(GraspThenMove):
    """Grasp a drawer's handle from the front (gripper horizontal, fingers closing vertically) and pull it along
    its slide joint until ``open_margin`` past LIBERO's open threshold.

    The handle is the drawer's collision box that stands out furthest along the pull direction; the pull
    direction is the way the slide joint's ``qpos`` moves when it opens. A handle that slips out of the grip
    is grasped again (``max_retries``).
    """

    def __init__(
        self,
        fixture: str,
        joint: str,
        seed: int,
        open_margin: float = 0.012,
        max_retries: int = 2,
    ) -> None:
        super().__init__(seed)
        self.fixture = fixture
        self.joint = joint
        self.open_margin = open_margin
        self.max_retries = max_retries
        self.p = DrawerParams.sample(self.rng)

    @property
    def params(self) -> dict[str, Any]:
        return {"expert": "drawer_open", "fixture": self.fixture, "joint": self.joint, **asdict(self.p)}

    def reset(self, env: Any) -> None:
        self.failed = False
        self.retries = 0
        ranges = articulation_ranges(env, self.fixture)
        opened, closed = ranges["default_open_ranges"], ranges["default_close_ranges"]
        self.sign = 1.0 if np.mean(opened) > np.mean(closed) else -1.0  # qpos direction that opens
        threshold = min(opened) if self.sign > 0 else max(opened)
        self.target_q = threshold + self.sign * self.open_margin
        self._plan_grasp(env)

    def is_open(self, env: Any) -> bool:
        return self.sign * (joint_state(env, self.joint).qpos - self.target_q) >= 0

    # -- geometry -----------------------------------------------------------------------------------------
    def pull_dir(self, env: Any) -> np.ndarray:
        """Horizontal world unit vector (3-D, z = 0) the drawer moves in as it opens."""
        js = joint_state(env, self.joint)
        u = self.sign * js.axis
        u = u[:2] / (np.linalg.norm(u[:2]) + 1e-12)
        return np.array([*u, 0.0])

    def _handle(self, env: Any) -> Box:
        u = self.pull_dir(env)
        boxes = body_boxes(env, joint_state(env, self.joint).body)
        return max(boxes, key=lambda b: float(b.center @ u))

    def _grasp_point(self, env: Any) -> np.ndarray:
        u = self.pull_dir(env)
        h = self._handle(env)
        along = np.array([-u[1], u[0], 0.0])
        # the pads' centres sit PAD_BACK behind the grip site (towards the hand)
        return h.center + along * self.p.grasp_shift - u * (self.p.grasp_depth + PAD_BACK)

    # -- phases -------------------------------------------------------------------------------------------
    def _plan_grasp(self, env: Any) -> None:
        self.stage = "grasp"
        u = self.pull_dir(env)
        grasp = self._grasp_point(env)
        quat = _horizontal_quat(u[:2])
        if self.retries % 2 == 1:
            # the symmetric gripper's other grasp of the bar, the hand half turned over about the way it points:
            # the arm bends the other way (after a push from above, the first may not reach the handle)
            quat = motion.quat_mul(np.array([*(-u), 0.0]), quat)
        pre = grasp + u * self.p.standoff
        pos, _ = eef_pose(env)
        s = self.p.speed
        plan = []
        if self.retries > 0:  # back off from the fixture before turning again
            plan.append(Waypoint("back_off", pos + u * 0.06, quat, motion.GRIP_OPEN, s, tol=0.02, timeout=30))
        plan += [
            Waypoint(
                "pre_grasp", pre, quat, motion.GRIP_OPEN, s, tol=0.015, rot_tol=0.1, timeout=PRE_GRASP_STEPS
            ),
            # the horizontal hand sags a few mm under the OSC's steady-state error: the fingers span 8 cm
            Waypoint("reach", grasp, quat, motion.GRIP_OPEN, 0.6 * s, tol=0.012, rot_tol=0.1, timeout=45),
            Waypoint("settle", grasp, quat, motion.GRIP_OPEN, 0.3, tol=0.01, rot_tol=0.1, hold=4, timeout=12),
            Waypoint("close", grasp, quat, motion.GRIP_CLOSE, 0.5, tol=0.02, hold=10, timeout=15),
        ]
        self.quat = quat
        self.follower = WaypointFollower(plan)

    def _start_motion(self, env: Any) -> None:
        self.stage = "pull"
        self.pull_steps = 0
        self.best_q = self.sign * joint_state(env, self.joint).qpos
        self.still = 0
        self.offset = eef_pose(env)[0] - self._handle(env).center  # hand relative to the handle at grasp

    def _motion_action(self, env: Any) -> np.ndarray:
        if self.is_open(env):  # LIBERO's predicate normally ended the episode before: hold
            pos, quat = eef_pose(env)
            return motion.servo_action(pos, quat, pos, self.quat, motion.GRIP_CLOSE)
        self.pull_steps += 1
        pos, quat = eef_pose(env)
        u = self.pull_dir(env)
        held_at = self._handle(env).center + self.offset
        slipped = np.linalg.norm(pos - held_at) > 0.03 or not _gripper_closed_on_something(env)
        q = self.sign * joint_state(env, self.joint).qpos
        self.still = 0 if q > self.best_q + STUCK_MOVE else self.still + 1
        self.best_q = max(self.best_q, q) if self.still == 0 else self.best_q
        if slipped or self.pull_steps > 120 or self.still > STUCK_STEPS:
            self._retry(env)
            if self.failed:
                return motion.servo_action(pos, quat, pos, quat, motion.GRIP_OPEN)
            return self.follower.step(env)
        target = held_at + u * self.p.pull_lead
        return motion.servo_action(pos, quat, target, self.quat, motion.GRIP_CLOSE, self.p.speed)


@dataclass(frozen=True)
class DrawerPushParams:
    speed: float
    hover: float  # above the handle while coming down in front of it, metres
    standoff: float  # in front of the handle's face while coming down, metres
    shift: float  # along the handle bar, metres
    lead: float  # how far past the hand the push servo aims, metres

    @staticmethod
    def sample(rng: np.random.Generator) -> DrawerPushParams:
        return DrawerPushParams(
            speed=float(rng.uniform(0.6, 0.9)),
            hover=float(rng.uniform(0.05, 0.08)),
            standoff=float(rng.uniform(0.025, 0.04)),
            shift=float(rng.uniform(-0.015, 0.015)),
            lead=float(rng.uniform(0.025, 0.035)),
        )


CLOSED_TIP = 0.009  # the closed finger tips ahead of the grip site along the way the hand points, metres
FINGER_HALF = 0.012  # the closed fingers' half thickness along the push, with a margin, metres
TILT = 0.5  # rad the pushing hand leans from pointing down towards the push: the forearm stays high


class DrawerCloseExpert(GraspThenMove):
    """Push a drawer shut: the closed gripper, pointing down, comes down in front of the handle (the drawer
    body's box standing out furthest along the opening direction) with the finger tips at the handle's height,
    and pushes it along the slide joint until ``close_margin`` past LIBERO's "closed" threshold
    (``default_close_ranges``: a cabinet's drawer counts as closed only past ``qpos`` 0, its shut end, within the
    joint's 1 cm of play beyond it). Pointing down, the hand stays above a low bottom drawer's handle, which a
    horizontal hand cannot reach down to; and it ends as the next pick from above starts. A hand that lost the
    handle (above it, or the drawer not moving) goes back and comes down again (``max_retries``)."""

    def __init__(
        self, fixture: str, joint: str, seed: int, close_margin: float = 0.003, max_retries: int = 2
    ) -> None:
        super().__init__(seed)
        self.fixture = fixture
        self.joint = joint
        self.close_margin = close_margin
        self.max_retries = max_retries
        self.p = DrawerPushParams.sample(self.rng)
        self.geometry = DrawerOpenExpert(fixture, joint, seed)  # the handle and the opening direction

    @property
    def params(self) -> dict[str, Any]:
        return {"expert": "drawer_close", "fixture": self.fixture, "joint": self.joint, **asdict(self.p)}

    def reset(self, env: Any) -> None:
        self.failed = False
        self.retries = 0
        ranges = articulation_ranges(env, self.fixture)
        self.geometry.reset(env)
        sign = self.geometry.sign  # qpos direction that opens
        closed = ranges["default_close_ranges"]
        threshold = max(closed) if sign > 0 else min(closed)
        self.closed_q = threshold - sign * self.close_margin
        self.wrist_yaw = _yaw_of(eef_pose(env)[1])
        self._plan_grasp(env)

    def is_closed(self, env: Any) -> bool:
        return self.geometry.sign * (joint_state(env, self.joint).qpos - self.closed_q) <= 0

    def _pointing(self, push: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hand orientation and the unit direction it points in: down, tilted ``TILT`` towards the push, the
        fingers closing along the bar, the wrist turned the short way from ``wrist_yaw`` (the gripper is
        symmetric: after another skill the wrist may sit half a turn from LIBERO's reset, near its limit)."""
        axis = np.cross(push, [0.0, 0.0, 1.0])
        axis /= np.linalg.norm(axis)
        tilt = np.array([*(axis * math.sin(TILT / 2)), math.cos(TILT / 2)])
        yaw = motion.yaw_for_axis(axis[:2])
        yaw = min((yaw, yaw + math.pi, yaw - math.pi), key=lambda y: abs(_wrap(y - self.wrist_yaw)))
        quat = motion.quat_mul(tilt, motion.down_quat(yaw))
        return quat, np.array([*(push[:2] * math.sin(TILT)), -math.cos(TILT)])

    def _contact(self, env: Any) -> tuple[np.ndarray, np.ndarray]:
        """Grip-site point with the closed finger tips on the handle's front face at the bar's height, and the
        unit push direction."""
        u = self.geometry.pull_dir(env)
        h = self.geometry._handle(env)
        along = np.array([-u[1], u[0], 0.0])
        face = h.center + u * (float(np.abs(u) @ h.world_half) + FINGER_HALF) + along * self.p.shift
        _, pointing = self._pointing(-u)
        return face - pointing * CLOSED_TIP, -u

    def _plan_grasp(self, env: Any) -> None:
        self.stage = "grasp"
        contact, push = self._contact(env)
        quat, _ = self._pointing(push)
        front = contact - push * self.p.standoff
        above = front + np.array([0.0, 0.0, self.p.hover])
        pos, _ = eef_pose(env)
        s = self.p.speed
        grip = motion.GRIP_CLOSE
        plan = []
        if pos[2] < above[2] - 0.02:
            plan.append(Waypoint("rise", np.array([*pos[:2], above[2]]), quat, grip, s, tol=0.03, timeout=40))
        plan += [
            Waypoint("above", above, quat, grip, s, tol=0.015, rot_tol=0.1, timeout=100),
            Waypoint("down", front, quat, grip, 0.5 * s, tol=0.008, rot_tol=0.1, timeout=50),
        ]
        self.quat = quat
        self.follower = WaypointFollower(plan)

    def _start_motion(self, env: Any) -> None:
        self.stage = "push"
        self.push_steps = 0
        self.best_q = joint_state(env, self.joint).qpos
        self.still = 0

    def _motion_action(self, env: Any) -> np.ndarray:
        pos, quat = eef_pose(env)
        if self.is_closed(env):  # LIBERO's predicate normally ended the episode before: hold
            return motion.servo_action(pos, quat, pos, self.quat, motion.GRIP_CLOSE)
        contact, push = self._contact(env)
        q = joint_state(env, self.joint).qpos
        moved = self.geometry.sign * (self.best_q - q) > 0.002
        self.best_q = q if moved else self.best_q
        self.still = 0 if moved else self.still + 1
        self.push_steps += 1
        if self.still > 25 or self.push_steps > 150 or pos[2] > contact[2] + 0.03:
            self._retry(env)
            if self.failed:
                return motion.servo_action(pos, quat, pos, quat, motion.GRIP_OPEN)
            return self.follower.step(env)
        target = np.array([*(pos[:2] + push[:2] * self.p.lead), contact[2]])
        return motion.servo_action(pos, quat, target, self.quat, motion.GRIP_CLOSE, self.p.speed)


# -- door ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DoorPushParams:
    speed: float
    hover: float  # above the door's top while coming down beside it, metres
    radius: float  # where along the door (fraction of its width from the hinge) the fingers push
    depth: float  # the finger tips below the door's top edge, metres
    lead: float  # radians the push servo aims ahead of the door's angle

    @staticmethod
    def sample(rng: np.random.Generator) -> DoorPushParams:
        return DoorPushParams(
            speed=float(rng.uniform(0.6, 0.9)),
            hover=float(rng.uniform(0.04, 0.07)),
            radius=float(rng.uniform(0.6, 0.72)),
            depth=float(rng.uniform(0.02, 0.03)),
            lead=float(rng.uniform(0.12, 0.18)),
        )


class DoorCloseExpert(GraspThenMove):
    """Push a hinged door shut (the microwave's): the closed gripper, pointing down, comes down beside the door's
    outer face near its top edge, ``radius`` of the way from the hinge to the free edge (short of the handle,
    which stands out from the outer face there), and pushes it round the hinge, aiming ``lead`` ahead of the
    door's measured angle, until ``close_margin`` past LIBERO's "closed" threshold (``default_close_ranges``).
    The door is its hinge body's largest collision box; the outer face is the one the closing motion pushes
    on. A hand that loses the door (off the pushed point by 4 cm) comes down again (``max_retries``)."""

    def __init__(
        self, fixture: str, joint: str, seed: int, close_margin: float = 0.0025, max_retries: int = 2
    ) -> None:
        super().__init__(seed)
        self.fixture = fixture
        self.joint = joint
        self.close_margin = close_margin
        self.max_retries = max_retries
        self.p = DoorPushParams.sample(self.rng)

    @property
    def params(self) -> dict[str, Any]:
        return {"expert": "door_close", "fixture": self.fixture, "joint": self.joint, **asdict(self.p)}

    def reset(self, env: Any) -> None:
        self.failed = False
        self.retries = 0
        self.sign, self.closed_q = joint_target(
            env, self.fixture, self.joint, "default_close_ranges", self.close_margin
        )
        self._plan_grasp(env)

    def is_closed(self, env: Any) -> bool:
        return self.sign * (joint_state(env, self.joint).qpos - self.closed_q) >= 0

    def _door(self, env: Any, lead: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """The grip-site point pushing the door (turned ``lead`` rad further shut) and the unit push direction."""
        js = joint_state(env, self.joint)
        panel = max(body_boxes(env, js.body), key=lambda b: float(np.prod(b.half)))
        radial = panel.center[:2] - js.anchor[:2]
        width = 2 * float(np.linalg.norm(radial))
        spin = self.sign * (1.0 if js.axis[2] >= 0 else -1.0)  # world yaw of a closing turn
        c, s = math.cos(spin * lead), math.sin(spin * lead)
        radial = np.array([c * radial[0] - s * radial[1], s * radial[0] + c * radial[1]])
        a = radial / (np.linalg.norm(radial) + 1e-12)
        t = spin * np.array([-a[1], a[0]])  # where the door's points move as it closes
        thick = float(np.abs(panel.rot.T @ np.array([*t, 0.0])) @ panel.half)  # half, along the push
        xy = js.anchor[:2] + a * width * self.p.radius - t * (thick + FINGER_HALF)
        top = float(panel.center[2] + panel.world_half[2])
        return np.array([*xy, top - self.p.depth + CLOSED_TIP]), np.array([*t, 0.0])

    def _plan_grasp(self, env: Any) -> None:
        self.stage = "grasp"
        contact, push = self._door(env)
        quat = motion.down_quat(motion.yaw_for_axis(push[:2]))  # kept while the door turns
        above = contact + np.array([0.0, 0.0, self.p.depth + self.p.hover])
        pos, _ = eef_pose(env)
        s = self.p.speed
        grip = motion.GRIP_CLOSE
        plan = []
        if pos[2] < above[2] - 0.02:
            plan.append(Waypoint("rise", np.array([*pos[:2], above[2]]), quat, grip, s, tol=0.03, timeout=40))
        plan += [
            Waypoint("above", above, quat, grip, s, tol=0.015, timeout=100),
            Waypoint("down", contact, quat, grip, 0.5 * s, tol=0.01, timeout=50),
        ]
        self.quat = quat
        self.follower = WaypointFollower(plan)

    def _start_motion(self, env: Any) -> None:
        self.stage = "push"
        self.push_steps = 0

    def _motion_action(self, env: Any) -> np.ndarray:
        pos, quat = eef_pose(env)
        if self.is_closed(env):  # LIBERO's predicate normally ended the episode before: hold
            return motion.servo_action(pos, quat, pos, self.quat, motion.GRIP_CLOSE)
        self.push_steps += 1
        contact, _ = self._door(env)
        if np.linalg.norm(pos[:2] - contact[:2]) > 0.04 or self.push_steps > 200:
            self._retry(env)
            if self.failed:
                return motion.servo_action(pos, quat, pos, quat, motion.GRIP_OPEN)
            return self.follower.step(env)
        target, _ = self._door(env, self.p.lead)
        return motion.servo_action(pos, quat, target, self.quat, motion.GRIP_CLOSE, self.p.speed)


@dataclass(frozen=True)
class DoorOpenParams:
    speed: float
    hover: float  # above the handle's top while coming down onto it, metres
    depth: float  # the grasp below the handle's top, metres
    lead: float  # radians the pull leads the door's measured angle by
    margin: float  # radians past LIBERO's "open" threshold

    @staticmethod
    def sample(rng: np.random.Generator) -> DoorOpenParams:
        return DoorOpenParams(
            speed=float(rng.uniform(0.6, 0.9)),
            hover=float(rng.uniform(0.05, 0.08)),
            depth=float(rng.uniform(0.02, 0.03)),
            lead=float(rng.uniform(0.12, 0.18)),
            margin=float(rng.uniform(0.08, 0.15)),
        )


class DoorOpenExpert(GraspThenMove):
    """Pull a hinged door open by its handle (the microwave's): the gripper, pointing down, closes round the top
    of the handle's vertical bar (fingers closing along the door, either side of the bar and of the bar's top
    arm to the door) and swings the hand round the hinge, leading the door's measured angle by ``lead`` and
    turning the wrist with the door, until ``margin`` past LIBERO's "open" threshold (``default_open_ranges``).
    The handle is the door body's vertical capsule; a grip that slips (the hand 3 cm off the handle's arc, or
    an empty gripper) grasps again (``max_retries``)."""

    def __init__(self, fixture: str, joint: str, seed: int, max_retries: int = 2) -> None:
        super().__init__(seed)
        self.fixture = fixture
        self.joint = joint
        self.max_retries = max_retries
        self.p = DoorOpenParams.sample(self.rng)

    @property
    def params(self) -> dict[str, Any]:
        return {"expert": "door_open", "fixture": self.fixture, "joint": self.joint, **asdict(self.p)}

    def reset(self, env: Any) -> None:
        self.failed = False
        self.retries = 0
        self.sign, self.target_q = joint_target(
            env, self.fixture, self.joint, "default_open_ranges", self.p.margin
        )
        self._plan_grasp(env)

    def is_open(self, env: Any) -> bool:
        return self.sign * (joint_state(env, self.joint).qpos - self.target_q) >= 0

    def _handle(self, env: Any) -> tuple[np.ndarray, float]:
        """Centre of the handle's vertical bar and the height of its top."""
        import mujoco

        model, data = _model_data(env)
        body = joint_state(env, self.joint).body
        bars = [
            g
            for g in range(model.ngeom)
            if int(model.geom_bodyid[g]) == body
            and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
            and (model.geom_contype[g] or model.geom_conaffinity[g])
            and abs(data.geom_xmat[g].reshape(3, 3)[2, 2]) > 0.9
        ]
        if not bars:
            raise KeyError(f"{self.fixture}: no vertical handle bar on the door")
        g = bars[0]
        centre = data.geom_xpos[g].copy()
        return centre, float(centre[2] + model.geom_size[g][1] + model.geom_size[g][0])

    def _plan_grasp(self, env: Any) -> None:
        self.stage = "grasp"
        js = joint_state(env, self.joint)
        centre, top = self._handle(env)
        radial = centre[:2] - js.anchor[:2]
        self.spin = self.sign * (1.0 if js.axis[2] >= 0 else -1.0)  # world yaw of an opening turn
        turn = self.spin * abs(self.target_q - js.qpos)
        yaw = motion.yaw_for_axis(radial)  # fingers either side of the bar along the door
        yaw = min((yaw, yaw + math.pi, yaw - math.pi), key=lambda y: max(abs(y), abs(y + turn)))
        quat = motion.down_quat(yaw)
        grasp = np.array([*centre[:2], top - self.p.depth])
        above = grasp + np.array([0.0, 0.0, self.p.depth + self.p.hover])
        pos, _ = eef_pose(env)
        s = self.p.speed
        plan = []
        if pos[2] < above[2] - 0.02:
            plan.append(Waypoint("rise", np.array([*pos[:2], above[2]]), quat, motion.GRIP_OPEN, s, tol=0.03))
        plan += [
            Waypoint("above", above, quat, motion.GRIP_OPEN, s, tol=0.01, timeout=100),
            Waypoint("descend", grasp, quat, motion.GRIP_OPEN, 0.5 * s, tol=0.006, timeout=60),
            Waypoint("close", grasp, quat, motion.GRIP_CLOSE, 0.5, tol=0.02, hold=10, timeout=15),
        ]
        self.yaw0 = yaw
        self.follower = WaypointFollower(plan)

    def _start_motion(self, env: Any) -> None:
        self.stage = "swing"
        self.swing_steps = 0
        js = joint_state(env, self.joint)
        self.q0 = js.qpos
        self.grip_rel = eef_pose(env)[0] - js.anchor

    def _motion_action(self, env: Any) -> np.ndarray:
        js = joint_state(env, self.joint)
        pos, quat = eef_pose(env)
        if self.is_open(env):  # LIBERO's predicate normally ended the episode before: hold
            return motion.servo_action(pos, quat, pos, quat, motion.GRIP_CLOSE)
        self.swing_steps += 1
        turned = (1.0 if js.axis[2] >= 0 else -1.0) * (js.qpos - self.q0)  # world yaw since the grasp
        rel = self.grip_rel
        c, s = math.cos(turned), math.sin(turned)
        on_arc = js.anchor + np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], rel[2]])
        lost = np.linalg.norm(pos - on_arc) > 0.03 or not _gripper_closed_on_something(env)
        if lost or self.swing_steps > 200:
            self._retry(env)
            if self.failed:
                return motion.servo_action(pos, quat, pos, quat, motion.GRIP_OPEN)
            return self.follower.step(env)
        angle = turned + self.spin * self.p.lead
        c, s = math.cos(angle), math.sin(angle)
        target = js.anchor + np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], rel[2]])
        target_quat = motion.down_quat(self.yaw0 + angle)
        return motion.servo_action(pos, quat, target, target_quat, motion.GRIP_CLOSE, self.p.speed)


# -- knob ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KnobParams:
    speed: float
    hover: float
    grasp_depth: float  # below the fin's top, metres
    grasp_shift: float  # along the fin from the hinge axis, metres
    twist_margin: float  # radians past LIBERO's "turned on" threshold
    twist_lead: float  # radians the wrist leads the knob by while twisting

    @staticmethod
    def sample(rng: np.random.Generator) -> KnobParams:
        return KnobParams(
            speed=float(rng.uniform(0.6, 1.0)),
            hover=float(rng.uniform(0.05, 0.09)),
            grasp_depth=float(rng.uniform(0.012, 0.02)),
            grasp_shift=float(rng.uniform(-0.006, 0.006)),
            twist_margin=float(rng.uniform(0.15, 0.3)),
            twist_lead=float(rng.uniform(0.25, 0.35)),
        )


class KnobTurnExpert(GraspThenMove):
    """Grip a stove knob's fin from above (fingers closing across the fin, at the hinge axis) and twist the
    wrist about the hinge until the joint is ``twist_margin`` past LIBERO's "turned on" threshold (``turn_off``:
    back into its "turned off" range, ``default_turnoff_ranges``).

    The fin is the knob's tallest collision box; the wrist leads the knob's measured angle by ``twist_lead``,
    so the twist follows the knob. A grip that slips (wrist and knob angles drift apart) is retried.
    """

    def __init__(
        self, fixture: str, joint: str, seed: int, max_retries: int = 2, turn_off: bool = False
    ) -> None:
        super().__init__(seed)
        self.fixture = fixture
        self.joint = joint
        self.max_retries = max_retries
        self.turn_off = turn_off
        self.p = KnobParams.sample(self.rng)

    @property
    def params(self) -> dict[str, Any]:
        kind = "knob_turn_off" if self.turn_off else "knob_turn"
        return {"expert": kind, "fixture": self.fixture, "joint": self.joint, **asdict(self.p)}

    def reset(self, env: Any) -> None:
        self.failed = False
        self.retries = 0
        ranges = articulation_ranges(env, self.fixture)
        on, off = ranges["default_turnon_ranges"], ranges["default_turnoff_ranges"]
        goal, other = (off, on) if self.turn_off else (on, off)
        self.sign = 1.0 if np.mean(goal) > np.mean(other) else -1.0  # qpos direction towards the goal range
        threshold = min(goal) if self.sign > 0 else max(goal)
        # the off range is the hinge's last 5 mrad before its stop: aim inside it rather than past the stop
        margin = min(self.p.twist_margin, 0.5 * (max(goal) - min(goal)))
        self.target_q = threshold + self.sign * margin
        self._plan_grasp(env)

    def _fin(self, env: Any) -> Box:
        boxes = body_boxes(env, joint_state(env, self.joint).body)
        return max(boxes, key=lambda b: float(b.center[2] + b.world_half[2]))

    def _plan_grasp(self, env: Any) -> None:
        self.stage = "grasp"
        js = joint_state(env, self.joint)
        fin = self._fin(env)
        axis = fin.longest_horizontal_axis()
        # the point of the fin's centre line nearest the hinge axis, shifted along the fin
        rel = js.anchor[:2] - fin.center[:2]
        xy = fin.center[:2] + axis * (float(rel @ axis) + self.p.grasp_shift)
        top = float(fin.center[2] + fin.world_half[2])
        yaw = motion.yaw_for_axis(np.array([-axis[1], axis[0]]))  # fingers close across the fin
        # the gripper is symmetric: a long twist (a stove turned off from 1.9 rad) starts half a turn round
        # where it would otherwise end past the wrist's range
        turn = (1.0 if js.axis[2] >= 0 else -1.0) * (self.target_q - js.qpos)
        if abs(yaw + turn) > WRIST_REACH:
            yaw = min((yaw, yaw + math.pi, yaw - math.pi), key=lambda y: max(abs(y), abs(y + turn)))
        quat = motion.down_quat(yaw)
        grasp = np.array([*xy, top - self.p.grasp_depth])
        hover = np.array([*xy, top + self.p.hover])
        pos, _ = eef_pose(env)
        s = self.p.speed
        plan = []
        if pos[2] < hover[2] - 0.02:
            plan.append(Waypoint("rise", np.array([*pos[:2], hover[2]]), quat, motion.GRIP_OPEN, s, tol=0.03))
        plan += [
            Waypoint("approach", hover, quat, motion.GRIP_OPEN, s, tol=0.01, timeout=100),
            Waypoint("descend", grasp, quat, motion.GRIP_OPEN, 0.5 * s, tol=0.006, timeout=60),
            Waypoint("close", grasp, quat, motion.GRIP_CLOSE, 0.5, tol=0.02, hold=10, timeout=15),
        ]
        self.follower = WaypointFollower(plan)
        self.yaw0 = yaw

    def _start_motion(self, env: Any) -> None:
        self.stage = "twist"
        self.twist_steps = 0
        js = joint_state(env, self.joint)
        # steps before a twist counts as stuck: 100, and 50 more per radian still to turn
        self.twist_limit = 100 + 50 * abs(self.target_q - js.qpos)
        self.q0 = js.qpos
        self.spin = 1.0 if js.axis[2] >= 0 else -1.0  # world yaw per unit of qpos
        self.grip_rel = eef_pose(env)[0] - js.anchor  # hand relative to the hinge at grasp

    def _motion_action(self, env: Any) -> np.ndarray:
        js = joint_state(env, self.joint)
        pos, quat = eef_pose(env)
        turned = self.spin * (js.qpos - self.q0)  # knob rotation about world +z since the grasp
        wrist = _yaw_of(quat) - self.yaw0
        self.twist_steps += 1
        lost = abs(_wrap(wrist - turned)) > 0.45 or not _gripper_closed_on_something(env)
        if (lost or self.twist_steps > self.twist_limit) and self.sign * (js.qpos - self.target_q) < 0:
            self._retry(env)
            if self.failed:
                return motion.servo_action(pos, quat, pos, quat, motion.GRIP_OPEN)
            return self.follower.step(env)
        remaining = self.sign * (self.target_q - js.qpos)
        lead = self.spin * self.sign * min(self.p.twist_lead, max(remaining, 0.0) + 0.05)
        angle = turned + lead
        c, s = math.cos(angle), math.sin(angle)
        rel = self.grip_rel
        target = js.anchor + np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1], rel[2]])
        target_quat = motion.down_quat(self.yaw0 + angle)
        return motion.servo_action(pos, quat, target, target_quat, motion.GRIP_CLOSE, self.p.speed)


def _yaw_of(quat: np.ndarray) -> float:
    rel = motion.quat_mul(quat, motion.quat_conj(motion.DOWN_QUAT))
    return 2.0 * math.atan2(rel[2], rel[3])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
