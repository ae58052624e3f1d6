"""Episode records and resume, the ring-buffer window, the policy runner and real LIBERO rollouts."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from eval.plan import EvalConfig, check_settings, episode_seed, episode_specs, make_plan
from eval.records import EpisodeLog, EpisodeRecord, EpisodeSpec, success_matrix
from eval.rollout import PolicyRunner, RingWindow, ZeroActor, run_episode
from eval.workers import ActorSource, pending, run_episodes
from featurestore.errors import InputError
from featurestore.lru import LRUCache

torch.set_num_threads(1)  # 2 shared cores: avoid OpenMP oversubscription

REPO = Path(__file__).resolve().parents[1]
TASK0 = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"


def _record(stage=0, task="a", episode=0, success=True, steps=10) -> EpisodeRecord:
    spec = EpisodeSpec(stage, "libero_object", task, "lifelong", episode, episode, 7)
    return EpisodeRecord.of(spec, steps=steps, success=success, wall_s=1.0, worker="w")


# ---- records ---------------------------------------------------------------------------------------------------


def test_log_round_trip_and_torn_tail(tmp_path):
    log = EpisodeLog(tmp_path / "eval" / "episodes.jsonl")
    assert log.read() == []
    a, b = _record(episode=0), _record(episode=1, success=False)
    log.append(a)
    log.append(b)
    assert log.read() == [a, b]
    # a crash mid-write leaves a torn last line: it is ignored, then cut before the next append
    with open(log.path, "a") as f:
        f.write('{"stage": 0, "task": "a", "epi')
    assert log.read() == [a, b]
    c = _record(episode=2)
    log.append(c)
    assert log.read() == [a, b, c]
    assert len(log.path.read_text().splitlines()) == 3


def test_log_duplicates_keep_first_and_bad_lines_fail(tmp_path):
    log = EpisodeLog(tmp_path / "episodes.jsonl")
    log.append(_record(episode=0, success=True))
    log.append(_record(episode=0, success=False))
    assert [r.success for r in log.read()] == [True]
    log.path.write_text(log.path.read_text() + '{"stage": 1}\n')
    with pytest.raises(InputError, match=r"episodes.jsonl:3: record keys"):
        log.read()
    log.path.write_text("not json\n")
    with pytest.raises(InputError, match=r"episodes.jsonl:1: not a JSON record"):
        log.read()


def test_success_matrix_from_records():
    records = [
        _record(0, "a", 0, True),
        _record(0, "a", 1, False),
        _record(1, "a", 0, False),
        _record(1, "b", 0, True),
        _record(1, "b", 1, True),
    ]
    assert success_matrix(records, [0, 1], ["a", "b"]) == [[0.5, None], [0.0, 1.0]]


def test_specs_cycle_init_states_and_seeds_are_stable():
    config = EvalConfig(episodes=5, seed=3)
    specs = episode_specs(
        0, [("libero_object", "a"), ("libero_object", "b")], "lifelong", config, lambda s, t: 3
    )
    assert [s.init_index for s in specs[:5]] == [0, 1, 2, 0, 1]
    assert len({s.seed for s in specs}) == 10
    assert specs[0].seed == episode_seed(3, 0, "a", 0)
    assert episode_seed(4, 0, "a", 0) != episode_seed(3, 0, "a", 0)


def test_eval_config_checks():
    with pytest.raises(InputError, match="--episodes"):
        EvalConfig(episodes=0)
    with pytest.raises(InputError, match="--tasks"):
        EvalConfig(tasks="some")
    with pytest.raises(InputError, match="--max-steps"):
        EvalConfig(max_steps=0)
    assert EvalConfig(max_steps=7).steps_for("libero_object") == 7
    assert EvalConfig().steps_for("libero_object") == EvalConfig().steps_for("libero_goal") == 600  # LIBERO's


def test_pending_and_settings_guard(tmp_path):
    config = EvalConfig(episodes=3, max_steps=5)
    specs = episode_specs(0, [("libero_object", TASK0)], "lifelong", config, lambda s, t: 50)
    plan = make_plan(tmp_path, specs, ActorSource("zero"), {"cameras": False}, config)
    check_settings(plan)
    plan.episode_log.append(EpisodeRecord.of(plan.jobs[1].spec, 5, False, 0.1, "w"))
    assert [j.spec.episode for j in pending(plan.jobs, plan.episode_log)] == [0, 2]
    other = make_plan(
        tmp_path, specs, ActorSource("zero"), {"cameras": False}, EvalConfig(episodes=3, max_steps=9)
    )
    with pytest.raises(InputError, match="max_steps"):
        check_settings(other)


# ---- ring buffer and policy runner ---------------------------------------------------------------------------


def _clamped_windows(tokens: torch.Tensor, length: int) -> list[torch.Tensor]:
    """The store's padding rule, written independently: steps t-L+1..t clamped to the first step."""
    return [tokens[[max(0, s) for s in range(t - length + 1, t + 1)]] for t in range(len(tokens))]


@pytest.mark.parametrize("length", [1, 3, 8])
def test_ring_window_matches_padding_rule(length):
    tokens = torch.randn(11, 4, 5)
    ring = RingWindow(length)
    for t, expected in enumerate(_clamped_windows(tokens, length)):
        ring.push(tokens[t])
        assert torch.equal(ring.window(), expected), t


@pytest.fixture(scope="module")
def tiny_policy():
    from train.config import preset
    from train.policy import Policy

    torch.manual_seed(0)
    return Policy(preset("tiny")).eval()


def _fake_obs(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "agentview_rgb": rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
        "eye_in_hand_rgb": rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
        "joint_states": rng.normal(size=7),
        "gripper_states": rng.normal(size=2),
        "ee_pos": rng.normal(size=3),
    }


def test_policy_runner_encodes_each_frame_once_and_matches_full_reencoding(tiny_policy):
    rng = np.random.default_rng(0)
    trajectory = [_fake_obs(rng) for _ in range(7)]
    windows: list[torch.Tensor] = []
    L = tiny_policy.config.window
    runner = PolicyRunner(tiny_policy, L, on_window=windows.append)
    runner.start("pick up the butter and place it in the basket")
    actions = [runner.act(obs) for obs in trajectory]
    assert runner.encode_calls == len(trajectory)
    assert len(runner._language) == 1
    # the authors' way: re-encode the whole window every step -> same decoder input and action
    from eval.rollout import obs_batch

    with torch.inference_mode():
        lang = tiny_policy.front.language_features(["pick up the butter and place it in the basket"])
        steps = torch.cat([tiny_policy.front.encode_step(obs_batch(o), lang) for o in trajectory])
        for t, expected in enumerate(_clamped_windows(steps, L)):
            torch.testing.assert_close(windows[t], expected)
            action = tiny_policy.back.act(expected.unsqueeze(0))[0].numpy()
            np.testing.assert_allclose(actions[t], np.clip(action, -1, 1), rtol=1e-5, atol=1e-6)
    assert all(a.shape == (7,) and np.all(np.abs(a) <= 1) for a in actions)


# ---- real LIBERO rollouts ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def blind_env():
    """A LIBERO-OBJECT task-0 env without cameras (fast), for expert / zero-action episodes."""
    from sim.envs import EnvConfig, make_env

    env = make_env("libero_object", 0, EnvConfig(cameras=False))
    yield env
    env.close()


def _spec(episode: int = 0) -> EpisodeSpec:
    return EpisodeSpec(0, "libero_object", TASK0, "lifelong", episode, episode, 1234 + episode)


@pytest.mark.sim
def test_zero_actions_fail(blind_env):
    record = run_episode(blind_env, ZeroActor(), _spec(), max_steps=30)
    assert not record.success and record.steps == 30
    assert record.task == TASK0 and record.wall_s > 0


@pytest.mark.sim
def test_scripted_expert_succeeds(blind_env):
    from sim.experts.actor import ExpertActor

    record = run_episode(blind_env, ExpertActor(seed=0), _spec(), max_steps=280)
    assert record.success, record
    assert record.steps < 280


@pytest.mark.sim
def test_rollout_window_equals_store_window(tmp_path, tiny_policy):
    """Train/eval parity: the decoder input at rollout step t equals the store reader's window for the same
    recorded trajectory (latents encoded per step and written to a real FeatureStore)."""
    from featurestore.episodes import EpisodeMeta
    from featurestore.schema import ArraySpec, TaskInfo
    from featurestore.store import FeatureStore
    from sim.envs import EnvConfig, make_env

    windows: list[torch.Tensor] = []
    observations: list[dict[str, np.ndarray]] = []
    runner = PolicyRunner(tiny_policy, tiny_policy.config.window, on_window=windows.append)

    class Recording:
        def begin(self, env, obs):
            runner.begin(env, obs)

        def act(self, obs):
            observations.append(obs)
            return runner.act(obs)

    with make_env("libero_object", 0, EnvConfig()) as env:
        record = run_episode(env, Recording(), _spec(), max_steps=10)
        instruction = env.instruction
    assert record.steps == 10 and runner.encode_calls == 10

    L, E = tiny_policy.config.window, tiny_policy.config.embed_dim
    with torch.inference_mode():
        lang = tiny_policy.front.language_features([instruction])
        from eval.rollout import obs_batch

        latents = torch.cat([tiny_policy.front.encode_step(obs_batch(o), lang) for o in observations])
    store = FeatureStore.create(
        tmp_path / "latents.zarr",
        {"latents": ArraySpec((4, E), "float16"), "actions": ArraySpec((7,), "float32")},
        attrs={"E": E, "M": 4},
        fingerprint=tiny_policy.front.fingerprint(),
        language_dim=lang.shape[1],
    )
    task_id = store.add_task(TaskInfo(TASK0, "libero_object", instruction, split="lifelong"), lang[0].numpy())
    store.append_episode(
        EpisodeMeta(task_id, 10, "rollout", "episode_0"),
        {"latents": latents.numpy().astype(np.float16), "actions": np.zeros((10, 7), np.float32)},
    )
    stored = store.read_windows("latents", store.steps_of(task_ids=[task_id]), L)
    assert stored.shape == (10, L, 4, E)
    for t in range(10):
        np.testing.assert_allclose(stored[t].astype(np.float32), windows[t].numpy(), rtol=2e-3, atol=2e-3)


_INTERRUPTED = textwrap.dedent(
    """
    import sys
    from sim.envs import EnvConfig
    from eval.plan import EvalConfig, episode_specs, make_plan
    from eval.workers import ActorSource, run_episodes

    config = EvalConfig(episodes=int(sys.argv[2]), max_steps=3)
    specs = episode_specs(0, [("libero_object", sys.argv[3])], "lifelong", config)
    plan = make_plan(sys.argv[1], specs, ActorSource("zero"), EnvConfig(cameras=False), config)
    run_episodes(plan.jobs, plan.episode_log, workers=int(sys.argv[4]), progress=False)
    """
)


@pytest.mark.sim
def test_interrupted_eval_resumes_without_rerunning(tmp_path):
    """SIGKILL a 2-worker eval after its first records, re-run on dask: only the missing episodes run."""
    # 3-step episodes take ~0.15 s: 30 of them keep the run going ~2 s after its first records, room to kill
    # it mid-way even when this poll loop is slowed by a loaded machine
    out, total = tmp_path / "eval", 30
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-c", _INTERRUPTED, str(out), str(total), TASK0, "2"],
        env=env,
        cwd=REPO,
        start_new_session=True,
    )
    log = EpisodeLog(out / "episodes.jsonl")
    deadline = time.monotonic() + 400  # generous: worker start-up is slow on a loaded 2-core machine
    while time.monotonic() < deadline and proc.poll() is None and len(log.read()) < 2:
        time.sleep(0.05)
    still_running = proc.poll() is None
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = log.read()
    assert still_running and 2 <= len(before) < total, f"not interrupted mid-way ({len(before)} records)"

    from sim.envs import EnvConfig

    config = EvalConfig(episodes=total, max_steps=3)
    specs = episode_specs(0, [("libero_object", TASK0)], "lifelong", config)
    plan = make_plan(out, specs, ActorSource("zero"), EnvConfig(cameras=False), config)
    from distributed import LocalCluster

    # resume on a dask cluster (the --scheduler path)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        written = run_episodes(
            plan.jobs, plan.episode_log, scheduler=cluster.scheduler_address, progress=False
        )
    assert {r.key for r in written}.isdisjoint({r.key for r in before})
    after = log.read()
    assert sorted(r.episode for r in after) == list(range(total))
    assert after[: len(before)] == before
    assert json.loads(log.path.read_text().splitlines()[0]) == dataclasses.asdict(before[0])


# ---- pipeline eval ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, tiny_policy):
    """A pretrain checkpoint of the tiny policy and a two-stage lifelong run directory in the trainer's layout."""
    from train.checkpoint import save_checkpoint
    from train.lifelong.rundir import FORMAT_VERSION, RUN_FILE, stage_checkpoint_path
    from train.protocols import get_protocol, task_name
    from train.weights import save_weights

    root = tmp_path_factory.mktemp("tiny_run")
    ckpt = save_checkpoint(root / "pretrain.pt", tiny_policy, tiny_policy.config, {"seed": 0})
    protocol = get_protocol("libero_object")
    lifelong = [task_name(r) for r in protocol.lifelong]
    run = root / "run"
    meta = {
        "schema_version": FORMAT_VERSION,
        "suite": "libero_object",
        "algo": "sequential",
        "config": {"seed": 0},
        "stages": [[t] for t in lifelong],
        "lifelong_tasks": lifelong,
        "base_tasks": [task_name(r) for r in protocol.base],
        "pretrain_checkpoint": str(ckpt),
        "trainable": ["back.decoder", "back.head"],  # the stage checkpoints hold the back only
    }
    (run / "stages").mkdir(parents=True)
    (run / RUN_FILE).write_text(json.dumps(meta))
    for stage in range(2):  # stages 3 and 4 not finished
        back = {k: v + 0.01 * stage for k, v in tiny_policy.back.state_dict().items()}
        tensors = {f"back.{k}": v for k, v in back.items()}
        save_weights(stage_checkpoint_path(run, stage), tensors, {"stage": stage}, readable_copy=False)
    return ckpt, run, lifelong


@pytest.mark.sim
def test_pipeline_eval_run_and_resume(tiny_run, capsys):
    from pipeline.cli import main as cli_main

    _, run, lifelong = tiny_run
    argv = ["eval", "--run", str(run), "--episodes", "1", "--max-steps", "3"]
    assert cli_main(argv) == 0
    doc = json.loads((run / "eval" / "success_matrix.json").read_text())
    assert doc["tasks"] == lifelong[:2] and doc["stages"] == [[0], [1]]
    assert doc["r"] == [[0.0, None], [0.0, 0.0]]
    assert doc["metrics"] == {"fwt": 0.0, "nbt": 0.0, "auc": 0.0}
    records = EpisodeLog(run / "eval" / "episodes.jsonl").read()
    assert sorted((r.stage, r.task) for r in records) == [
        (0, lifelong[0]),
        (1, lifelong[0]),
        (1, lifelong[1]),
    ]
    assert all(r.steps == 3 and not r.success for r in records)
    assert "stage 2" in capsys.readouterr().out
    # a re-run finds every episode recorded and runs nothing
    assert cli_main(argv) == 0
    assert EpisodeLog(run / "eval" / "episodes.jsonl").read() == records
    # other settings on the same records are refused
    assert cli_main([*argv[:-1], "4"]) == 2
    assert "other settings" in capsys.readouterr().err
    # the report re-runs a recorded episode with both cameras and films it
    out = run / "report"
    assert cli_main(["report", str(run), "--out", str(out), "--no-umap", "--video", "2:T2:0"]) == 0
    video = json.loads((out / "report.json").read_text())["videos"][0]
    assert video["task"] == lifelong[1] and video["matches_record"]
    import imageio.v3 as iio

    gif = iio.imread(out / video["file"], index=None)
    assert gif.shape[0] == 3 and gif.shape[1:3] == (128, 256)


@pytest.mark.sim
def test_pipeline_eval_checkpoint(tiny_run, tmp_path):
    from pipeline.cli import main as cli_main

    ckpt, _, _ = tiny_run
    out = tmp_path / "ckpt_eval"
    argv = ["eval", "--checkpoint", str(ckpt), "--suite", "libero_object", "--only", TASK0]
    assert cli_main([*argv, "--episodes", "2", "--max-steps", "2", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [(c["stage"], c["task"], c["split"], c["episodes"]) for c in summary["cells"]] == [
        (-1, TASK0, "base", 2)
    ]
    assert [r.init_index for r in EpisodeLog(out / "episodes.jsonl").read()] == [0, 1]


def test_run_plan_cells_own_and_last(tiny_run, tmp_path):
    """--cells own plans each task at the stage that learned it (FWT's cells), --cells last the last stage;
    neither is a recorded setting, so their records resume under --cells all."""
    from eval.plan import EvalConfig, run_plan

    _, run, lifelong = tiny_run

    def planned(cells: str) -> list[tuple[int, str]]:
        plan = run_plan(run, EvalConfig(episodes=1, cells=cells), None, tmp_path / cells)
        return [(j.spec.stage, j.spec.task) for j in plan.jobs]

    assert planned("all") == [(0, lifelong[0]), (1, lifelong[0]), (1, lifelong[1])]
    assert planned("own") == [(0, lifelong[0]), (1, lifelong[1])]
    assert planned("last") == [(1, lifelong[0]), (1, lifelong[1])]
    own, full = (run_plan(run, EvalConfig(cells=c), None, tmp_path) for c in ("own", "all"))
    assert own.settings == full.settings
    with pytest.raises(InputError, match="--cells"):
        EvalConfig(cells="diagonal")


def test_pipeline_eval_bad_options(tiny_run, tmp_path, capsys):
    from pipeline.cli import main as cli_main

    ckpt, run, _ = tiny_run
    assert cli_main(["eval", "--checkpoint", str(ckpt)]) == 2
    assert "--suite" in capsys.readouterr().err
    assert cli_main(["eval", "--run", str(tmp_path)]) == 2
    assert "not a lifelong run directory" in capsys.readouterr().err
    assert cli_main(["eval", "--run", str(run), "--tasks", "base"]) == 2
    assert cli_main(["eval", "--checkpoint", str(ckpt), "--suite", "libero_object", "--only", "nope"]) == 2
    assert "--only" in capsys.readouterr().err
    assert cli_main(["eval", "--run", str(run), "--cells", "own", "--tasks", "all"]) == 2
    assert "--cells own" in capsys.readouterr().err
    assert cli_main(["eval", "--checkpoint", str(ckpt), "--suite", "libero_object", "--cells", "last"]) == 2
    assert "--cells is for --run" in capsys.readouterr().err


# ---- lockstep batches ----------------------------------------------------------------------------------------


def test_batched_runner_matches_one_runner_per_env(tiny_policy):
    """Three slots stepped together give each slot the actions its own one-env runner gives, in mean mode
    and (per-slot generators) in sample mode."""
    from eval.rollout import BatchedPolicyRunner
    from train.config import ACT_MODES

    rng = np.random.default_rng(1)
    instructions = ["pick up the butter", "pick up the milk", "pick up the ketchup"]
    trajectories = [[_fake_obs(rng) for _ in range(6)] for _ in instructions]
    L = tiny_policy.config.window
    for mode in ACT_MODES:
        batched = BatchedPolicyRunner(tiny_policy, L, mode=mode, slots=3)
        singles = [PolicyRunner(tiny_policy, L, mode=mode) for _ in instructions]
        for slot, (instruction, single) in enumerate(zip(instructions, singles, strict=True)):
            batched.start_slot(slot, instruction, seed=100 + slot)
            single.start(instruction, seed=100 + slot)
        for t in range(6):
            slots = [0, 1, 2] if t % 2 == 0 else [2, 0]  # slots come and go
            got = batched.act_batch(slots, [trajectories[s][t] for s in slots])
            for row, s in enumerate(slots):
                np.testing.assert_allclose(got[row], singles[s].act(trajectories[s][t]), rtol=1e-4, atol=1e-5)
        assert batched.encode_calls == sum(singles[s].encode_calls for s in range(3))


def test_lockstep_batches_group_by_source_and_stage():
    from eval.workers import EpisodeJob, lockstep_batches

    zero = ActorSource("zero")

    def job(stage: int, episode: int, source: ActorSource = zero) -> EpisodeJob:
        spec = EpisodeSpec(stage, "libero_object", TASK0, "lifelong", episode, episode, episode)
        return EpisodeJob(spec, source, None, 5)

    expert = ActorSource("expert", "sim.experts.actor:ExpertActor")
    with pytest.raises(InputError, match="module:callable"):
        ActorSource("expert")  # eval must be told where the experts live: it does not import pipeline
    jobs = [job(0, e) for e in range(5)] + [job(1, e) for e in range(3)] + [job(1, 9, expert)]
    chunks = lockstep_batches(jobs, slots=2, rounds=2)
    assert [[(j.spec.stage, j.spec.episode) for j in c] for c in chunks] == [
        [(0, 0), (0, 1), (0, 2), (0, 3)],
        [(0, 4)],
        [(1, 0), (1, 1), (1, 2)],
        [(1, 9)],
    ]
    # 2 workers: a group is split so both get work (5 stage-0 episodes -> 3 + 2, never below one slot each)
    split = lockstep_batches(jobs, slots=2, rounds=4, workers=2)
    assert [len(c) for c in split] == [3, 2, 2, 1, 1]


@pytest.mark.sim
def test_lockstep_eval_gives_the_same_records_as_one_env_at_a_time(tmp_path):
    """The scripted expert on 3 episodes: batch 2 (slots handed on as episodes end) and batch 1 give the same
    success and steps for every episode, and the log holds each once."""
    from sim.envs import EnvConfig
    from sim.experts.actor import EXPERT_ACTOR

    config = EvalConfig(episodes=3, max_steps=280)
    specs = episode_specs(0, [("libero_object", TASK0)], "lifelong", config)
    results = {}
    for batch in (1, 2):
        plan = make_plan(
            tmp_path / f"b{batch}",
            specs,
            ActorSource("expert", EXPERT_ACTOR),
            EnvConfig(cameras=False),
            config,
        )
        run_episodes(plan.jobs, plan.episode_log, workers=1, progress=False, batch=batch)
        results[batch] = {r.key: (r.success, r.steps, r.init_index, r.seed) for r in plan.episode_log.read()}
    assert results[1] == results[2] and len(results[1]) == 3
    assert all(success for success, *_ in results[1].values())
    with pytest.raises(InputError, match="--batch"):
        run_episodes(plan.jobs, plan.episode_log, batch=0)


def test_env_cache_slots_only_evict_their_own(monkeypatch):
    """With --env-cache 1 each of 2 slots holds one env: a slot changing task closes its own env, never the
    other slot's (which may be mid-episode); with --env-cache 2 a slot keeps both of its tasks' envs."""
    import eval.workers as workers
    import sim.envs

    class FakeEnv:
        def __init__(self, suite, task, config):
            self.task, self.closed = task, False

        def close(self):
            self.closed = True

    monkeypatch.setattr(sim.envs, "make_env", FakeEnv)
    monkeypatch.setattr(workers, "_ENVS", LRUCache(1, on_evict=lambda env: env.close()))

    def job(task: str, env_cache: int = 1) -> workers.EpisodeJob:
        return workers.EpisodeJob(
            EpisodeSpec(0, "libero_object", task, "base", 0, 0, 0), ActorSource("zero"), None, 5, env_cache
        )

    a0 = workers._env_for(job("a"), slot=0)
    a1 = workers._env_for(job("a"), slot=1)
    assert workers._env_for(job("a"), slot=0) is a0  # cached
    b0 = workers._env_for(job("b"), slot=0)
    assert a0.closed and not a1.closed and not b0.closed
    assert len(workers._ENVS) == 2
    c1 = workers._env_for(job("c", env_cache=2), slot=1)
    assert workers._env_for(job("a", env_cache=2), slot=1) is a1 and not c1.closed and not b0.closed
    assert len(workers._ENVS) == 3
