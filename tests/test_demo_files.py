"""LIBERO HDF5 demo files: reader validation, resumable writer, generated files vs the official layout, replay."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from featurestore.errors import InputError
from pipeline.demos import DemoFileWriter, DemoFormatError, Episode, find_demo_files, open_demo_file
from pipeline.demos.writer import partial_path

TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"


def _demo_arrays(t: int, rng: np.random.Generator, state_dim: int = 110) -> dict[str, np.ndarray]:
    marks = np.zeros(t, dtype=np.uint8)
    marks[-1:] = 1
    return {
        "actions": rng.uniform(-1, 1, (t, 7)),
        "states": rng.normal(size=(t, state_dim)),
        "robot_states": rng.normal(size=(t, 9)),
        "rewards": marks,
        "dones": marks.copy(),
        "obs/agentview_rgb": rng.integers(0, 255, (t, 128, 128, 3), dtype=np.uint8),
        "obs/eye_in_hand_rgb": rng.integers(0, 255, (t, 128, 128, 3), dtype=np.uint8),
        "obs/joint_states": rng.normal(size=(t, 7)),
        "obs/gripper_states": rng.normal(size=(t, 2)),
        "obs/ee_states": rng.normal(size=(t, 6)),
        "obs/ee_pos": rng.normal(size=(t, 3)),
        "obs/ee_ori": rng.normal(size=(t, 3)),
    }


def write_official_file(path: Path, lengths=(6, 4)) -> Path:
    """A file laid out as LIBERO's released datasets are (scripts/create_dataset.py), built by hand."""
    rng = np.random.default_rng(0)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Floor_Manipulation"
        data.attrs["problem_info"] = json.dumps(
            {
                "problem_name": "libero_floor_manipulation",
                "domain_name": "robosuite",
                "language_instruction": "pick the alphabet soup and place it in the basket",
            }
        )
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["bddl_file_name"] = f"libero/libero/bddl_files/libero_object/{TASK}.bddl"
        data.attrs["env_args"] = json.dumps(
            {"type": 1, "env_name": "Libero_Floor_Manipulation", "env_kwargs": {}}
        )
        for i, t in enumerate(lengths):
            g = data.create_group(f"demo_{i}")
            for key, arr in _demo_arrays(t, rng).items():
                g.create_dataset(key, data=arr)
            g.attrs["num_samples"] = t
            g.attrs["model_file"] = "<mujoco/>"
            g.attrs["init_state"] = g["states"][0]
        data.attrs["num_demos"] = len(lengths)
        data.attrs["total"] = sum(lengths)
    return path


@pytest.fixture
def official(tmp_path: Path) -> Path:
    return write_official_file(tmp_path / "libero_object" / f"{TASK}_demo.hdf5")


def test_reads_official_layout(official: Path):
    df = open_demo_file(official)
    assert df.task_name == TASK
    assert df.instruction == "pick the alphabet soup and place it in the basket"
    assert (
        df.demo_keys == ("demo_0", "demo_1") and df.lengths == {"demo_0": 6, "demo_1": 4} and df.total == 10
    )
    demo = df.demo("demo_1")
    assert len(demo) == 4 and demo.obs["agentview_rgb"].shape == (4, 128, 128, 3)
    with h5py.File(official) as f:
        np.testing.assert_array_equal(demo.actions, f["data/demo_1/actions"][()])
        np.testing.assert_array_equal(demo.init_state, f["data/demo_1/states"][0])
    assert set(df.demo("demo_0", obs_keys=["joint_states"]).obs) == {"joint_states"}
    with pytest.raises(DemoFormatError, match="no demo 'demo_7'"):
        df.demo("demo_7")


def _mutate(path: Path, fn) -> Path:
    with h5py.File(path, "a") as f:
        fn(f)
    return path


def _replace(f: h5py.File, key: str, arr: np.ndarray) -> None:
    del f[key]
    f.create_dataset(key, data=arr)


def _empty_demo(f: h5py.File) -> None:
    g = f["data/demo_1"]
    for key in list(_demo_arrays(1, np.random.default_rng(0))):
        shape = g[key].shape
        _replace(f, f"data/demo_1/{key}", np.zeros((0, *shape[1:]), dtype=g[key].dtype))
    del g.attrs["num_samples"]


MALFORMED = {
    "no data group": (lambda f: f.move("data", "stuff"), "missing group 'data'"),
    "no problem_info": (
        lambda f: f["data"].attrs.__delitem__("problem_info"),
        "missing attribute 'problem_info'",
    ),
    "bad problem_info": (lambda f: f["data"].attrs.__setitem__("problem_info", "{oops"), "not valid JSON"),
    "missing actions": (lambda f: f.__delitem__("data/demo_1/actions"), "demo_1: missing dataset 'actions'"),
    "missing image": (
        lambda f: f.__delitem__("data/demo_0/obs/eye_in_hand_rgb"),
        "demo_0: missing dataset 'obs/eye_in_hand_rgb'",
    ),
    "wrong shape": (
        lambda f: _replace(f, "data/demo_0/obs/joint_states", np.zeros((6, 6))),
        "demo_0: 'obs/joint_states' has shape \\(6, 6\\), expected \\(T, 7\\)",
    ),
    "wrong image dtype": (
        lambda f: _replace(f, "data/demo_1/obs/agentview_rgb", np.zeros((4, 128, 128, 3), np.float32)),
        "demo_1: 'obs/agentview_rgb' has dtype float32, expected uint8",
    ),
    "wrong action dtype": (
        lambda f: _replace(f, "data/demo_1/actions", np.zeros((4, 7), np.int64)),
        "demo_1: 'actions' has dtype int64, expected float",
    ),
    "empty demo": (_empty_demo, "demo_1: empty demo"),
    "mismatched lengths": (
        lambda f: _replace(f, "data/demo_0/obs/gripper_states", np.zeros((5, 2))),
        "demo_0: mismatched lengths: 'obs/gripper_states' has 5 steps, actions have 6",
    ),
    "num_samples mismatch": (
        lambda f: f["data/demo_0"].attrs.__setitem__("num_samples", 9),
        "demo_0: attribute num_samples=9",
    ),
    "num_demos mismatch": (lambda f: f["data"].attrs.__setitem__("num_demos", 3), "num_demos=3 but 2 demos"),
    "bad demo name": (lambda f: f.move("data/demo_1", "data/demo_x"), "bad demo group name 'demo_x'"),
    "no demos": (lambda f: [f.__delitem__(f"data/demo_{i}") for i in (0, 1)], "no demo_<i> groups"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_file_errors_name_file_demo_key(official: Path, case: str):
    fn, message = MALFORMED[case]
    _mutate(official, fn)
    with pytest.raises(DemoFormatError, match=message) as err:
        open_demo_file(official)
    assert str(official) in str(err.value)


def test_unreadable_and_missing_files(tmp_path: Path):
    junk = tmp_path / "junk_demo.hdf5"
    junk.write_text("not hdf5")
    with pytest.raises(DemoFormatError, match="not a readable HDF5 file"):
        open_demo_file(junk)
    with pytest.raises(DemoFormatError, match="no such file"):
        open_demo_file(tmp_path / "absent_demo.hdf5")


def test_find_demo_files_in_suite_order(tmp_path: Path):
    from featurestore.errors import InputError
    from sim.envs import suite_tasks

    names = [t.name for t in suite_tasks("libero_object")]
    for n in (names[3], names[0], "zzz_extra"):
        write_official_file(tmp_path / "libero_object" / f"{n}_demo.hdf5", lengths=(2,))
    found = find_demo_files(tmp_path, "libero_object")
    assert list(found) == [names[0], names[3], "zzz_extra"]
    with pytest.raises(InputError, match="no demo folder"):
        find_demo_files(tmp_path, "libero_goal")


def _episode(t: int, seed: int) -> Episode:
    a = _demo_arrays(t, np.random.default_rng(seed))
    return Episode(
        obs={k[4:]: v for k, v in a.items() if k.startswith("obs/")},
        actions=a["actions"],
        states=a["states"],
        robot_states=a["robot_states"],
        model_file="<mujoco/>",
        meta={"attempt": seed},
    )


def test_writer_resumes_partial_and_publishes_atomically(tmp_path: Path):
    final = tmp_path / "libero_object" / f"{TASK}_demo.hdf5"
    header = {"problem_info": {"language_instruction": "pick it", "problem_name": "p", "domain_name": "d"}}
    w = DemoFileWriter(final, header)
    w.append(_episode(5, 0))
    w.close()  # interrupted before finish: nothing under the final name
    assert not final.exists() and partial_path(final).exists()
    with h5py.File(partial_path(final), "a") as f:  # a demo cut off mid-write (no num_samples yet)
        f["data"].create_group("demo_1").create_dataset("actions", data=np.zeros((3, 7)))
    w = DemoFileWriter(final, header)
    assert w.num_demos == 1 and w.episode_meta() == [{"attempt": 0}]
    assert w.append(_episode(3, 1)) == "demo_1"
    w.finish()
    assert final.exists() and not partial_path(final).exists()
    df = open_demo_file(final)
    assert df.lengths == {"demo_0": 5, "demo_1": 3} and df.attrs["num_demos"] == 2 and df.attrs["total"] == 8
    demo = df.demo("demo_1")
    np.testing.assert_array_equal(demo.obs["agentview_rgb"], _episode(3, 1).obs["agentview_rgb"])
    np.testing.assert_array_equal(demo.rewards, [0, 0, 1])
    assert demo.rewards.dtype == np.uint8 and demo.actions.dtype == np.float64


def test_writer_refuses_to_resume_a_partial_made_with_other_data_settings(tmp_path: Path):
    from pipeline.demos.writer import GENERATION_ATTR

    final = tmp_path / "libero_object" / f"{TASK}_demo.hdf5"

    def header(lod: str, workers: int) -> dict:
        generation = {"render_lod": lod, "config": {"env": {"camera_size": 128}, "workers": workers}}
        return {GENERATION_ATTR: json.dumps(generation)}

    w = DemoFileWriter(final, header("fast@1", workers=1))
    w.append(_episode(4, 0))
    w.close()
    w = DemoFileWriter(final, header("fast@1", workers=2))  # settings that do not change a demo: resumed
    assert w.num_demos == 1
    w.close()
    with pytest.raises(InputError, match=r"\.partial: its demos were generated with other render_lod"):
        DemoFileWriter(final, header("fast@2", workers=1))
    assert json.loads(_partial_attrs(partial_path(final))[GENERATION_ATTR])["render_lod"] == "fast@1"


def _fake_attempts(monkeypatch: pytest.MonkeyPatch, fail: set[tuple[int, int]], before=None) -> None:
    """``generate_demos``'s attempts without a simulator: a 4-step random episode, or a failure for the
    (task, attempt) pairs in ``fail``; ``before(attempt)`` is called first."""
    from pipeline.demos import generate

    def run_attempt(attempt: generate.Attempt, env_config: object) -> generate.AttemptResult:
        if before is not None:
            before(attempt)
        if (attempt.task_index, attempt.attempt) in fail:
            return generate.AttemptResult(attempt, False, 7, 9, 0.5, "expert gave up")
        return generate.AttemptResult(attempt, True, 4, 6, 0.5, None, _episode(4, attempt.attempt))

    monkeypatch.setattr(generate, "run_attempt", run_attempt)


def test_demos_summary_holds_a_finished_task_before_the_command_ends(tmp_path: Path, monkeypatch):
    """Issue 42: a task's summary entry is on disk once the task is finished, so a `pipeline demos` killed
    while the next task runs keeps its attempt statistics (its file is complete); the end adds the run record."""
    from pipeline.demos.generate import SUMMARY_NAME, Attempt, DemoGenConfig, generate_demos
    from sim.envs import suite_tasks

    path = tmp_path / "libero_object" / SUMMARY_NAME
    on_disk: list[dict] = []  # the summary file as the first attempt of task 1 (of 0, 1) starts

    def read_summary(attempt: Attempt) -> None:
        if attempt.task_index == 1 and not on_disk:
            on_disk.append(json.loads(path.read_text()))

    _fake_attempts(monkeypatch, fail={(0, 1)}, before=read_summary)
    summary = generate_demos(DemoGenConfig("libero_object", (0, 1), str(tmp_path), per_task=2))
    first, second = (t.name for t in suite_tasks("libero_object")[:2])
    assert [on_disk[0]["tasks"].keys(), on_disk[0]["runs"]] == [{first}, []]  # task 1 only, no run yet
    assert on_disk[0]["tasks"][first] == summary["tasks"][first]
    assert summary["tasks"][first]["status"] == "done" and summary["tasks"][first]["attempts"] == 3
    assert [f["attempt"] for f in summary["tasks"][first]["failures"]] == [1]
    final = json.loads(path.read_text())
    assert final["tasks"] == summary["tasks"] and len(final["runs"]) == 1
    assert final["runs"][0]["attempts"] == 5 and set(final) == {"suite", "tasks", "runs"}


def test_demos_resume_publishes_a_partial_that_holds_every_demo(tmp_path: Path, monkeypatch):
    """A command killed after a task's last demo was written but before its file was published (another
    attempt of it still in flight): the rerun publishes the partial file without running an attempt."""
    from pipeline.demos import generate
    from sim.envs import suite_tasks

    cfg = generate.DemoGenConfig("libero_object", (0,), str(tmp_path), per_task=2)
    spec = suite_tasks("libero_object")[0]
    final = tmp_path / "libero_object" / f"{spec.name}_demo.hdf5"
    w = DemoFileWriter(final, generate._header(spec, cfg))
    for attempt in range(2):
        w.append(_episode(4, attempt))
    w.close()

    def no_attempt(attempt: generate.Attempt) -> None:
        raise AssertionError(f"ran {attempt}")

    _fake_attempts(monkeypatch, fail=set(), before=no_attempt)
    summary = generate.generate_demos(cfg)
    assert summary["tasks"][spec.name]["status"] == "done" and summary["tasks"][spec.name]["kept"] == 2
    assert open_demo_file(final).num_demos == 2 and not partial_path(final).exists()


def _partial_attrs(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        return dict(f["data"].attrs)


def _layout(path: Path) -> tuple[set[str], set[str], dict[str, tuple]]:
    """(data attrs, demo_0 attrs, {dataset path: (dtype, trailing shape)}) of a demo file."""
    with h5py.File(path) as f:
        datasets: dict[str, tuple] = {}
        f["data/demo_0"].visititems(
            lambda k, v: (
                datasets.__setitem__(k, (v.dtype, v.shape[1:])) if isinstance(v, h5py.Dataset) else None
            )
        )
        return set(f["data"].attrs), set(f["data/demo_0"].attrs), datasets


@pytest.mark.sim
def test_generated_file_matches_official_layout(tiny_demo_dir: Path, tmp_path: Path):
    from sim.envs import suite_tasks

    generated = find_demo_files(tiny_demo_dir, "libero_object")[suite_tasks("libero_object")[0].name]
    official = write_official_file(tmp_path / "official_demo.hdf5")
    g_data, g_demo, g_sets = _layout(generated)
    o_data, o_demo, o_sets = _layout(official)
    assert o_data <= g_data and o_demo <= g_demo
    assert g_sets.keys() == o_sets.keys()
    for key, (dtype, trailing) in o_sets.items():
        assert g_sets[key][0] == dtype, key
        assert g_sets[key][1] == trailing or key == "states", key
    df = open_demo_file(generated)
    assert df.num_demos == 2 and df.instruction == "pick the alphabet soup and place it in the basket"
    info = json.loads(df.attrs["problem_info"])
    assert set(info) == {"language_instruction", "problem_name", "domain_name"}
    assert df.attrs["macros_image_convention"] == "opengl" and df.attrs["total"] == df.total
    summary = json.loads((tiny_demo_dir / "libero_object" / "demos_summary.json").read_text())
    entry = summary["tasks"][df.task_name]
    assert entry["kept"] == 2 and entry["attempts"] >= 2 and entry["env_steps"] > df.total


@pytest.mark.sim
def test_demo_replays_open_loop_to_success(tiny_demo_dir: Path):
    from sim.envs import EnvConfig, make_env

    path = next(iter(find_demo_files(tiny_demo_dir, "libero_object").values()))
    df = open_demo_file(path)
    demo = df.demo("demo_0", obs_keys=["joint_states"])
    with make_env("libero_object", df.task_name, EnvConfig(cameras=False)) as env:
        env.reset_to_state(demo.init_state)
        np.testing.assert_allclose(env.sim_state(), demo.states[0])
        successes = [env.step(a)[1] for a in demo.actions]
    assert successes[-1] and not any(successes[:-20])


@pytest.mark.sim
def test_rerun_skips_complete_file_and_inspect(tiny_demo_dir: Path, tmp_path: Path, capsys):
    from pipeline.cli import main
    from pipeline.demos.generate import DemoGenConfig, generate_demos

    path = next(iter(find_demo_files(tiny_demo_dir, "libero_object").values()))
    mtime = path.stat().st_mtime_ns
    summary = generate_demos(DemoGenConfig("libero_object", (0,), str(tiny_demo_dir), per_task=2))
    assert next(iter(summary["tasks"].values()))["status"] == "skipped (complete)"
    assert path.stat().st_mtime_ns == mtime
    png = tmp_path / "sheet.png"
    assert main(["inspect", str(path), "--contact-sheet", str(png), "--frames", "4"]) == 0
    out = capsys.readouterr().out
    assert "pick the alphabet soup" in out and "gripper" in out
    import imageio.v3 as iio

    assert iio.imread(png).shape == (256, 4 * 128, 3)
    assert main(["demos", "--suite", "libero_10", "--tasks", "0", "--out", str(tmp_path)]) == 2  # unsupported


@pytest.mark.sim
def test_demos_past_the_fixed_states_start_from_sampled_placements(tmp_path: Path):
    """With the fixed init states used up (offset 49 of 50), the next demo starts from a placement drawn by
    LIBERO's samplers, never from a state below the offset (evaluation's), and records where it started."""
    from pipeline.demos.generate import DemoGenConfig, generate_demos
    from pipeline.demos.writer import EPISODE_ATTR

    summary = generate_demos(
        DemoGenConfig(
            suite="libero_object", tasks=(0,), out=str(tmp_path), per_task=2, seed=0, init_offset=49
        )
    )
    assert next(iter(summary["tasks"].values()))["status"] == "done"
    path = next(iter(find_demo_files(tmp_path, "libero_object").values()))
    with h5py.File(path, "r") as f:
        metas = [json.loads(f["data"][k].attrs[EPISODE_ATTR]) for k in ("demo_0", "demo_1")]
        starts = [np.asarray(f["data"][k].attrs["init_state"]) for k in ("demo_0", "demo_1")]
    assert [(m["placement"], m["init_index"]) for m in metas] == [("fixed", 49), ("sampled", None)]
    from sim.envs import resolve_task

    fixed = resolve_task("libero_object", 0).init_states()
    assert np.abs(fixed[:, 10:] - starts[1][10:]).max(axis=1).min() > 1e-3  # objects placed anew


@pytest.mark.sim
def test_pushed_demo_records_expert_labels_and_its_executed_actions(tmp_path: Path):
    """With pushes on, `actions` are the expert's labels and `executed_actions` what the env ran: they differ
    exactly on the recorded pushes, by the push vector, in translation only."""
    from pipeline.demos.generate import DemoGenConfig, generate_demos
    from pipeline.demos.perturb import PushConfig
    from pipeline.demos.writer import EPISODE_ATTR

    push = PushConfig(rate=0.1, magnitude=0.5)
    summary = generate_demos(
        DemoGenConfig(suite="libero_object", tasks=(0,), out=str(tmp_path), per_task=1, seed=0, push=push)
    )
    assert next(iter(summary["tasks"].values()))["status"] == "done"
    path = next(iter(find_demo_files(tmp_path, "libero_object").values()))
    with h5py.File(path, "r") as f:
        g = f["data"]["demo_0"]
        labels, executed, states = g["actions"][:], g["executed_actions"][:], g["states"][:]
        meta = json.loads(g.attrs[EPISODE_ATTR])
        generation = json.loads(f["data"].attrs["mlr_ifa_generation"])
    assert generation["config"]["push"] == {"rate": 0.1, "min_steps": 4, "max_steps": 10, "magnitude": 0.5}
    pushed = np.any(labels != executed, axis=1)
    assert pushed.sum() == meta["pushed_steps"] > 0 and len(meta["pushes"]) >= 1
    np.testing.assert_array_equal(labels[:, 3:], executed[:, 3:])
    # The pushed steps are exactly the recorded pushes, and the executed translation differs by the push vector.
    recorded = np.zeros(len(labels), dtype=bool)
    for p in meta["pushes"]:
        recorded[p["step"] : p["step"] + p["steps"]] = True
        window = slice(p["step"], p["step"] + p["steps"])
        np.testing.assert_allclose(
            executed[window, :3], np.clip(labels[window, :3] + p["vector"], -1, 1), atol=1e-3
        )
    np.testing.assert_array_equal(pushed, recorded)
    assert states.shape[0] == len(labels)
