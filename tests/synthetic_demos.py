"""Small LIBERO-layout demo files of random values, for encode tests that need no simulator."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np


def write_demo_file(
    path: Path, demos: int, seed: int, steps: int, bad: tuple[str, int, float] | None = None
) -> Path:
    """``demos`` demos of ``steps`` steps; ``bad`` = (dataset, demo index, value) puts ``value`` at step 1,
    column 0 of that dataset."""
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": f"do {path.stem}"})
        data.attrs["env_args"] = json.dumps({"env_name": "Libero_Floor_Manipulation", "env_kwargs": {}})
        data.attrs["bddl_file_name"] = f"{path.stem}.bddl"
        for i in range(demos):
            arrays = {
                "actions": rng.uniform(-1, 1, (steps, 7)),
                "states": rng.normal(size=(steps, 10)),
                "robot_states": rng.normal(size=(steps, 9)),
                "obs/joint_states": rng.normal(size=(steps, 7)),
                "obs/gripper_states": rng.normal(size=(steps, 2)),
                "obs/ee_states": rng.normal(size=(steps, 6)),
                "obs/ee_pos": rng.normal(size=(steps, 3)),
                "obs/ee_ori": rng.normal(size=(steps, 3)),
            }
            if bad is not None and bad[1] == i:
                arrays[bad[0]][1, 0] = bad[2]
            g = data.create_group(f"demo_{i}")
            for key, value in arrays.items():
                g[key] = value
            marks = np.zeros(steps, dtype=np.uint8)
            marks[-1] = 1
            g["rewards"] = g["dones"] = marks
            for cam in ("agentview_rgb", "eye_in_hand_rgb"):
                g[f"obs/{cam}"] = rng.integers(0, 255, (steps, 128, 128, 3), dtype=np.uint8)
            g.attrs["num_samples"] = steps
        data.attrs["num_demos"] = demos
        data.attrs["total"] = demos * steps
    return path


def write_demo_dir(root: Path, tasks: tuple[str, ...], demos: int, steps: int) -> Path:
    """A data directory, ``root/libero_object/<task>_demo.hdf5`` for each task (seeds 0, 1, ...)."""
    for seed, task in enumerate(tasks):
        write_demo_file(root / "libero_object" / f"{task}_demo.hdf5", demos, seed, steps)
    return root
