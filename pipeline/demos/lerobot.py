"""LIBERO demonstrations in LeRobot's dataset format, read into the same ``Demo`` objects as LIBERO's HDF5 files.

Much of the field gets LIBERO as LeRobot datasets (openpi's ``physical-intelligence/libero``, the
``lerobot/libero_*`` sets) instead of LIBERO's HDF5 files. Both published layouts are read, with pyarrow:

- v2.0 / v2.1: ``meta/info.json``, ``meta/episodes.jsonl`` (episode_index, tasks, length),
  ``meta/tasks.jsonl`` (task_index, task), ``data/chunk-XXX/episode_XXXXXX.parquet`` (one episode per file;
  the path is ``info["data_path"]`` with ``episode_chunk = episode_index // chunks_size``);
- v3.0: ``meta/info.json``, ``meta/tasks.parquet``, ``meta/episodes/chunk-XXX/file-XXX.parquet``
  (episode_index, tasks, length, ``data/chunk_index``, ``data/file_index``), ``data/chunk-XXX/file-XXX.parquet``
  holding several episodes (rows selected by their ``episode_index`` column).

A LeRobot dataset holds every task (often every suite) in one directory, while the pipeline works per task:
each LIBERO task whose instruction matches episodes of the dataset becomes a *task source*, a path string
``<root>#<suite>/<task_name>`` that ``open_demo_file`` opens like a demo file (``LeRobotTaskFile``); its demos
are the task's episodes, keyed ``episode_<episode_index>``. Episodes whose instruction matches no task of the
suite are skipped with a logged warning.

What a ``Demo`` read from here holds, and the assumptions behind it (docs/lerobot.md):

- frames: decoded from the parquet image structs ({bytes, path}) with PIL, resized to the frame size of the
  HDF5 files and of rollouts (``sim.envs.EnvConfig.camera_size``, 128) and turned into the HDF5 files'
  orientation (upside down, as MuJoCo renders). The source's orientation relative to an HDF5 frame is an
  assumption: ``rotate_180`` by default (openpi's and OpenVLA's conversions rotated LIBERO's frames 180
  degrees), overridable with the environment variable ``MLR_IFA_LEROBOT_ORIENTATION`` (``rotate_180``,
  ``flip_vertical``: upright, ``none``: as HDF5). Video features (``dtype: "video"``, the ``lerobot/libero_*``
  sets) are decoded from their mp4 files with PyAV (``lerobot_video``): one file per episode in v2.x
  (``video_path`` with ``episode_index``), or an episode's span of a shared file in v3.0 (the episodes table's
  ``videos/<feature>/chunk_index``, ``file_index`` and ``from_timestamp``), each row's frame found by its
  ``timestamp``;
- proprio: ``state`` is the end-effector position (3), axis-angle (3) and the two gripper joints (2), so
  ``ee_pos = state[0:3]``, ``ee_ori = state[3:6]``, ``ee_states = state[0:6]``, ``gripper_states = state[6:8]``;
  LeRobot LIBERO has no joint angles (unless a ``observation.states.joint_state`` feature is present), so
  ``joint_states`` is zeros and ``proprio_parts`` says which parts are real (recorded in the stores);
- actions: the 7-D ``actions`` (or ``action``) feature, as LIBERO's (OSC_POSE delta + gripper). The dataset's
  ``fps`` is not used: a row is one control step.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import logging
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from featurestore.errors import InputError
from pipeline.demos.reader import Demo, DemoFile, DemoFormatError, check_finite

log = logging.getLogger(__name__)

#: Separates the dataset root from ``<suite>/<task_name>`` in a task source's path.
SOURCE_SEP = "#"
#: Environment variable overriding the assumed orientation of the dataset's frames.
ORIENTATION_ENV = "MLR_IFA_LEROBOT_ORIENTATION"
#: How a LeRobot frame relates to the HDF5 frame of the same step (each is its own inverse).
ORIENTATIONS = ("rotate_180", "flip_vertical", "none")
DEFAULT_ORIENTATION = "rotate_180"
VERSIONS_V2 = ("v2.0", "v2.1")
VERSIONS_V3 = ("v3.0",)

#: Candidate feature names, first match wins (openpi's names, then the ``lerobot/libero_*`` ones).
AGENTVIEW_FEATURES = (
    "image",
    "observation.images.image",
    "observation.images.agentview_rgb",
    "observation.images.agentview",
    "images.agentview_rgb",
    "agentview_rgb",
)
WRIST_FEATURES = (
    "wrist_image",
    "observation.images.wrist_image",
    "observation.images.image2",
    "observation.images.eye_in_hand_rgb",
    "observation.images.wrist",
    "images.wrist_rgb",
    "eye_in_hand_rgb",
)
STATE_FEATURES = ("state", "observation.state")
ACTION_FEATURES = ("actions", "action")
JOINT_FEATURES = ("observation.states.joint_state", "joint_state", "joint_states")
STATE_WIDTH = 8
ACTION_WIDTH = 7
JOINT_WIDTH = 7
#: Proprio parts every LeRobot LIBERO state holds (``train.config.PROPRIO_PARTS`` order).
STATE_PARTS = ("gripper_states", "ee_pos")


class LeRobotFormatError(DemoFormatError):
    """A LeRobot directory does not follow the published layout; the message names the file or feature."""


@dataclass(frozen=True)
class Features:
    """The dataset's feature names for each input the pipeline reads (``joints`` None: no joint angles)."""

    agentview: str
    wrist: str
    state: str
    actions: str
    joints: str | None = None


@dataclass(frozen=True)
class VideoSpan:
    """Where one episode's frames of a video feature are: a file (relative to the dataset root) and the time
    in it of the episode's first frame (0 in v2.x, whose files hold one episode each)."""

    feature: str
    file: str
    start_s: float = 0.0


@dataclass(frozen=True)
class Episode:
    """One episode's metadata: where its rows (and its video frames, if any) are and what it was told to do."""

    index: int
    instruction: str
    length: int
    data_file: str  # relative to the dataset root
    videos: tuple[VideoSpan, ...] = ()

    def video(self, feature: str) -> VideoSpan:
        return next(v for v in self.videos if v.feature == feature)


@dataclass(frozen=True)
class LeRobotDataset:
    """A validated LeRobot directory's metadata (nothing of the data files is read until asked)."""

    root: Path
    version: str
    info: dict[str, Any]
    features: Features
    episodes: tuple[Episode, ...]
    tasks: tuple[str, ...]

    @property
    def proprio_parts(self) -> tuple[str, ...]:
        """The proprio parts the data really holds, in ``PROPRIO_PARTS`` order."""
        from train.config import PROPRIO_PARTS

        held = {*STATE_PARTS, *(("joint_states",) if self.features.joints else ())}
        return tuple(p for p in PROPRIO_PARTS if p in held)

    @property
    def fps(self) -> float | None:
        value = self.info.get("fps")
        return None if value is None else float(value)

    def episode(self, index: int) -> Episode:
        for ep in self.episodes:
            if ep.index == index:
                return ep
        raise LeRobotFormatError(f"{self.root}: no episode {index}")

    def video_features(self) -> list[str]:
        """The image inputs stored as mp4 video."""
        return video_features_of(self.info, self.features)

    def read_columns(self, episode: Episode, columns: Sequence[str]) -> dict[str, Any]:
        """The pyarrow columns of one episode's rows, in frame order; checks the row count."""
        import pyarrow.parquet as pq

        path = self.root / episode.data_file
        if not path.is_file():
            raise LeRobotFormatError(f"{path}: missing data file of episode {episode.index}")
        wanted = list(dict.fromkeys([*columns, "episode_index"]))
        try:
            schema = pq.read_schema(path)
            missing = [c for c in wanted if c not in schema.names and c != "episode_index"]
            if missing:
                raise LeRobotFormatError(f"{path}: missing column(s) {missing} (has {schema.names})")
            cols = [c for c in wanted if c in schema.names]
            if "frame_index" in schema.names:
                cols.append("frame_index")
            # a v3 file holds several episodes: read only the row groups that can hold this one
            filters = [("episode_index", "=", episode.index)] if "episode_index" in schema.names else None
            table = pq.read_table(path, columns=list(dict.fromkeys(cols)), filters=filters)
        except (OSError, ValueError) as err:
            if isinstance(err, LeRobotFormatError):
                raise
            raise LeRobotFormatError(f"{path}: not a readable parquet file ({err})") from err
        if "episode_index" in table.column_names:  # v3 files hold several episodes
            table = table.take(np.flatnonzero(table.column("episode_index").to_numpy() == episode.index))
        if "frame_index" in table.column_names:
            order = np.argsort(table.column("frame_index").to_numpy(), kind="stable")
            table = table.take(order)
        if table.num_rows != episode.length:
            raise LeRobotFormatError(
                f"{path}: episode {episode.index} has {table.num_rows} rows, its metadata says {episode.length}"
            )
        return {c: table.column(c) for c in columns}

    def read_demo(
        self,
        index: int,
        obs_keys: Sequence[str] | None = None,
        orientation: str | None = None,
        frame_size: int | None = None,
    ) -> Demo:
        """Episode ``index`` as a ``Demo`` with LIBERO's observation keys (``obs_keys``: only these)."""
        from pipeline.demos.schema import IMAGE_KEYS

        episode = self.episode(index)
        keys = list(OBS_KEYS if obs_keys is None else obs_keys)
        unknown = [k for k in keys if k not in OBS_KEYS]
        if unknown:
            raise LeRobotFormatError(
                f"{self.root}: episode {index}: no obs key(s) {unknown} (has {OBS_KEYS})"
            )
        images = {"agentview_rgb": self.features.agentview, "eye_in_hand_rgb": self.features.wrist}
        wanted_images = [k for k in IMAGE_KEYS if k in keys]
        videos = self.video_features()
        in_table = [images[k] for k in wanted_images if images[k] not in videos]
        columns = [self.features.state, self.features.actions, *in_table]
        if len(in_table) < len(wanted_images):
            columns.append("timestamp")
        if self.features.joints:
            columns.append(self.features.joints)
        cols = self.read_columns(episode, columns)
        where = f"{self.root}"
        key = demo_key(index)
        state = float_rows(cols[self.features.state], self.features.state, STATE_WIDTH, where, key)
        actions = float_rows(cols[self.features.actions], self.features.actions, ACTION_WIDTH, where, key)
        check_finite(where, key, self.features.state, state)
        check_finite(where, key, self.features.actions, actions)
        if self.features.joints:
            joints = float_rows(cols[self.features.joints], self.features.joints, JOINT_WIDTH, where, key)
            check_finite(where, key, self.features.joints, joints)
        else:
            joints = np.zeros((len(state), JOINT_WIDTH))
        proprio = {
            "joint_states": joints,
            "gripper_states": state[:, 6:8],
            "ee_pos": state[:, 0:3],
            "ee_ori": state[:, 3:6],
            "ee_states": state[:, 0:6],
        }
        obs: dict[str, np.ndarray] = {}
        for k in keys:
            if k in images:
                name = images[k]
                if name in videos:
                    frames = self.video_frames(episode, name, cols["timestamp"])
                else:
                    frames = decode_frames(cols[name], self.root, name, key)
                obs[k] = to_hdf5_frames(
                    frames, orientation or source_orientation(), frame_size or frame_side()
                )
            else:
                obs[k] = np.ascontiguousarray(proprio[k])
        return Demo(
            key=key,
            obs=obs,
            actions=actions,
            attrs={"lerobot_episode": index, "lerobot_task": episode.instruction},
        )

    def video_frames(self, episode: Episode, feature: str, timestamps: Any) -> np.ndarray:
        """[T, H, W, 3] frames of video ``feature`` at the episode's rows (their ``timestamp`` column)."""
        from pipeline.demos.lerobot_video import frames_at

        span = episode.video(feature)
        times = np.asarray(timestamps.to_numpy(zero_copy_only=False), dtype=np.float64) + span.start_s
        return frames_at(
            self.root / span.file, times, self.fps or 0.0, f"{demo_key(episode.index)}, feature {feature!r}"
        )

    def data_files(self, episodes: Sequence[Episode]) -> list[str]:
        """The parquet files the episodes' rows are in."""
        return sorted({ep.data_file for ep in episodes})

    def video_files(self, episodes: Sequence[Episode]) -> list[str]:
        """The mp4 files the episodes' video frames are in."""
        return sorted({v.file for ep in episodes for v in ep.videos})


#: Observation keys a LeRobot ``Demo`` can hold (LIBERO's dataset keys).
OBS_KEYS = (
    "agentview_rgb",
    "eye_in_hand_rgb",
    "joint_states",
    "gripper_states",
    "ee_states",
    "ee_pos",
    "ee_ori",
)


def demo_key(index: int) -> str:
    return f"episode_{index}"


def episode_of_key(key: str) -> int | None:
    match = re.fullmatch(r"episode_(\d+)", key)
    return int(match.group(1)) if match else None


# ------------------------------------------------------------------------------------------- assumptions
def source_orientation() -> str:
    """The assumed orientation of the dataset's frames relative to the HDF5 frames (``ORIENTATION_ENV``)."""
    value = os.environ.get(ORIENTATION_ENV, DEFAULT_ORIENTATION).strip() or DEFAULT_ORIENTATION
    if value not in ORIENTATIONS:
        raise InputError(f"{ORIENTATION_ENV}={value!r}: expected one of {', '.join(ORIENTATIONS)}")
    return value


def frame_side() -> int:
    """Side of the frames the HDF5 files and rollouts hold (the env's camera size), which LeRobot frames are
    resized to so that every store and rollout sees one resolution."""
    from sim.envs import EnvConfig

    return int(EnvConfig().camera_size)


def to_hdf5_frames(frames: np.ndarray, orientation: str, size: int) -> np.ndarray:
    """[T, H, W, 3] uint8 frames as the dataset holds them -> [T, size, size, 3] in the HDF5 orientation.

    Every orientation is its own inverse, so the frame is turned by the one it was turned by."""
    from PIL import Image

    if orientation == "rotate_180":
        frames = frames[:, ::-1, ::-1]
    elif orientation == "flip_vertical":
        frames = frames[:, ::-1]
    if frames.shape[1:3] != (size, size):
        frames = np.stack(
            [
                np.asarray(
                    Image.fromarray(np.ascontiguousarray(f)).resize((size, size), Image.Resampling.BILINEAR)
                )
                for f in frames
            ]
        )
    return np.ascontiguousarray(frames, dtype=np.uint8)


def decode_frames(column: Any, root: Path, name: str, key: str) -> np.ndarray:
    """A parquet image column (structs {bytes, path}, PNG/JPEG) -> [T, H, W, 3] uint8, decoded with PIL."""
    from PIL import Image, UnidentifiedImageError

    frames = []
    for t, cell in enumerate(column.to_pylist()):
        if not isinstance(cell, Mapping):
            raise LeRobotFormatError(
                f"{root}: {key}: feature {name!r} is not an image struct {{bytes, path}}"
            )
        data = cell.get("bytes")
        try:
            if data:
                image = Image.open(io.BytesIO(data))
            elif cell.get("path"):
                image = Image.open(root / str(cell["path"]))
            else:
                raise LeRobotFormatError(
                    f"{root}: {key}: feature {name!r} frame {t} has neither bytes nor path"
                )
            frames.append(np.asarray(image.convert("RGB")))
        except (OSError, UnidentifiedImageError) as err:
            raise LeRobotFormatError(
                f"{root}: {key}: feature {name!r} frame {t} does not decode ({err})"
            ) from err
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise LeRobotFormatError(f"{root}: {key}: feature {name!r} frames differ in size: {sorted(shapes)}")
    return np.stack(frames)


def float_rows(column: Any, name: str, width: int, root: str, key: str) -> np.ndarray:
    """A list/fixed-size-list float column -> [T, width] float64."""
    import pyarrow as pa

    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if not (pa.types.is_list(array.type) or pa.types.is_fixed_size_list(array.type)):
        raise LeRobotFormatError(
            f"{root}: {key}: feature {name!r} is {array.type}, expected a list of {width}"
        )
    values = array.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    if len(array) == 0 or values.size != len(array) * width:
        raise LeRobotFormatError(f"{root}: {key}: feature {name!r} rows are not {width} wide")
    return values.reshape(len(array), width)


# ------------------------------------------------------------------------------------------- metadata
def is_lerobot_dir(path: str | Path) -> bool:
    """A directory with ``meta/info.json``: a LeRobot dataset root."""
    return (Path(path) / "meta" / "info.json").is_file()


def _json(path: Path) -> Any:
    if not path.is_file():
        raise LeRobotFormatError(f"{path}: missing (a LeRobot dataset needs it)")
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise LeRobotFormatError(f"{path}: not valid JSON ({err})") from err


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise LeRobotFormatError(f"{path}: missing (a LeRobot {VERSIONS_V2[-1]} dataset needs it)")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as err:
            raise LeRobotFormatError(f"{path}: line {n} is not valid JSON ({err})") from err
        if not isinstance(row, dict):
            raise LeRobotFormatError(f"{path}: line {n} is not a JSON object")
        rows.append(row)
    return rows


def _pick(features: Mapping[str, Any], candidates: Sequence[str], what: str, info: Path) -> str:
    for name in candidates:
        if name in features:
            return name
    raise LeRobotFormatError(
        f"{info}: no {what} feature (looked for {', '.join(candidates)}; has {', '.join(features)})"
    )


def _check_width(features: Mapping[str, Any], name: str, width: int, info: Path) -> None:
    shape = list(features[name].get("shape") or [])
    if shape != [width]:
        raise LeRobotFormatError(f"{info}: feature {name!r} has shape {shape}, expected [{width}]")


def _check_image(features: Mapping[str, Any], name: str, info: Path) -> None:
    spec = features[name]
    if spec.get("dtype") not in ("image", "video"):
        raise LeRobotFormatError(
            f"{info}: feature {name!r} has dtype {spec.get('dtype')!r}, expected image or video"
        )
    shape = list(spec.get("shape") or [])
    if len(shape) != 3 or 3 not in (shape[0], shape[-1]):
        raise LeRobotFormatError(
            f"{info}: feature {name!r} has shape {shape}, expected [H, W, 3] or [3, H, W]"
        )


def video_features_of(info: Mapping[str, Any], features: Features) -> list[str]:
    """The camera features stored as mp4 video (``dtype: "video"``)."""
    return [n for n in (features.agentview, features.wrist) if info["features"][n].get("dtype") == "video"]


def features_of(info: Mapping[str, Any], where: Path) -> Features:
    """The feature names to read, checked for presence, dtype and shape."""
    features = info.get("features")
    if not isinstance(features, dict):
        raise LeRobotFormatError(f"{where}: no 'features' object")
    chosen = Features(
        agentview=_pick(features, AGENTVIEW_FEATURES, "agent-view image", where),
        wrist=_pick(features, WRIST_FEATURES, "wrist (eye-in-hand) image", where),
        state=_pick(features, STATE_FEATURES, "state", where),
        actions=_pick(features, ACTION_FEATURES, "actions", where),
        joints=next((n for n in JOINT_FEATURES if n in features), None),
    )
    _check_image(features, chosen.agentview, where)
    _check_image(features, chosen.wrist, where)
    _check_width(features, chosen.state, STATE_WIDTH, where)
    _check_width(features, chosen.actions, ACTION_WIDTH, where)
    if chosen.joints:
        _check_width(features, chosen.joints, JOINT_WIDTH, where)
    return chosen


def _instruction(row: Mapping[str, Any], where: str) -> str:
    tasks = row.get("tasks")
    if isinstance(tasks, str):
        return tasks
    if not isinstance(tasks, Sequence) or not tasks:
        raise LeRobotFormatError(f"{where}: episode {row.get('episode_index')} has no 'tasks'")
    return str(tasks[0])


def _episode_row(row: Mapping[str, Any], where: str) -> tuple[int, int]:
    try:
        return int(row["episode_index"]), int(row["length"])
    except (KeyError, TypeError, ValueError) as err:
        raise LeRobotFormatError(f"{where}: episode row lacks episode_index/length ({err})") from err


def _format_path(template: str, where: Path, what: str, **fields: Any) -> str:
    try:
        return template.format(**fields)
    except (KeyError, IndexError, ValueError) as err:
        raise LeRobotFormatError(f"{where}: {what} {template!r} does not format ({err})") from err


def _video_template(info: Mapping[str, Any], videos: Sequence[str], where: Path) -> str:
    template = info.get("video_path")
    if videos and not isinstance(template, str):
        raise LeRobotFormatError(
            f"{where}: feature(s) {', '.join(repr(v) for v in videos)} are stored as video but there is no "
            "'video_path' (the template of the video files' paths)"
        )
    return str(template or "")


def _v2_episodes(
    root: Path, info: Mapping[str, Any], videos: Sequence[str]
) -> tuple[list[Episode], list[str]]:
    meta = root / "meta"
    template = str(info.get("data_path") or "")
    video_template = _video_template(info, videos, meta / "info.json")
    chunks = int(info.get("chunks_size") or 1000)
    tasks = [
        str(r.get("task")) for r in sorted(_jsonl(meta / "tasks.jsonl"), key=lambda r: r.get("task_index", 0))
    ]
    episodes = []
    where = meta / "info.json"
    for row in _jsonl(meta / "episodes.jsonl"):
        index, length = _episode_row(row, str(meta / "episodes.jsonl"))
        data_file = _format_path(
            template, where, "data_path", episode_chunk=index // chunks, episode_index=index
        )
        spans = tuple(
            VideoSpan(
                v,
                _format_path(
                    video_template,
                    where,
                    "video_path",
                    episode_chunk=index // chunks,
                    video_key=v,
                    episode_index=index,
                ),
            )
            for v in videos
        )
        episodes.append(
            Episode(index, _instruction(row, str(meta / "episodes.jsonl")), length, data_file, spans)
        )
    return episodes, tasks


def _read_parquet_rows(path: Path, columns: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Rows of a metadata parquet file (only ``columns`` that it has, when given: v3 episode files also hold
    per-episode statistics, which are not needed)."""
    import pyarrow.parquet as pq

    try:
        names = pq.read_schema(path).names
        keep = None if columns is None else [c for c in columns if c in names]
        return pq.read_table(path, columns=keep).to_pylist()
    except (OSError, ValueError) as err:
        raise LeRobotFormatError(f"{path}: not a readable parquet file ({err})") from err


def _v3_tasks(path: Path) -> list[str]:
    """``meta/tasks.parquet``: the task strings (pandas writes them as the index: a ``task`` or
    ``__index_level_0__`` column) ordered by ``task_index``."""
    if not path.is_file():
        raise LeRobotFormatError(f"{path}: missing (a LeRobot v3.0 dataset needs it)")
    rows = _read_parquet_rows(path)
    names = set(rows[0]) if rows else set()
    column = next((c for c in ("task", "__index_level_0__") if c in names), None)
    if column is None or "task_index" not in names:
        raise LeRobotFormatError(f"{path}: expected columns task_index and task (has {sorted(names)})")
    return [str(r[column]) for r in sorted(rows, key=lambda r: int(r["task_index"]))]


#: The columns of a v3.0 episodes file this reader uses.
EPISODE_COLUMNS = ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index")


def _v3_video_span(row: Mapping[str, Any], feature: str, template: str, path: Path) -> VideoSpan:
    """Where an episode's frames of ``feature`` are, from its row of a v3.0 episodes file."""
    prefix = f"videos/{feature}/"
    try:
        chunk, file = int(row[prefix + "chunk_index"]), int(row[prefix + "file_index"])
        start = float(row[prefix + "from_timestamp"])
    except (KeyError, TypeError, ValueError) as err:
        raise LeRobotFormatError(
            f"{path}: episode {row.get('episode_index')}: no location of its {feature!r} video "
            f"({prefix}chunk_index, file_index, from_timestamp: {err})"
        ) from err
    return VideoSpan(
        feature,
        _format_path(template, path, "video_path", video_key=feature, chunk_index=chunk, file_index=file),
        start,
    )


def _v3_episodes(
    root: Path, info: Mapping[str, Any], videos: Sequence[str]
) -> tuple[list[Episode], list[str]]:
    meta = root / "meta"
    tasks = _v3_tasks(meta / "tasks.parquet")
    files = sorted((meta / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise LeRobotFormatError(f"{meta / 'episodes'}: no chunk-XXX/file-XXX.parquet episode files")
    template = str(info.get("data_path") or "")
    video_template = _video_template(info, videos, meta / "info.json")
    columns = [
        *EPISODE_COLUMNS,
        *(f"videos/{v}/{c}" for v in videos for c in ("chunk_index", "file_index", "from_timestamp")),
    ]
    episodes = []
    for path in files:
        for row in _read_parquet_rows(path, columns):
            index, length = _episode_row(row, str(path))
            try:
                chunk, file = int(row["data/chunk_index"]), int(row["data/file_index"])
                data_file = template.format(chunk_index=chunk, file_index=file)
            except (KeyError, TypeError, ValueError, IndexError) as err:
                raise LeRobotFormatError(
                    f"{path}: episode {index}: no data file location (data/chunk_index, data/file_index and "
                    f"info.json's data_path {template!r}: {err})"
                ) from err
            spans = tuple(_v3_video_span(row, v, video_template, path) for v in videos)
            episodes.append(Episode(index, _instruction(row, str(path)), length, data_file, spans))
    return episodes, tasks


def open_dataset(root: str | Path) -> LeRobotDataset:
    """Open and validate a LeRobot dataset's metadata (cached per root while ``meta/info.json`` is unchanged)."""
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise LeRobotFormatError(f"{info_path}: missing (not a LeRobot dataset root)")
    return _open_dataset(str(root), info_path.stat().st_mtime_ns)


@functools.lru_cache(maxsize=8)
def _open_dataset(root_s: str, _mtime: int) -> LeRobotDataset:
    root = Path(root_s)
    info_path = root / "meta" / "info.json"
    info = _json(info_path)
    if not isinstance(info, dict):
        raise LeRobotFormatError(f"{info_path}: not a JSON object")
    version = str(info.get("codebase_version", ""))
    if version in VERSIONS_V2 + VERSIONS_V3 and not isinstance(info.get("data_path"), str):
        raise LeRobotFormatError(f"{info_path}: no 'data_path' (the template of the data files' paths)")
    features = features_of(info, info_path) if version in VERSIONS_V2 + VERSIONS_V3 else None
    videos = video_features_of(info, features) if features else []
    if videos and not info.get("fps"):
        raise LeRobotFormatError(f"{info_path}: no 'fps': video frames are matched to rows by timestamp")
    if version in VERSIONS_V2:
        episodes, tasks = _v2_episodes(root, info, videos)
    elif version in VERSIONS_V3:
        episodes, tasks = _v3_episodes(root, info, videos)
    else:
        raise LeRobotFormatError(
            f"{info_path}: codebase_version {version or None!r} is not supported "
            f"(reads {', '.join(VERSIONS_V2 + VERSIONS_V3)})"
        )
    if not episodes:
        raise LeRobotFormatError(f"{root}: the dataset lists no episodes")
    empty = [ep.index for ep in episodes if ep.length <= 0]
    if empty:
        raise LeRobotFormatError(f"{root}: empty episode(s) {empty[:10]}")
    return LeRobotDataset(
        root=root,
        version=version,
        info=info,
        features=features,
        episodes=tuple(sorted(episodes, key=lambda e: e.index)),
        tasks=tuple(tasks),
    )


# ------------------------------------------------------------------------------------------- tasks
def normalise(instruction: str) -> str:
    """An instruction compared loosely: lower case, underscores as spaces, single spaces, no final period."""
    text = re.sub(r"\s+", " ", instruction.replace("_", " ")).strip().lower()
    return text.rstrip(".").strip()


@functools.lru_cache(maxsize=16)
def suite_instructions(suite: str) -> dict[str, tuple[str, str]]:
    """``{normalised instruction: (task name, BDDL instruction)}`` of a suite's tasks, under both phrasings
    LIBERO has: the BDDL file's (``pick the ...``, what rollouts give the policy) and the benchmark's task
    language (``pick up the ...``, what openpi's data was converted with). An instruction two tasks share maps
    to ``("", "")``: it cannot say which task an episode is."""
    from sim.envs import suite_tasks
    from train.protocols import libero_benchmark

    specs = suite_tasks(suite)
    try:
        bench = libero_benchmark(suite)
        languages = [str(bench.get_task(i).language) for i in range(len(specs))]
    except Exception:  # noqa: BLE001 - the benchmark phrasing is a convenience; the BDDL one is enough
        languages = [""] * len(specs)
    out: dict[str, tuple[str, str]] = {}
    for spec, language in zip(specs, languages, strict=True):
        for text in {normalise(spec.instruction), normalise(language)} - {""}:
            if text in out and out[text][0] != spec.name:
                out[text] = ("", "")
            else:
                out[text] = (spec.name, spec.instruction)
    return out


def match_tasks(dataset: LeRobotDataset, suite: str, warn: bool = True) -> dict[str, list[Episode]]:
    """``{task name: its episodes}`` for the suite's tasks (suite order) whose instruction the dataset's
    episodes carry; episodes of other instructions are skipped with one warning."""
    from sim.envs import suite_tasks

    table = suite_instructions(suite)
    found: dict[str, list[Episode]] = {}
    skipped: dict[str, int] = {}
    shared: dict[str, int] = {}
    for ep in dataset.episodes:
        name = table.get(normalise(ep.instruction), (None, None))[0]
        if name:
            found.setdefault(name, []).append(ep)
        else:
            counts = skipped if name is None else shared
            counts[ep.instruction] = counts.get(ep.instruction, 0) + 1
    for counts, why in (
        (skipped, "match no task of %s by instruction"),
        (shared, "carry an instruction several tasks of %s share (scenes the data does not name)"),
    ):
        if counts and warn:
            shown = ", ".join(f"{text!r} ({n})" for text, n in list(counts.items())[:8])
            more = f", ... ({len(counts)} instructions)" if len(counts) > 8 else ""
            log.warning(
                "%s: %d episode(s) " + why + "; skipped: %s%s",
                dataset.root,
                sum(counts.values()),
                suite,
                shown,
                more,
            )
    order = [t.name for t in suite_tasks(suite)]
    return {n: found[n] for n in order if n in found}


def lerobot_root(data_dir: str | Path, suite: str) -> Path | None:
    """The LeRobot dataset ``--data`` names for ``suite``: DIR itself, or DIR/<suite>; None if neither is."""
    for candidate in (Path(data_dir), Path(data_dir) / suite):
        if is_lerobot_dir(candidate):
            return candidate
        if (candidate / "meta").is_dir() and (candidate / "data").is_dir():
            raise LeRobotFormatError(
                f"{candidate / 'meta' / 'info.json'}: missing (a LeRobot dataset needs it)"
            )
    return None


def task_source(root: Path, suite: str, task_name: str) -> Path:
    return Path(f"{root}{SOURCE_SEP}{suite}/{task_name}")


def parse_source(path: str | Path) -> tuple[Path, str, str] | None:
    """(dataset root, suite, task name) of a task source path; None for any other path."""
    text = str(path)
    if SOURCE_SEP not in text:
        return None
    root, _, rest = text.rpartition(SOURCE_SEP)
    suite, _, name = rest.partition("/")
    if not suite or not name or "/" in name or not is_lerobot_dir(root):
        return None
    return Path(root), suite, name


def is_lerobot_source(path: str | Path) -> bool:
    return parse_source(path) is not None


def find_task_sources(data_dir: str | Path, suite: str) -> dict[str, Path]:
    """``{task_name: task source}`` of the suite's tasks the LeRobot dataset at ``data_dir`` (or
    ``data_dir/<suite>``) holds episodes of, in the suite's task order."""
    root = lerobot_root(data_dir, suite)
    if root is None:
        raise InputError(f"{data_dir}: not a LeRobot dataset (no meta/info.json)")
    dataset = open_dataset(root)
    matched = match_tasks(dataset, suite)
    if not matched:
        raise InputError(
            f"{root}: no episode's instruction matches a task of {suite} "
            f"(instructions: {', '.join(repr(t) for t in sorted({e.instruction for e in dataset.episodes})[:5])})"
        )
    return {name: task_source(root, suite, name) for name in matched}


# ------------------------------------------------------------------------------------------- one task
@dataclass(frozen=True)
class LeRobotTaskFile(DemoFile):
    """One LIBERO task's episodes of a LeRobot dataset, with ``DemoFile``'s interface (``open_demo_file``
    returns it for a task source path), so that the encode job, pretraining and inspect read it unchanged."""

    root: Path = Path()
    suite: str = ""
    episode_index: dict[str, int] = field(default_factory=dict)
    version: str = ""
    proprio_parts: tuple[str, ...] = ()
    orientation: str = DEFAULT_ORIENTATION

    @property
    def dataset(self) -> LeRobotDataset:
        return open_dataset(self.root)

    @property
    def render_lod(self) -> str:
        """LeRobot LIBERO frames were rendered from LIBERO's own assets (``full``)."""
        return "full"

    def demo(self, key: str, obs_keys: Sequence[str] | None = None) -> Demo:
        if key not in self.episode_index:
            raise DemoFormatError(
                f"{self.path}: no demo {key!r} (have {', '.join(self.demo_keys[:10])}, ...)"
            )
        return self.dataset.read_demo(self.episode_index[key], obs_keys, self.orientation)

    def demos(self, obs_keys: Sequence[str] | None = None) -> Iterator[Demo]:
        for key in self.demo_keys:
            yield self.demo(key, obs_keys)

    def check_finite(self, keys: Sequence[str], datasets: Sequence[str]) -> None:
        """Read the float features (state, actions, joints) of demos ``keys``: ``DemoFormatError`` naming the
        dataset, episode and feature at the first NaN or inf."""
        for key in keys:
            self.demo(key, obs_keys=[k for k in OBS_KEYS if k not in ("agentview_rgb", "eye_in_hand_rgb")])


def open_task_source(path: str | Path) -> LeRobotTaskFile:
    """The ``LeRobotTaskFile`` of a task source path (``<root>#<suite>/<task_name>``)."""
    parsed = parse_source(path)
    if parsed is None:
        raise InputError(f"{path}: not a LeRobot task source (<dataset>{SOURCE_SEP}<suite>/<task>)")
    root, suite, name = parsed
    dataset = open_dataset(root)
    episodes = match_tasks(dataset, suite, warn=False).get(name)
    if not episodes:
        raise InputError(f"{path}: the dataset holds no episodes of {suite} task {name!r}")
    instruction = next(instr for n, instr in suite_instructions(suite).values() if n == name)
    keys = tuple(demo_key(ep.index) for ep in episodes)
    return LeRobotTaskFile(
        path=Path(path),
        task_name=name,
        instruction=instruction,
        problem_info={
            "language_instruction": instruction,
            "lerobot_tasks": sorted({e.instruction for e in episodes}),
        },
        bddl_file=None,
        env_args=None,
        demo_keys=keys,
        lengths={demo_key(ep.index): ep.length for ep in episodes},
        attrs={"macros_image_convention": "opengl", "lerobot_codebase_version": dataset.version},
        root=root,
        suite=suite,
        episode_index={demo_key(ep.index): ep.index for ep in episodes},
        version=dataset.version,
        proprio_parts=dataset.proprio_parts,
        orientation=source_orientation(),
    )


def source_sha256(path: str | Path) -> str:
    """SHA-256 standing for a task source's bytes: over the metadata files and the data and video files of its
    episodes (each file's SHA-256 with its path relative to the root)."""
    from featurestore.persist import file_sha256

    task = open_task_source(path)
    dataset = task.dataset
    episodes = [dataset.episode(i) for i in task.episode_index.values()]
    meta = sorted(
        p.relative_to(dataset.root).as_posix() for p in (dataset.root / "meta").rglob("*") if p.is_file()
    )
    meta = [m for m in meta if not m.startswith("meta/stats") and "episodes_stats" not in m]
    digest = hashlib.sha256()
    for rel in [*meta, *dataset.data_files(episodes), *dataset.video_files(episodes)]:
        file = dataset.root / rel
        if not file.is_file():
            raise LeRobotFormatError(f"{file}: missing")
        digest.update(f"{rel}\0{file_sha256(file)}\n".encode())
    return digest.hexdigest()
