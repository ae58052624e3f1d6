"""What a lifelong stage's policy does on one task in closed loop: a contact sheet of each episode (both cameras)
and, per step, the gripper's height, the commanded gripper and the mixture's closing weight, beside the same
signals along the task's demonstrations in the run's store. For a task that is fitted but failed (the last
lifelong task: bench/results/task_fit.md), it shows where the episode departs from the demonstrations.

    python bench/rollout_trace.py runs/curve/mlr_e10 --stage 4 --episodes 2 --out docs/results/trace_e10

A pretrained front on one of its base tasks instead of a lifelong stage:

    python bench/rollout_trace.py --checkpoint RUN/policy.pt --store RUN/backbone.zarr --suite libero_goal \
        --task put_the_bowl_on_the_stove --episodes 2 --max-steps 300 --out docs/results/trace_front
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.plan import task_suites  # noqa: E402
from eval.rollout import FrameRecorder, PolicyRunner, roll_out  # noqa: E402
from featurestore.store import FeatureStore  # noqa: E402
from pipeline.commands.eval import trained_lod  # noqa: E402
from pipeline.demos.contact_sheet import save_sheet  # noqa: E402
from train.checkpoint import load_checkpoint  # noqa: E402
from train.config import proprio_columns  # noqa: E402
from train.lifelong.rundir import LifelongRunDir  # noqa: E402

SHEET_FRAMES = 10


def closing_weight(policy, window: torch.Tensor) -> float:
    """The mixture's weight on modes whose gripper mean closes (> 0), for one decoder input window."""
    with torch.inference_mode():
        gmm = policy.back(window[None]).gmm
    weights = torch.softmax(gmm.logits[0], -1)
    return float((weights * (gmm.means[0, :, -1] > 0)).sum())


def episode(env, policy, init_index: int, max_steps: int) -> dict[str, np.ndarray | bool]:
    """One episode from fixed init state ``init_index``: frames, actions, gripper height, closing weight."""
    windows: list[torch.Tensor] = []
    runner = PolicyRunner(policy, policy.config.window, on_window=windows.append)
    frames: list[dict[str, np.ndarray]] = []
    actions: list[np.ndarray] = []

    class Logged(FrameRecorder):
        def act(self, obs):
            action = super().act(obs)
            actions.append(action)
            return action

    obs = env.reset(init_index, seed=init_index)
    success, steps = roll_out(env, Logged(runner, frames), obs, max_steps)
    ee_z = np.array([f["ee_pos"][2] for f in frames])
    return {
        "frames": frames,
        "actions": np.array(actions),
        "ee_z": ee_z,
        "closing": np.array([closing_weight(policy, w) for w in windows]),
        "success": success,
        "steps": steps,
    }


def demonstrations(store: FeatureStore, task: str) -> list[dict[str, np.ndarray]]:
    """Gripper height and command along each stored demonstration of ``task``."""
    episodes = store.episodes()
    rows = np.flatnonzero(episodes.task_id == store.task_id(task))
    z = proprio_columns("ee_pos")[2]
    out = []
    for row in rows:
        steps = np.arange(int(episodes.start[row]), int(episodes.start[row] + episodes.length[row]))
        out.append(
            {"ee_z": store.read("proprio", steps)[:, z], "gripper": store.read("actions", steps)[:, -1]}
        )
    return out


def plot(traces: list[dict], demos: list[dict], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
    for demo in demos:
        axes[0].plot(demo["ee_z"], color="0.75", lw=1)
        axes[1].plot(demo["gripper"], color="0.75", lw=1)
    for k, trace in enumerate(traces):
        label = f"episode {k} ({'success' if trace['success'] else 'failure'}, {trace['steps']} steps)"
        axes[0].plot(trace["ee_z"], lw=1.5, label=label)
        axes[1].plot(trace["actions"][:, -1], lw=1.5)
        axes[2].plot(trace["closing"], lw=1.5)
    axes[0].set_ylabel("gripper height (m)")
    axes[1].set_ylabel("gripper command")
    axes[2].set_ylabel("closing weight")
    axes[2].set_xlabel("step (grey: the task's demonstrations in the store)")
    axes[0].legend(fontsize=8)
    axes[0].set_title(title)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def sheet(frames: list[dict[str, np.ndarray]]) -> np.ndarray:
    idx = np.unique(np.linspace(0, len(frames) - 1, SHEET_FRAMES).round().astype(int))
    rows = [
        np.concatenate([frames[i][key][::-1] for i in idx], axis=1)
        for key in ("agentview_rgb", "eye_in_hand_rgb")
    ]
    return np.concatenate(rows, axis=0)


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("run", nargs="?", help="a frozen-front lifelong run directory")
    parser.add_argument("--stage", type=int, help="1-based stage whose policy rolls out (with RUN)")
    parser.add_argument(
        "--checkpoint", help="a pretrained front instead of RUN (with --store, --suite, --task)"
    )
    parser.add_argument("--store", help="the step store the front was pretrained on (with --checkpoint)")
    parser.add_argument("--suite", help="the front's suite (with --checkpoint)")
    parser.add_argument("--task", help="task name (default with RUN: the stage's new task)")
    parser.add_argument("--episodes", type=int, default=2, help="episodes from fixed init states 0..N-1")
    parser.add_argument("--max-steps", type=int, default=600)
    parser.add_argument(
        "--out", type=Path, required=True, help="output prefix: PREFIX_trace.png, PREFIX_epK.png"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    from sim.envs import EnvConfig, RenderConfig, make_env

    if args.checkpoint:
        if not (args.store and args.suite and args.task):
            parser.error("--checkpoint needs --store, --suite and --task")
        task, policy, front = args.task, load_checkpoint(args.checkpoint)[0], args.checkpoint
        suite, store_path, title = args.suite, args.store, f"{args.checkpoint}: {args.task}"
    else:
        if not (args.run and args.stage):
            parser.error("give RUN and --stage, or --checkpoint")
        run = LifelongRunDir(args.run)
        task = args.task or run.planned_stages[args.stage - 1][0]
        policy, front = run.load_policy(args.stage - 1), run.meta["pretrain_checkpoint"]
        suite, store_path, title = run.suite, run.meta["store"], f"{args.run}, stage {args.stage}: {task}"
    env = make_env(task_suites(suite)[task], task, EnvConfig(render=RenderConfig(lod=trained_lod(front))))
    traces = [episode(env, policy, k, args.max_steps) for k in range(args.episodes)]
    env.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for k, trace in enumerate(traces):
        save_sheet(sheet(trace["frames"]), f"{args.out}_ep{k}.png")
        print(f"episode {k}: {'success' if trace['success'] else 'failure'} in {trace['steps']} steps")
    store = FeatureStore.open(store_path, mode="r")
    plot(traces, demonstrations(store, task), title, Path(f"{args.out}_trace.png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
