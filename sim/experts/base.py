"""The scripted-expert interface and a small phase machine they share."""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import numpy as np

from featurestore.errors import InputError
from sim.experts import motion
from sim.experts.scene import eef_pose


class UnsupportedTaskError(InputError):
    """No reliable scripted expert exists for the requested task."""


class Expert(abc.ABC):
    """Closed-loop scripted policy using privileged sim state.

    Call ``reset(env)`` after each ``env.reset(...)``, then ``act(env)`` once per step. ``params`` holds the
    seeded perturbations drawn at construction (recorded with every demo). ``failed`` turns true when the
    expert gives up (e.g. lost its grasp too often); the caller then ends the episode.
    """

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.failed = False

    @property
    @abc.abstractmethod
    def params(self) -> dict[str, Any]: ...

    @abc.abstractmethod
    def reset(self, env: Any) -> None: ...

    @abc.abstractmethod
    def act(self, env: Any) -> np.ndarray: ...


@dataclass
class Waypoint:
    """Servo target of one phase: done when within ``tol`` metres and ``rot_tol`` rad, or after ``timeout`` steps
    (``hold`` steps at least)."""

    name: str
    pos: np.ndarray
    quat: np.ndarray
    grip: float
    speed: float = 1.0
    tol: float = 0.01
    rot_tol: float = 0.08
    hold: int = 0
    timeout: int = 80


class WaypointFollower:
    """Runs a waypoint list; ``step(env)`` returns the action and advances on convergence or timeout."""

    def __init__(self, waypoints: list[Waypoint]) -> None:
        self.waypoints = waypoints
        self.index = 0
        self.count = 0

    @property
    def done(self) -> bool:
        return self.index >= len(self.waypoints)

    @property
    def current(self) -> Waypoint | None:
        return None if self.done else self.waypoints[self.index]

    def step(self, env: Any) -> np.ndarray:
        pos, quat = eef_pose(env)
        wp = self.waypoints[min(self.index, len(self.waypoints) - 1)]
        action = motion.servo_action(pos, quat, wp.pos, wp.quat, wp.grip, wp.speed)
        if not self.done:
            self.count += 1
            reached = (
                np.linalg.norm(wp.pos - pos) < wp.tol
                and np.linalg.norm(motion.rotation_error(quat, wp.quat)) < wp.rot_tol
            )
            if (reached and self.count >= wp.hold) or self.count >= wp.timeout:
                self.index += 1
                self.count = 0
        return action
