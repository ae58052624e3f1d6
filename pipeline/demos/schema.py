"""LIBERO's demonstration HDF5 layout (the official files' keys, shapes and dtypes), in one place.

``DIR/<suite>/<task_name>_demo.hdf5``::

    data                      attrs: problem_info (JSON: language_instruction, problem_name, domain_name),
                              bddl_file_name, env_args (JSON), env_name, macros_image_convention,
                              num_demos, total
    data/demo_<i>             attrs: num_samples, model_file (MJCF XML), init_state (flattened MuJoCo state)
        actions       (T, 7)  float64   OSC_POSE delta + gripper
        states        (T, S)  float64   flattened MuJoCo state (time, qpos, qvel) before each action
        robot_states  (T, 9)  float64   gripper qpos, eef pos, eef quat
        rewards, dones (T,)   uint8     1 at the last step only
        obs/agentview_rgb, obs/eye_in_hand_rgb (T, 128, 128, 3) uint8, as rendered (OpenGL rows: upside down)
        obs/joint_states (T, 7), gripper_states (T, 2), ee_states (T, 6), ee_pos (T, 3), ee_ori (T, 3)  float64
"""

from __future__ import annotations

from dataclasses import dataclass

DEMO_FILE_SUFFIX = "_demo.hdf5"


@dataclass(frozen=True)
class Field:
    """One per-step dataset: trailing shape (``None`` = any size) and dtype kind ('f' float, 'u' uint)."""

    path: str
    trailing: tuple[int | None, ...]
    kind: str
    required: bool = True


IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")

FIELDS: tuple[Field, ...] = (
    Field("actions", (7,), "f"),
    Field("states", (None,), "f", required=False),
    Field("robot_states", (None,), "f", required=False),
    Field("rewards", (), "u", required=False),
    Field("dones", (), "u", required=False),
    Field("obs/agentview_rgb", (None, None, 3), "u"),
    Field("obs/eye_in_hand_rgb", (None, None, 3), "u"),
    Field("obs/joint_states", (7,), "f"),
    Field("obs/gripper_states", (2,), "f"),
    Field("obs/ee_states", (6,), "f", required=False),
    Field("obs/ee_pos", (3,), "f", required=False),
    Field("obs/ee_ori", (3,), "f", required=False),
)

DATA_ATTRS_REQUIRED = ("problem_info",)
DATA_ATTRS = (
    "problem_info",
    "bddl_file_name",
    "env_args",
    "env_name",
    "macros_image_convention",
    "num_demos",
    "total",
)
DEMO_ATTRS = ("num_samples", "model_file", "init_state")


def demo_file_name(task_name: str) -> str:
    return f"{task_name}{DEMO_FILE_SUFFIX}"


def task_name_of(file_name: str) -> str:
    return file_name[: -len(DEMO_FILE_SUFFIX)] if file_name.endswith(DEMO_FILE_SUFFIX) else file_name


def demo_index(key: str) -> int:
    """Numeric index of ``demo_<i>`` (sorts demo_10 after demo_9)."""
    return int(key.split("_", 1)[1])
