"""Robosuite's env step for LIBERO's arm (one Panda, ``OSC_POSE``), with each physics substep made cheaper.

robosuite 1.4 runs each of an env step's physics substeps as ``mj_forward`` (the env), ``mj_forward`` again
(the controller's update), the operational-space torques in ~100 small Python and numpy calls, then
``mj_step``, whose own forward pass is a third. Here a substep is ``mj_step1`` (the position and velocity
stages: everything the controller reads), the same torques from the same arrays with robosuite's own
kernels, then ``mj_step2`` (actuation, acceleration, integration). With the Euler integrator ``mj_step1`` +
``mj_step2`` is ``mj_step``, and a forward pass changes no state, so the states are robosuite's bit for bit
(``tests/test_osc_step.py``). The first substep of an env step still runs robosuite's ``robot.control``: it
sets the goal from the action and fills the robot's history buffers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ArmIndices:
    """Model indices and constants the torques read, looked up once per sim (robosuite looks them up by
    name every substep)."""

    site: int
    qpos: np.ndarray
    qvel: np.ndarray
    arm_actuators: np.ndarray
    torque_low: np.ndarray
    torque_high: np.ndarray
    gripper_actuators: np.ndarray
    gripper_bias: np.ndarray
    gripper_weight: np.ndarray

    @staticmethod
    def of(robot: Any) -> ArmIndices:
        model = robot.sim.model
        qvel = np.asarray(robot.controller.qvel_index)
        gripper = np.asarray([model.actuator_name2id(a) for a in robot.gripper.actuators])
        ctrl_range = model.actuator_ctrlrange[gripper]
        low, high = robot.torque_limits
        return ArmIndices(
            site=model.site_name2id(robot.controller.eef_name),
            qpos=np.asarray(robot.controller.qpos_index),
            qvel=qvel,
            arm_actuators=np.asarray(robot._ref_joint_actuator_indexes),
            torque_low=np.array(low),
            torque_high=np.array(high),
            gripper_actuators=gripper,
            # robosuite's grip_action rescaling, same expressions
            gripper_bias=0.5 * (ctrl_range[:, 1] + ctrl_range[:, 0]),
            gripper_weight=0.5 * (ctrl_range[:, 1] - ctrl_range[:, 0]),
        )


def supported(env: Any) -> str | None:
    """Why ``OscStepper`` cannot step robosuite env ``env`` (None: it can)."""
    from robosuite.controllers.osc import OperationalSpaceController

    if env.sim.model.opt.integrator != 0:  # mjINT_EULER: mj_step1 + mj_step2 == mj_step only there
        return f"integrator {env.sim.model.opt.integrator} is not Euler"
    if len(env.robots) != 1:
        return f"{len(env.robots)} robots"
    robot = env.robots[0]
    c = robot.controller
    if type(c) is not OperationalSpaceController:
        return f"controller {type(c).__name__}"
    settings = (
        c.use_ori,
        c.use_delta,
        c.impedance_mode,
        c.uncoupling,
        c.interpolator_pos,
        c.interpolator_ori,
    )
    if settings != (True, True, "fixed", True, None, None):
        return (
            f"OSC settings {settings} (supported: pose, delta, fixed impedance, uncoupled, no interpolator)"
        )
    if not robot.has_gripper or robot.gripper.dof != 1:
        return "not a one-dof gripper"
    return None


class OscStepper:
    """Steps one robosuite env as ``env.step`` does (same states, observations, reward, info), cheaper."""

    def __init__(self, env: Any) -> None:
        import mujoco
        from robosuite.utils import control_utils

        reason = supported(env)
        if reason is not None:
            raise ValueError(f"OscStepper: {reason}")
        self.env = env
        self.sim = env.sim
        self.substeps = int(env.control_timestep / env.model_timestep)  # robosuite's loop count
        self.index = ArmIndices.of(env.robots[0])
        self._model, self._data = env.sim.model._model, env.sim.data._data
        nv = self._model.nv
        self._jacp, self._jacr, self._full_mass = np.zeros((3, nv)), np.zeros((3, nv)), np.zeros((nv, nv))
        self._mujoco = mujoco
        self._kernels = control_utils  # robosuite's own OSC functions (numba-compiled where it jits them)

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        """robosuite's ``MujocoEnv.step(action)``: (observations, reward, done, info)."""
        env, model, data, mj = self.env, self._model, self._data, self._mujoco
        if env.done:
            raise ValueError("executing action in terminated episode")
        env.timestep += 1
        robot = env.robots[0]
        for i in range(self.substeps):
            mj.mj_step1(model, data)
            if i == 0:
                env._pre_action(action, policy_step=True)  # robosuite's control: goal, history buffers
            else:
                self._control(robot, action)
            mj.mj_step2(model, data)
            env._update_observables()
        env.cur_time += env.control_timestep
        reward, done, info = env._post_action(action)
        return env._get_observations(), reward, done, info

    def _control(self, robot: Any, action: np.ndarray) -> None:
        """``robot.control(action, policy_step=False)`` after ``mj_step1``: torques and gripper command."""
        idx, data = self.index, self._data
        torques = self.torques(robot.controller)
        robot.torques = np.clip(torques, idx.torque_low, idx.torque_high)
        gripper = robot.gripper.format_action(action[6:])  # integrates the gripper's command, as robosuite
        data.ctrl[idx.gripper_actuators] = idx.gripper_bias + idx.gripper_weight * gripper
        data.ctrl[idx.arm_actuators] = robot.torques

    def torques(self, controller: Any) -> np.ndarray:
        """The OSC torques of ``controller.update()`` + ``run_controller()``, from the current position and
        velocity stages (no forward pass); the same expressions on the same arrays as robosuite's."""
        idx, data, c, k = self.index, self._data, controller, self._kernels
        ee_pos = data.site_xpos[idx.site]
        ee_ori_mat = np.array(data.site_xmat[idx.site].reshape([3, 3]))
        jacp, jacr = self._jacp, self._jacr
        self._mujoco.mj_jacSite(self._model, data, jacp, jacr, idx.site)
        ee_pos_vel, ee_ori_vel = np.dot(jacp, data.qvel), np.dot(jacr, data.qvel)
        j_pos, j_ori = jacp[:, idx.qvel], jacr[:, idx.qvel]
        j_full = np.vstack([j_pos, j_ori])
        self._mujoco.mj_fullM(self._model, data, self._full_mass)
        mass = self._full_mass[idx.qvel, :][:, idx.qvel]  # robosuite's indexing: F-ordered, so its BLAS path

        ori_error = k.orientation_error(c.goal_ori, ee_ori_mat)
        force = np.multiply(c.goal_pos - ee_pos, c.kp[0:3]) + np.multiply(-ee_pos_vel, c.kd[0:3])
        torque = np.multiply(ori_error, c.kp[3:6]) + np.multiply(-ee_ori_vel, c.kd[3:6])
        _, lambda_pos, lambda_ori, nullspace = k.opspace_matrices(mass, j_full, j_pos, j_ori)
        wrench = np.concatenate([np.dot(lambda_pos, force), np.dot(lambda_ori, torque)])
        torques = np.dot(j_full.T, wrench) + data.qfrc_bias[idx.qvel]
        torques += k.nullspace_torques(
            mass, nullspace, c.initial_joint, data.qpos[idx.qpos], data.qvel[idx.qvel]
        )
        c.torques = torques
        return torques
