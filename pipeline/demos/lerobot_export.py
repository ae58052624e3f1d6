"""LIBERO HDF5 demonstrations (generated here or official) written as a LeRobot v3.0 dataset
(``pipeline export lerobot DATA OUT``), so that code training from LeRobot datasets (LeRobot, openpi, SmolVLA)
can use them. The layout is the one ``pipeline.demos.lerobot`` reads (docs/lerobot.md, field by field):

- ``meta/info.json``, ``meta/tasks.parquet``, ``meta/episodes/chunk-000/file-000.parquet``, ``meta/stats.json``;
- per task file, one data file ``data/chunk-XXX/file-XXX.parquet`` and, per camera, one mp4
  ``videos/<feature>/chunk-XXX/file-XXX.mp4`` holding its episodes one after another;
- frames as openpi's LIBERO set holds them (the HDF5 frame rotated 180 degrees, the reader's default
  assumption), the 8-D state of that set (end-effector position, axis-angle, two finger joints) and the joint
  angles beside it, actions as float32.

Every input file is validated before anything is written, and the dataset is written beside ``OUT`` and renamed
onto it when complete.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eval.video import VideoWriter
from featurestore.errors import InputError, require
from pipeline.demos.lerobot_video import DEFAULT_GOP, VIDEO_CODECS, VideoCodec
from pipeline.demos.reader import DemoFile, DemoFormatError, find_hdf5_demo_files, open_hdf5_demo_file

log = logging.getLogger(__name__)

AGENTVIEW = "observation.images.image"
WRIST = "observation.images.wrist_image"
STATE = "observation.state"
JOINTS = "observation.states.joint_state"
ACTION = "action"
#: HDF5 observation key of each camera feature.
CAMERAS = {AGENTVIEW: "agentview_rgb", WRIST: "eye_in_hand_rgb"}
STATE_NAMES = ("x", "y", "z", "axis_angle_x", "axis_angle_y", "axis_angle_z", "finger_left", "finger_right")
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
#: The HDF5 observations the 8-D state and the joint feature are made of.
STATE_KEYS = ("ee_pos", "ee_ori", "gripper_states", "joint_states")
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    """``pipeline export lerobot``'s settings: the demo directory (``DATA/<suite>/<task>_demo.hdf5``), the
    dataset directory to create, the suites to export (empty: every suite folder of ``DATA``), the video
    codec (``VIDEO_CODECS``) and its key-frame interval in frames."""

    data: str
    out: str
    suites: tuple[str, ...] = ()
    codec: str = "h264_lossless"
    gop: int = DEFAULT_GOP

    def __post_init__(self) -> None:
        from sim.envs import SUITES

        require(self.codec in VIDEO_CODECS, "--codec", f"one of {tuple(VIDEO_CODECS)}", self.codec)
        require(self.gop >= 1, "--gop", ">= 1", self.gop)
        unknown = [s for s in self.suites if s not in SUITES]
        require(not unknown, "--suite", f"among {SUITES}", ",".join(unknown))
        if not Path(self.data).is_dir():
            raise InputError(f"DATA: no such directory {self.data}")
        if Path(self.out).exists():
            raise InputError(f"OUT: {self.out} exists; remove it or name a new directory")


@dataclasses.dataclass(frozen=True)
class TaskFile:
    """One validated demo file to export and the suite it belongs to."""

    suite: str
    demos: DemoFile


def task_files(config: ExportConfig) -> tuple[list[TaskFile], tuple[int, int]]:
    """The demo files to export, each opened and validated (every demo's datasets, shapes and lengths, the
    observations the state is made of, one frame size throughout), and that frame size (H, W); a half-written
    file left by an interrupted ``pipeline demos`` is refused by name, not skipped."""
    from sim.envs import SUITES

    data = Path(config.data)
    suites = config.suites or tuple(s for s in SUITES if (data / s).is_dir())
    if not suites:
        raise InputError(f"DATA: {data} holds no suite folder ({', '.join(SUITES)})")
    files: list[TaskFile] = []
    size: tuple[int, int] | None = None
    for suite in suites:
        partial = sorted((data / suite).glob(".*.partial"))
        if partial:
            raise DemoFormatError(
                f"{partial[0]}: half-written demo file (an interrupted `pipeline demos`: resume it, or remove "
                "the file)"
            )
        for path in find_hdf5_demo_files(data, suite).values():
            demos = open_hdf5_demo_file(path)
            size = _check_demos(demos, size)
            files.append(TaskFile(suite, demos))
    assert size is not None  # find_hdf5_demo_files and open_hdf5_demo_file refuse empty folders and files
    return files, size


def _check_demos(demos: DemoFile, size: tuple[int, int] | None) -> tuple[int, int]:
    """Every demo of ``demos`` has the observations the state is made of and camera frames of ``size`` (H, W;
    None: the first demo's); returns the size."""
    import h5py

    with h5py.File(demos.path, "r") as f:
        for key in demos.demo_keys:
            obs = f["data"][key]["obs"]
            missing = [k for k in STATE_KEYS if k not in obs]
            if missing:
                raise DemoFormatError(
                    f"{demos.path}: {key}: missing obs key(s) {missing} (the exported state is made of "
                    f"{', '.join(STATE_KEYS)})"
                )
            size = size or tuple(obs["agentview_rgb"].shape[1:3])
            bad = [f"{k} {obs[k].shape[1:3]}" for k in CAMERAS.values() if tuple(obs[k].shape[1:3]) != size]
            if bad:
                raise DemoFormatError(
                    f"{demos.path}: {key}: frames {', '.join(bad)}, the dataset's are {size} (one size throughout)"
                )
    return size


class Stats:
    """Running min, max, mean and std per feature (vectors per column, images per channel in [0, 1]), for
    ``meta/stats.json``: LeRobot's policies normalise their inputs and outputs with them."""

    def __init__(self) -> None:
        self.sums: dict[str, dict[str, Any]] = {}

    def add(self, name: str, values: np.ndarray) -> None:
        """Rows [N, D] of a vector feature, or frames [N, H, W, 3] uint8 of a camera."""
        acc = self.sums.setdefault(
            name, {"count": 0, "n": 0, "sum": 0.0, "sq": 0.0, "min": np.inf, "max": -np.inf}
        )
        acc["count"] += len(values)
        if values.dtype == np.uint8:
            values = values.reshape(-1, 3) / 255.0
        values = values.astype(np.float64)
        acc["n"] += len(values)
        acc["sum"] = acc["sum"] + values.sum(axis=0)
        acc["sq"] = acc["sq"] + (values**2).sum(axis=0)
        acc["min"] = np.minimum(acc["min"], values.min(axis=0))
        acc["max"] = np.maximum(acc["max"], values.max(axis=0))

    def as_json(self, images: Sequence[str]) -> dict[str, Any]:
        """``{feature: {min, max, mean, std, count}}``; camera entries shaped [3, 1, 1] as LeRobot's are."""
        out = {}
        for name, acc in self.sums.items():
            mean = acc["sum"] / acc["n"]
            std = np.sqrt(np.maximum(acc["sq"] / acc["n"] - mean**2, 0.0))
            entry = {"min": acc["min"], "max": acc["max"], "mean": mean, "std": std}
            shape = (3, 1, 1) if name in images else (-1,)
            out[name] = {k: np.asarray(v).reshape(shape).tolist() for k, v in entry.items()}
            out[name]["count"] = [acc["count"]]
        return out


def export_lerobot(config: ExportConfig) -> Path:
    """Write ``config.data``'s demonstrations to ``config.out`` as a LeRobot v3.0 dataset; returns its path."""
    from featurestore.persist import atomic_path
    from sim.envs import EnvConfig

    fps = EnvConfig().control_freq  # a row is one control step
    files, size = task_files(config)  # every input checked before anything is written
    codec = VIDEO_CODECS[config.codec]
    out = Path(config.out)
    with atomic_path(out) as tmp:
        episodes, tasks, stats = _write_data(tmp, files, codec, fps, size, config.gop)
        _write_meta(tmp, episodes, tasks, stats, codec, fps, size)
    log.info("%s: %d episodes of %d tasks", out, len(episodes), len(tasks))
    return out


def _write_data(
    root: Path, files: Sequence[TaskFile], codec: VideoCodec, fps: int, size: tuple[int, int], gop: int
) -> tuple[list[dict[str, Any]], list[str], Stats]:
    """The data and video files, one of each per task file; returns the episodes table's rows, the task
    strings in task-index order and the features' statistics (frames of ``size``, checked by ``task_files``)."""
    import pyarrow.parquet as pq

    episodes: list[dict[str, Any]] = []
    tasks: list[str] = []
    stats = Stats()
    start = 0  # the dataset index of the next row
    for file_number, task in enumerate(files):
        chunk, file = divmod(file_number, CHUNKS_SIZE)
        if task.demos.instruction not in tasks:
            tasks.append(task.demos.instruction)
        task_index = tasks.index(task.demos.instruction)
        where = {"chunk_index": chunk, "file_index": file}
        writers = {}
        for feature in CAMERAS:
            path = root / VIDEO_PATH.format(video_key=feature, **where)
            path.parent.mkdir(parents=True, exist_ok=True)
            writers[feature] = VideoWriter(
                path, fps, *size, codec.encoder, codec.pix_fmt, {**dict(codec.options), "g": str(gop)}
            )
        rows: dict[str, list[Any]] = {}
        for key in task.demos.demo_keys:
            demo = task.demos.demo(key)
            frames = {feature: demo.obs[obs_key][:, ::-1, ::-1] for feature, obs_key in CAMERAS.items()}
            episode = _episode_row(len(episodes), demo.key, task, start, len(demo), where, writers, fps)
            for feature, writer in writers.items():
                writer.write(frames[feature])
                stats.add(feature, frames[feature])
            columns = _episode_columns(demo, episode["episode_index"], task_index, start, fps)
            for name, values in columns.items():
                rows.setdefault(name, []).append(values)
                if name in (STATE, JOINTS, ACTION):
                    stats.add(name, values)
            episodes.append(episode)
            start += len(demo)
        for writer in writers.values():
            writer.close()
        path = root / DATA_PATH.format(**where)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_data_table({k: np.concatenate(v) for k, v in rows.items()}), path)
    return episodes, tasks, stats


def _episode_row(
    index: int,
    key: str,
    task: TaskFile,
    start: int,
    length: int,
    where: dict[str, int],
    writers: dict[str, VideoWriter],
    fps: int,
) -> dict[str, Any]:
    """An episode's row of ``meta/episodes``: its task, rows, data file and span of each video file (the
    video writers' frame counts before the episode's frames are added), and its source demo."""
    row: dict[str, Any] = {
        "episode_index": index,
        "tasks": [task.demos.instruction],
        "length": length,
        "data/chunk_index": where["chunk_index"],
        "data/file_index": where["file_index"],
        "dataset_from_index": start,
        "dataset_to_index": start + length,
    }
    for feature, writer in writers.items():
        prefix = f"videos/{feature}/"
        row[prefix + "chunk_index"] = where["chunk_index"]
        row[prefix + "file_index"] = where["file_index"]
        row[prefix + "from_timestamp"] = writer.frames / fps
        row[prefix + "to_timestamp"] = (writer.frames + length) / fps
    row["meta/episodes/chunk_index"] = 0
    row["meta/episodes/file_index"] = 0
    row["source/suite"] = task.suite
    row["source/file"] = task.demos.path.name
    row["source/demo"] = key
    return row


def _episode_columns(demo: Any, episode: int, task_index: int, start: int, fps: int) -> dict[str, np.ndarray]:
    """One episode's data rows: the 8-D state, joint angles and actions (float32), time and indices."""
    obs = demo.obs
    steps = np.arange(len(demo))
    return {
        STATE: np.concatenate([obs["ee_pos"], obs["ee_ori"], obs["gripper_states"]], axis=1).astype(
            np.float32
        ),
        JOINTS: obs["joint_states"].astype(np.float32),
        ACTION: demo.actions.astype(np.float32),
        "timestamp": (steps / fps).astype(np.float32),
        "frame_index": steps,
        "episode_index": np.full(len(demo), episode),
        "index": start + steps,
        "task_index": np.full(len(demo), task_index),
    }


def _data_table(columns: dict[str, np.ndarray]) -> Any:
    """The data rows as a pyarrow table: vectors as fixed-size float32 lists, the rest scalar columns."""
    import pyarrow as pa

    arrays = {}
    for name, values in columns.items():
        if values.ndim == 2:
            flat = pa.array(values.reshape(-1), type=pa.float32())
            arrays[name] = pa.FixedSizeListArray.from_arrays(flat, values.shape[1])
        else:
            arrays[name] = pa.array(values, type=pa.float32() if name == "timestamp" else pa.int64())
    return pa.table(arrays)


def _write_meta(
    root: Path,
    episodes: list[dict[str, Any]],
    tasks: list[str],
    stats: Stats,
    codec: VideoCodec,
    fps: int,
    size: tuple[int, int],
) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    meta = root / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(episodes), meta / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(_tasks_table(tasks), meta / "tasks.parquet")
    frames = sum(e["length"] for e in episodes)
    info = {
        "codebase_version": "v3.0",
        "robot_type": "panda",
        "total_episodes": len(episodes),
        "total_frames": frames,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": _features(codec, fps, size),
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    (meta / "stats.json").write_text(json.dumps(stats.as_json(list(CAMERAS)), indent=4) + "\n")


def _tasks_table(tasks: list[str]) -> Any:
    """``meta/tasks.parquet`` as pandas writes LeRobot's (the task string as the index, ``task_index`` a
    column), with the pandas metadata that makes ``pandas.read_parquet`` give that index back."""
    import pyarrow as pa

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks)})
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


def _features(codec: VideoCodec, fps: int, size: tuple[int, int]) -> dict[str, Any]:
    height, width = size
    video = {
        "dtype": "video",
        "shape": [height, width, 3],
        "names": ["height", "width", "channels"],
        "info": {
            "video.height": height,
            "video.width": width,
            "video.codec": codec.name,
            "video.pix_fmt": codec.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": fps,
            "video.channels": 3,
            "has_audio": False,
        },
    }
    scalar = {"shape": [1], "names": None}
    return {
        AGENTVIEW: video,
        WRIST: video,
        STATE: {"dtype": "float32", "shape": [8], "names": list(STATE_NAMES)},
        JOINTS: {"dtype": "float32", "shape": [7], "names": [f"joint_{i}" for i in range(7)]},
        ACTION: {"dtype": "float32", "shape": [7], "names": list(ACTION_NAMES)},
        "timestamp": {"dtype": "float32", **scalar},
        "frame_index": {"dtype": "int64", **scalar},
        "episode_index": {"dtype": "int64", **scalar},
        "index": {"dtype": "int64", **scalar},
        "task_index": {"dtype": "int64", **scalar},
    }
