"""LIBERO data in LeRobot format (``pipeline.demos.lerobot``): both layouts read to the same ``Demo`` arrays,
task matching by instruction, resize and orientation, the state mapping, the store's record of the proprio parts
(and its refusal to mix with HDF5 data), the pretraining refusal, inspect, and the errors.

The fixtures are written here to the published schema (LeRobot v2.1: ``meta/info.json``, ``meta/episodes.jsonl``,
``meta/tasks.jsonl``, one parquet file per episode; v3.0: ``meta/tasks.parquet``, ``meta/episodes/chunk-000/
file-000.parquet``, several episodes per data file), with tiny PNG frames, or mp4 videos written with PyAV (one
per episode in v2.1, several episodes per file in v3.0, as LeRobot lays them out), and real LIBERO-OBJECT
instructions in both of LIBERO's phrasings. No simulator and no encoder runs.
"""

from __future__ import annotations

import io
import json
import logging
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from encode_jobs import encode_frames
from PIL import Image
from synthetic_stores import ENCODE_RECORDS

from featurestore.episodes import EpisodeMeta
from featurestore.errors import InputError
from featurestore.schema import ArraySpec, TaskInfo
from featurestore.store import FeatureStore
from pipeline.cli import main
from pipeline.demos import find_demo_files, open_demo_file
from pipeline.demos.lerobot_convert import ORIENTATION_ENV, to_hdf5_frames
from pipeline.demos.lerobot_dataset import OBS_KEYS
from pipeline.demos.reader import DemoFormatError

SOUP = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
CHEESE = "pick_up_the_cream_cheese_and_place_it_in_the_basket"
# (instruction as the dataset writes it, steps): openpi's phrasing (the benchmark's task language), the BDDL
# phrasing with a capital and a period, and an instruction of no LIBERO-OBJECT task.
EPISODES = (
    ("pick up the alphabet soup and place it in the basket", 3),
    ("Pick the cream cheese and place it in the basket.", 4),
    ("fold the towel", 2),
    ("pick up the alphabet soup and place it in the basket", 2),
)


def _png(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def make_episodes(size: int = 128, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Per episode: the HDF5-orientation frames a reader should return, and the state / actions rows."""
    rng = np.random.default_rng(seed)
    out = []
    for _, steps in EPISODES:
        out.append(
            {
                "agentview_rgb": rng.integers(0, 256, (steps, size, size, 3), dtype=np.uint8),
                "eye_in_hand_rgb": rng.integers(0, 256, (steps, size, size, 3), dtype=np.uint8),
                "state": rng.normal(size=(steps, 8)).astype(np.float32),
                "actions": rng.uniform(-1, 1, (steps, 7)).astype(np.float32),
            }
        )
    return out


def _features(size: int, video: bool = False, state_shape: int = 8) -> dict:
    image = {
        "dtype": "video" if video else "image",
        "shape": [size, size, 3],
        "names": ["height", "width", "channel"],
    }
    scalar = {"shape": [1], "names": None}
    return {
        "image": image,
        "wrist_image": image,
        "state": {"dtype": "float32", "shape": [state_shape], "names": ["state"]},
        "actions": {"dtype": "float32", "shape": [7], "names": ["actions"]},
        "timestamp": {"dtype": "float32", **scalar},
        "frame_index": {"dtype": "int64", **scalar},
        "episode_index": {"dtype": "int64", **scalar},
        "index": {"dtype": "int64", **scalar},
        "task_index": {"dtype": "int64", **scalar},
    }


def _source_frames(ep: dict[str, np.ndarray], orientation: str) -> dict[str, np.ndarray]:
    """An episode's frames as the dataset holds them: turned by ``orientation`` (the inverse of the HDF5 one)."""
    return {
        "image": to_hdf5_frames(ep["agentview_rgb"], orientation, ep["agentview_rgb"].shape[1]),
        "wrist_image": to_hdf5_frames(ep["eye_in_hand_rgb"], orientation, ep["eye_in_hand_rgb"].shape[1]),
    }


def write_mp4(path: Path, frames: np.ndarray, codec: str, fps: int = 10) -> None:
    """Frames [T, H, W, 3] as an mp4 video, one frame per 1/fps s from 0 (``libx264rgb`` at crf 0: lossless;
    ``libsvtav1``: AV1 in yuv420p, LeRobot's default encoding)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fps)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "rgb24" if codec == "libx264rgb" else "yuv420p"
        stream.options = {"crf": "0"} if codec == "libx264rgb" else {"preset": "12"}
        for t, frame in enumerate(frames):
            video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            video_frame.pts = t
            for packet in stream.encode(video_frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _rows_table(
    episodes: list[dict[str, np.ndarray]], which: list[int], orientation: str, video: bool = False
) -> pa.Table:
    """Data rows of ``which`` episodes as LeRobot stores them: frames turned by ``orientation`` (the inverse of
    the HDF5 orientation), PNG bytes in {bytes, path} structs (no image columns with ``video``: the frames are
    in the mp4 files), list<float32> vectors."""
    tasks = sorted({t for t, _ in EPISODES}, key=[t for t, _ in EPISODES].index)
    cols: dict[str, list] = {
        k: []
        for k in (
            "image",
            "wrist_image",
            "state",
            "actions",
            "timestamp",
            "frame_index",
            "episode_index",
            "index",
            "task_index",
        )
    }
    start = {i: sum(n for _, n in EPISODES[:i]) for i in range(len(EPISODES))}
    if video:
        del cols["image"], cols["wrist_image"]
    for e in which:
        ep = episodes[e]
        frames = _source_frames(ep, orientation)
        for t in range(len(ep["actions"])):
            for k in ("image", "wrist_image") if not video else ():
                cols[k].append({"bytes": _png(frames[k][t]), "path": None})
            cols["state"].append(ep["state"][t].tolist())
            cols["actions"].append(ep["actions"][t].tolist())
            cols["timestamp"].append(t / 10)
            cols["frame_index"].append(t)
            cols["episode_index"].append(e)
            cols["index"].append(start[e] + t)
            cols["task_index"].append(tasks.index(EPISODES[e][0]))
    image = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    types = {
        "image": image,
        "wrist_image": image,
        "state": pa.list_(pa.float32()),
        "actions": pa.list_(pa.float32()),
        "timestamp": pa.float32(),
    }
    return pa.table({k: pa.array(v, type=types.get(k, pa.int64())) for k, v in cols.items()})


def write_lerobot(
    root: Path,
    version: str,
    episodes: list[dict[str, np.ndarray]],
    orientation: str = "rotate_180",
    video: str | None = None,
    state_shape: int = 8,
) -> Path:
    """A LeRobot dataset of ``EPISODES`` in layout ``version`` (v2.1 or v3.0); ``video``: the frames as mp4
    videos in that codec (``write_mp4``) instead of PNGs in the parquet files."""
    meta = root / "meta"
    meta.mkdir(parents=True)
    size = episodes[0]["agentview_rgb"].shape[1]
    tasks = sorted({t for t, _ in EPISODES}, key=[t for t, _ in EPISODES].index)
    v3 = version.startswith("v3")
    info = {
        "codebase_version": version,
        "robot_type": "panda",
        "total_episodes": len(EPISODES),
        "total_frames": sum(n for _, n in EPISODES),
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "fps": 10,
        "splits": {"train": f"0:{len(EPISODES)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        if v3
        else "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": (
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
            if v3
            else "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        )
        if video
        else None,
        "features": _features(size, bool(video), state_shape),
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (root / "data" / "chunk-000").mkdir(parents=True)
    if not v3:
        (meta / "tasks.jsonl").write_text(
            "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks))
        )
        (meta / "episodes.jsonl").write_text(
            "".join(
                json.dumps({"episode_index": i, "tasks": [t], "length": n}) + "\n"
                for i, (t, n) in enumerate(EPISODES)
            )
        )
        for e in range(len(EPISODES)):
            pq.write_table(
                _rows_table(episodes, [e], orientation, bool(video)),
                root / f"data/chunk-000/episode_{e:06d}.parquet",
            )
            for key, frames in _source_frames(episodes[e], orientation).items() if video else ():
                write_mp4(root / f"videos/chunk-000/{key}/episode_{e:06d}.mp4", frames, video)
        return root
    # v3.0: episodes 0-1 in file-000, 2-3 in file-001; tasks.parquet as pandas writes it (the task as its index)
    pq.write_table(
        pa.table({"task_index": list(range(len(tasks))), "__index_level_0__": tasks}), meta / "tasks.parquet"
    )
    files = {0: [0, 1], 1: [2, 3]}
    rows, start = [], 0
    for file, which in files.items():
        pq.write_table(
            _rows_table(episodes, which, orientation, bool(video)),
            root / f"data/chunk-000/file-{file:03d}.parquet",
        )
        if video:  # the file's episodes one after another, as LeRobot v3.0 concatenates them
            for key in ("image", "wrist_image"):
                frames = np.concatenate([_source_frames(episodes[e], orientation)[key] for e in which])
                write_mp4(root / f"videos/{key}/chunk-000/file-{file:03d}.mp4", frames, video)
        video_start = 0.0
        for e in which:
            n = EPISODES[e][1]
            row = {
                "episode_index": e,
                "tasks": [EPISODES[e][0]],
                "length": n,
                "data/chunk_index": 0,
                "data/file_index": file,
                "dataset_from_index": start,
                "dataset_to_index": start + n,
            }
            for key in ("image", "wrist_image") if video else ():
                row |= {
                    f"videos/{key}/chunk_index": 0,
                    f"videos/{key}/file_index": file,
                    f"videos/{key}/from_timestamp": video_start,
                    f"videos/{key}/to_timestamp": video_start + n / info["fps"],
                }
            rows.append(row)
            start += n
            video_start += n / info["fps"]
    (meta / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), meta / "episodes" / "chunk-000" / "file-000.parquet")
    return root


@pytest.fixture(scope="module")
def episodes() -> list[dict[str, np.ndarray]]:
    return make_episodes()


@pytest.fixture(scope="module")
def datasets(tmp_path_factory, episodes) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("lerobot")
    return {v: write_lerobot(base / v, v, episodes) for v in ("v2.1", "v3.0")}


# ------------------------------------------------------------------------------------------- reading
@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_both_layouts_read_to_the_hdf5_demo_arrays(datasets, episodes, version, caplog):
    with caplog.at_level(logging.WARNING, logger="pipeline.demos.lerobot_tasks"):
        found = find_demo_files(datasets[version], "libero_object")
    assert list(found) == [SOUP, CHEESE]  # suite order
    assert "1 episode(s) match no task of libero_object" in caplog.text and "fold the towel" in caplog.text
    soup = open_demo_file(found[SOUP])
    assert soup.demo_keys == ("episode_0", "episode_3") and soup.lengths == {"episode_0": 3, "episode_3": 2}
    assert soup.instruction == "pick the alphabet soup and place it in the basket"  # the BDDL's, as rollouts
    assert soup.render_lod == "full" and soup.total == 5
    demo = soup.demo("episode_3")
    want = episodes[3]
    np.testing.assert_array_equal(
        demo.obs["agentview_rgb"], want["agentview_rgb"]
    )  # back to HDF5 orientation
    np.testing.assert_array_equal(demo.obs["eye_in_hand_rgb"], want["eye_in_hand_rgb"])
    np.testing.assert_array_equal(demo.actions, want["actions"].astype(np.float64))
    assert demo.obs["agentview_rgb"].dtype == np.uint8 and demo.obs["agentview_rgb"].shape == (2, 128, 128, 3)
    cheese = open_demo_file(found[CHEESE])
    assert cheese.demo_keys == ("episode_1",) and cheese.lengths == {"episode_1": 4}


def test_v2_and_v3_give_identical_demos(datasets):
    for name in (SOUP, CHEESE):
        a = open_demo_file(find_demo_files(datasets["v2.1"], "libero_object")[name])
        b = open_demo_file(find_demo_files(datasets["v3.0"], "libero_object")[name])
        assert a.demo_keys == b.demo_keys and a.instruction == b.instruction
        for key in a.demo_keys:
            da, db = a.demo(key), b.demo(key)
            assert set(da.obs) == set(db.obs) == set(OBS_KEYS)
            for k in da.obs:
                np.testing.assert_array_equal(da.obs[k], db.obs[k])
            np.testing.assert_array_equal(da.actions, db.actions)


def test_state_maps_to_ee_pos_and_gripper_and_joints_are_zero(datasets, episodes):
    task = open_demo_file(find_demo_files(datasets["v3.0"], "libero_object")[CHEESE])
    demo = task.demo("episode_1", obs_keys=("joint_states", "gripper_states", "ee_pos", "ee_ori"))
    assert set(demo.obs) == {"joint_states", "gripper_states", "ee_pos", "ee_ori"}  # no frame decoded
    state = episodes[1]["state"].astype(np.float64)
    np.testing.assert_array_equal(demo.obs["ee_pos"], state[:, 0:3])
    np.testing.assert_array_equal(demo.obs["ee_ori"], state[:, 3:6])
    np.testing.assert_array_equal(demo.obs["gripper_states"], state[:, 6:8])
    np.testing.assert_array_equal(demo.obs["joint_states"], np.zeros((4, 7)))
    assert task.proprio_parts == ("gripper_states", "ee_pos")
    from pipeline.demos.sources import source_record

    assert source_record(task.path) == {
        "format": "lerobot",
        "proprio_parts": ["gripper_states", "ee_pos"],
        "orientation": "rotate_180",
    }


def test_frames_are_resized_to_the_env_camera_size(tmp_path):
    small = make_episodes(size=32, seed=1)
    for ep in small:  # constant-colour frames stay constant through the resize
        ep["agentview_rgb"][:] = np.array([10, 200, 30], dtype=np.uint8)
    root = write_lerobot(tmp_path / "small", "v2.1", small)
    demo = open_demo_file(find_demo_files(root, "libero_object")[SOUP]).demo("episode_0")
    assert demo.obs["agentview_rgb"].shape == (3, 128, 128, 3) == demo.obs["eye_in_hand_rgb"].shape
    assert (demo.obs["agentview_rgb"] == np.array([10, 200, 30])).all()
    up = np.asarray(
        Image.fromarray(small[0]["eye_in_hand_rgb"][0][::-1, ::-1]).resize(
            (128, 128), Image.Resampling.BILINEAR
        )
    )
    np.testing.assert_array_equal(demo.obs["eye_in_hand_rgb"][0], up[::-1, ::-1])


@pytest.mark.parametrize("orientation", ["flip_vertical", "none"])
def test_the_orientation_assumption_is_overridable(tmp_path, monkeypatch, episodes, orientation):
    root = write_lerobot(tmp_path / orientation, "v2.1", episodes, orientation=orientation)
    source = find_demo_files(root, "libero_object")[SOUP]
    monkeypatch.setenv(ORIENTATION_ENV, orientation)
    task = open_demo_file(source)
    np.testing.assert_array_equal(task.demo("episode_0").obs["agentview_rgb"], episodes[0]["agentview_rgb"])
    monkeypatch.delenv(ORIENTATION_ENV)  # the default assumption (rotate_180) reads these frames turned
    other = open_demo_file(source).demo("episode_0").obs["agentview_rgb"]
    assert not np.array_equal(other, episodes[0]["agentview_rgb"])
    monkeypatch.setenv(ORIENTATION_ENV, "sideways")
    with pytest.raises(
        InputError, match=r"MLR_IFA_LEROBOT_ORIENTATION='sideways': expected one of rotate_180"
    ):
        open_demo_file(source)


def test_a_dataset_under_data_suite_is_found_too(tmp_path, episodes):
    write_lerobot(tmp_path / "data" / "libero_object", "v3.0", episodes)
    assert list(find_demo_files(tmp_path / "data", "libero_object")) == [SOUP, CHEESE]


def test_no_matching_instruction_is_an_input_error(datasets):
    with pytest.raises(InputError, match=r"no episode's instruction matches a task of libero_goal"):
        find_demo_files(datasets["v2.1"], "libero_goal")


def test_raw_frame_loader_reads_lerobot_sources(datasets, episodes):
    from pipeline.raw_frames import HDF5FrameLoader

    source = str(find_demo_files(datasets["v3.0"], "libero_object")[CHEESE])
    loader = HDF5FrameLoader()
    obs = loader(source, "episode_1", np.array([3, 0, 3]))
    np.testing.assert_array_equal(obs["agentview_rgb"], episodes[1]["agentview_rgb"][[3, 0, 3]])
    assert obs["joint_states"].shape == (3, 7) and loader.frames_read == 3
    loader.close()
    # a store encoded elsewhere: the dataset is found under --data
    moved = source.replace(str(datasets["v3.0"]), "/elsewhere/v3.0")
    relocated = HDF5FrameLoader(datasets["v3.0"])(moved, "episode_1", np.array([1]))
    np.testing.assert_array_equal(relocated["eye_in_hand_rgb"], episodes[1]["eye_in_hand_rgb"][[1]])


# ------------------------------------------------------------------------------------------- stores
def _write_hdf5_task(data_dir: Path, name: str) -> Path:
    from synthetic_demos import write_demo_file

    return write_demo_file(data_dir / "libero_object" / f"{name}_demo.hdf5", demos=1, seed=0, steps=3)


def test_a_store_records_the_parts_and_refuses_mixing_with_hdf5(datasets, tmp_path):
    from pipeline.source_tasks import demo_format_of, resolve_tasks
    from train.protocols import DemoCounts

    store_path = str(tmp_path / "frames.zarr")
    encode_frames(str(datasets["v2.1"]), "libero_object", [SOUP], store_path, DemoCounts(None, None))
    store = FeatureStore.open(store_path)
    assert store.attrs["proprio_parts"] == ["gripper_states", "ee_pos"]
    assert store.attrs["demo_format"] == {"format": "lerobot", "orientation": "rotate_180"}
    assert list(store.episodes().demo_key) == ["episode_0", "episode_3"]
    proprio = store.load("proprio")
    assert (
        proprio.shape == (5, 12) and not proprio[:, :7].any() and proprio[:, 7:].any()
    )  # joints zero-filled
    src = next(iter(store.sources))
    assert src.endswith(f"#libero_object/{SOUP}") and len(store.sources[src]) == 64
    from featurestore.verify import verify

    assert verify(store) == []  # the attributes are sealed by the store's digests

    hdf5_dir = tmp_path / "hdf5"
    _write_hdf5_task(hdf5_dir, SOUP)
    with pytest.raises(
        InputError, match=r"holds lerobot \(proprio parts gripper_states, ee_pos.*these are hdf5"
    ):
        encode_frames(str(hdf5_dir), "libero_object", [SOUP], store_path, DemoCounts(None, None))
    mixed = resolve_tasks(str(hdf5_dir), "libero_object", [SOUP]) + resolve_tasks(
        str(datasets["v2.1"]), "libero_object", [CHEESE]
    )
    with pytest.raises(InputError, match=r"demonstrations of different formats in one job: hdf5 .*lerobot"):
        demo_format_of(mixed)


def test_an_hdf5_store_refuses_lerobot_demos(datasets, tmp_path):
    from train.protocols import DemoCounts

    hdf5_dir = tmp_path / "hdf5"
    _write_hdf5_task(hdf5_dir, SOUP)
    store_path = str(tmp_path / "frames.zarr")
    encode_frames(str(hdf5_dir), "libero_object", [SOUP], store_path, DemoCounts(None, None))
    store = FeatureStore.open(store_path)
    assert store.attrs["proprio_parts"] == ["joint_states", "gripper_states", "ee_pos"]
    assert store.attrs["demo_format"] == {"format": "hdf5"}
    with pytest.raises(InputError, match=r"holds hdf5 .*these are lerobot"):
        encode_frames(str(datasets["v3.0"]), "libero_object", [SOUP], store_path, DemoCounts(None, None))


def test_latents_of_a_front_reading_joints_are_refused():
    from pipeline.source_tasks import refuse_missing_parts

    with pytest.raises(InputError, match=r"reads joint_states.*--state-inputs gripper_states,ee_pos"):
        refuse_missing_parts(("joint_states", "gripper_states"), ["gripper_states", "ee_pos"], "policy.pt")
    refuse_missing_parts(("gripper_states", "ee_pos"), ["gripper_states", "ee_pos"], "policy.pt")


def _backbone_store(path: Path, parts: list[str] | None) -> FeatureStore:
    rng = np.random.default_rng(0)
    feature = (112, 8, 8)
    attrs = {"kind": "backbone", **ENCODE_RECORDS, **({"proprio_parts": parts} if parts else {})}
    store = FeatureStore.create(
        path,
        {
            "backbone/agentview": ArraySpec(feature, "float16"),
            "backbone/eye_in_hand": ArraySpec(feature, "float16"),
            "proprio": ArraySpec((12,), "float32"),
            "actions": ArraySpec((7,), "float32"),
        },
        attrs,
        fingerprint="test",
        language_dim=384,
    )
    task = store.add_task(TaskInfo(SOUP, "libero_object", "pick the alphabet soup", "base"), np.zeros(384))
    n = 6
    store.append_episode(
        EpisodeMeta(task, n, "x", "episode_0"),
        {
            "backbone/agentview": rng.random((n, *feature)).astype(np.float16),
            "backbone/eye_in_hand": rng.random((n, *feature)).astype(np.float16),
            "proprio": rng.normal(size=(n, 12)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (n, 7)).astype(np.float32),
        },
    )
    return store


def test_pretraining_refuses_state_inputs_the_store_lacks(tmp_path, monkeypatch):
    import dataclasses
    from types import SimpleNamespace

    import train.pretrain
    from train.config import preset
    from train.pretrain import check_state_inputs, pretrain

    # the refusal comes before any training; a stand-in policy spares loading the encoders
    monkeypatch.setattr(train.pretrain, "Policy", lambda config: SimpleNamespace(train=lambda: None))
    store = _backbone_store(tmp_path / "b.zarr", ["gripper_states", "ee_pos"])
    config = preset("tiny")  # state.inputs: joint_states, gripper_states
    with pytest.raises(InputError, match=r"have no joint_states .*pass --state-inputs gripper_states,ee_pos"):
        pretrain(config, store, [0], tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "policy.pt").exists()
    check_state_inputs(store, ("gripper_states", "ee_pos"))
    state = dataclasses.replace(config.state, inputs=("gripper_states", "ee_pos"))
    assert dataclasses.replace(config, state=state).state.inputs == ("gripper_states", "ee_pos")
    check_state_inputs(_backbone_store(tmp_path / "hdf5.zarr", None), config.state.inputs)  # HDF5: all


# ------------------------------------------------------------------------------------------- inspect
def test_inspect_a_lerobot_directory(datasets, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "300")  # rich wraps table cells to the terminal
    sheet = tmp_path / "sheet.png"
    rc = main(
        [
            "inspect",
            str(datasets["v3.0"]),
            "--suite",
            "libero_object",
            "--contact-sheet",
            str(sheet),
            "--demo",
            "episode_1",
            "--frames",
            "3",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    for text in (
        "LeRobot v3.0",
        "episodes",
        "libero_object/" + SOUP[:20],
        "none: skipped",
        "gripper_states, ee_pos",
        "rotate_180",
        "fold the towel",
        "gripper",
    ):
        assert text in out, text
    image = np.asarray(Image.open(sheet))
    assert image.shape == (256, 3 * 128, 3)


def test_inspect_without_a_suite_matches_every_suite(datasets, capsys):
    assert main(["inspect", str(datasets["v2.1"])]) == 0
    assert "LeRobot v2.1" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------- errors
def _edit_info(root: Path, **changes) -> None:
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    for key, value in changes.items():
        if value is None:
            info.pop(key, None)
        else:
            info[key] = value
    path.write_text(json.dumps(info))


@pytest.fixture
def copy(datasets, tmp_path):
    import shutil

    def make(version: str) -> Path:
        return Path(shutil.copytree(datasets[version], tmp_path / version))

    return make


def test_missing_info_json_is_named(copy):
    root = copy("v2.1")
    (root / "meta" / "info.json").unlink()
    with pytest.raises(InputError, match=r"meta/info.json: missing"):
        find_demo_files(root, "libero_object")


def test_unknown_codebase_version(copy):
    root = copy("v2.1")
    _edit_info(root, codebase_version="v1.6")
    with pytest.raises(
        InputError, match=r"codebase_version 'v1.6' is not supported \(reads v2.0, v2.1, v3.0\)"
    ):
        find_demo_files(root, "libero_object")


def test_a_missing_data_path_template_is_named(copy):
    root = copy("v3.0")
    _edit_info(root, data_path=None)
    with pytest.raises(InputError, match=r"info.json: no 'data_path'"):
        find_demo_files(root, "libero_object")


@pytest.mark.parametrize(
    ("drop", "message"),
    [
        ("state", r"no state feature \(looked for state, observation.state"),
        ("actions", r"no actions feature"),
        ("wrist_image", r"no wrist \(eye-in-hand\) image feature"),
    ],
)
def test_a_missing_feature_is_named(copy, drop, message):
    root = copy("v3.0")
    info = json.loads((root / "meta" / "info.json").read_text())
    del info["features"][drop]
    _edit_info(root, features=info["features"])
    with pytest.raises(InputError, match=message):
        find_demo_files(root, "libero_object")


def test_wrong_shapes_are_named(copy, tmp_path):
    root = copy("v2.1")
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["state"]["shape"] = [7]
    _edit_info(root, features=info["features"])
    with pytest.raises(InputError, match=r"feature 'state' has shape \[7\], expected \[8\]"):
        find_demo_files(root, "libero_object")
    # rows narrower than the declared shape
    bad = write_lerobot(tmp_path / "narrow", "v2.1", make_episodes(), state_shape=8)
    table = pq.read_table(bad / "data/chunk-000/episode_000000.parquet")
    narrow = pa.array([r[:5] for r in table.column("state").to_pylist()], type=pa.list_(pa.float32()))
    pq.write_table(
        table.set_column(table.schema.get_field_index("state"), "state", narrow),
        bad / "data/chunk-000/episode_000000.parquet",
    )
    source = find_demo_files(bad, "libero_object")[SOUP]
    with pytest.raises(DemoFormatError, match=r"episode_0: feature 'state' rows are not 8 wide"):
        open_demo_file(source).demo("episode_0")


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_video_layouts_read_to_the_hdf5_demo_arrays(tmp_path, episodes, version):
    """Frames in mp4 files (lossless here, so exact): each row's frame found by its timestamp, in v3.0 from the
    episode's span of a file that holds two episodes; inspect reports the videos."""
    root = write_lerobot(tmp_path / version, version, episodes, video="libx264rgb")
    sources = find_demo_files(root, "libero_object")
    soup = open_demo_file(sources[SOUP])
    for key, e in (("episode_0", 0), ("episode_3", 3)):  # v3.0: episode 3 starts 0.2 s into file-001
        demo = soup.demo(key)
        for k in ("agentview_rgb", "eye_in_hand_rgb"):
            np.testing.assert_array_equal(demo.obs[k], episodes[e][k])
    cheese = open_demo_file(sources[CHEESE]).demo("episode_1")  # v3.0: 0.3 s into file-000
    np.testing.assert_array_equal(cheese.obs["agentview_rgb"], episodes[1]["agentview_rgb"])
    assert main(["inspect", str(root), "--suite", "libero_object"]) == 0


def test_av1_videos_as_lerobot_writes_them_decode_to_the_right_frames(tmp_path):
    """AV1 (yuv420p, lossy) as LeRobot encodes by default: smooth frames come back within a few levels, each
    nearer its own frame than its neighbours."""
    ramp = np.linspace(0, 255, 128)[None, :, None]
    smooth = []
    for e, (_, steps) in enumerate(EPISODES):
        frames = np.stack(
            [np.broadcast_to((ramp + 40 * t + 60 * e) % 256, (128, 128, 3)) for t in range(steps)]
        )
        smooth.append(
            {
                "agentview_rgb": frames.astype(np.uint8),
                "eye_in_hand_rgb": frames[:, ::-1].astype(np.uint8),
                "state": np.zeros((steps, 8), np.float32),
                "actions": np.zeros((steps, 7), np.float32),
            }
        )
    root = write_lerobot(tmp_path / "av1", "v3.0", smooth, video="libsvtav1")
    demo = open_demo_file(find_demo_files(root, "libero_object")[CHEESE]).demo("episode_1")
    want = smooth[1]["agentview_rgb"].astype(float)
    got = demo.obs["agentview_rgb"].astype(float)
    errors = np.abs(got[:, None] - want[None]).mean(axis=(2, 3, 4))  # [decoded, wanted]
    assert np.diag(errors).max() < 6
    assert (errors.argmin(axis=1) == np.arange(len(want))).all()


def test_a_video_shorter_than_its_table_or_missing_is_named(tmp_path, episodes):
    root = write_lerobot(tmp_path / "short", "v2.1", episodes, video="libx264rgb")
    path = root / "videos/chunk-000/image/episode_000000.mp4"
    write_mp4(path, _source_frames(episodes[0], "rotate_180")["image"][:2], "libx264rgb")
    source = find_demo_files(root, "libero_object")[SOUP]
    with pytest.raises(
        DemoFormatError, match=r"episode_000000.mp4: no frame within 50 ms of timestamp 0.200 s"
    ):
        open_demo_file(source).demo("episode_0")
    path.unlink()
    with pytest.raises(
        DemoFormatError, match=r"episode_000000.mp4: missing video file \(episode_0, feature 'image'"
    ):
        open_demo_file(source).demo("episode_0")
    open_demo_file(source).check_finite(["episode_0"], [])  # the float features need no frames


def test_video_features_without_a_video_path_are_named(tmp_path, episodes):
    root = write_lerobot(tmp_path / "video", "v3.0", episodes, video="libx264rgb")
    _edit_info(root, video_path=None)
    with pytest.raises(
        InputError, match=r"'image', 'wrist_image' are stored as video but there is no 'video_path'"
    ):
        find_demo_files(root, "libero_object")


def test_missing_metadata_and_data_files_are_named(copy):
    v2 = copy("v2.1")
    (v2 / "meta" / "episodes.jsonl").unlink()
    with pytest.raises(InputError, match=r"meta/episodes.jsonl: missing"):
        find_demo_files(v2, "libero_object")
    v3 = copy("v3.0")
    (v3 / "meta" / "tasks.parquet").unlink()
    with pytest.raises(InputError, match=r"meta/tasks.parquet: missing"):
        find_demo_files(v3, "libero_object")
    from pipeline.source_tasks import resolve_tasks

    with pytest.raises(InputError, match=r"meta/tasks.parquet: missing"):  # not "no demo files for suite(s)"
        resolve_tasks(str(v3), "libero_object", [])
    assert (
        main(
            [
                "encode",
                "--kind",
                "backbone",
                "--preset",
                "tiny",
                "--data",
                str(v3),
                "--store",
                str(v3.parent / "s.zarr"),
                "--suite",
                "libero_object",
                "--workers",
                "0",
            ]
        )
        == 2
    )


def test_a_missing_data_file_is_named(copy):
    root = copy("v3.0")
    source = find_demo_files(root, "libero_object")[SOUP]
    (root / "data/chunk-000/file-001.parquet").unlink()
    with pytest.raises(InputError, match=r"file-001.parquet: missing data file of episode 3"):
        open_demo_file(source).demo("episode_3")
    with pytest.raises(DemoFormatError, match=r"no demo 'episode_9'"):
        open_demo_file(source).demo("episode_9")


def test_non_finite_actions_are_refused_naming_episode_and_feature(tmp_path):
    eps = make_episodes()
    eps[0]["actions"][1, 2] = np.nan
    root = write_lerobot(tmp_path / "nan", "v2.1", eps)
    task = open_demo_file(find_demo_files(root, "libero_object")[SOUP])
    with pytest.raises(DemoFormatError, match=r"episode_0: dataset 'actions' holds non-finite values"):
        task.check_finite(["episode_0"], ["actions"])


def test_pipeline_run_passes_state_inputs_to_pretraining(datasets):
    from pipeline.run import RunConfig, plan_stages

    stages = plan_stages(RunConfig(data=str(datasets["v2.1"]), state_inputs="gripper_states,ee_pos"))
    pretrain = next(s for s in stages if s.name == "pretrain")
    assert pretrain.config.policy.state.inputs == ("gripper_states", "ee_pos")
    default = next(s for s in plan_stages(RunConfig()) if s.name == "pretrain")
    assert default.config.policy.state.inputs == ("joint_states", "gripper_states")  # the preset's
    with pytest.raises(InputError, match=r"--state-inputs"):
        RunConfig(state_inputs="joint_angles")


def test_a_store_refuses_frames_read_under_another_orientation(tmp_path):
    from pipeline.source_tasks import check_demo_format

    lerobot = {
        "format": "lerobot",
        "proprio_parts": ["gripper_states", "ee_pos"],
        "orientation": "rotate_180",
    }
    hdf5 = _backbone_store(tmp_path / "hdf5.zarr", None)  # the records of an HDF5 store
    with pytest.raises(
        InputError, match=r"holds hdf5 \(proprio parts joint_states, gripper_states, ee_pos\)"
    ):
        check_demo_format(hdf5, lerobot)
    with pytest.raises(InputError, match=r"frames assumed flip_vertical"):  # another orientation assumption
        fresh = FeatureStore.create(
            tmp_path / "new.zarr",
            {"actions": ArraySpec((7,), "float32")},
            {},
            fingerprint="t",
            language_dim=1,
        )
        check_demo_format(fresh, lerobot)
        check_demo_format(fresh, {**lerobot, "orientation": "flip_vertical"})


def test_an_instruction_two_tasks_share_is_skipped_with_its_own_warning(tmp_path, caplog):
    eps = make_episodes(size=16)
    root = write_lerobot(tmp_path / "l90", "v2.1", eps)
    lines = (root / "meta" / "episodes.jsonl").read_text().splitlines()
    row = json.loads(lines[2])
    row["tasks"] = ["open the top drawer of the cabinet"]  # LIBERO-90: KITCHEN_SCENE1 and others
    lines[2] = json.dumps(row)
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    with (
        caplog.at_level(logging.WARNING, logger="pipeline.demos.lerobot_tasks"),
        pytest.raises(InputError, match=r"no episode's instruction matches a task of libero_90"),
    ):
        find_demo_files(root, "libero_90")
    assert "1 episode(s) carry an instruction several tasks of libero_90 share" in caplog.text
