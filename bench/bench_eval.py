"""Eval benchmark: (1) per-step policy cost with the ring-buffer cache vs re-encoding the whole L-step window
every step (the authors' way), on real LIBERO frames; (2) the policy's cost per env when B envs are batched
(B = 1, 4, 8); (3) closed-loop throughput side by side: the setting before this bench's changes (full LOD,
one env per worker), the fast LOD, and the fast LOD with lockstep batches, with 1 and 2 workers.

    .venv/bin/python bench/bench_eval.py --out bench/results/eval.md

The policy is the `cpu` preset (untrained weights: speed does not depend on them; every episode then runs to
--max-steps, so all runs do the same number of env steps). Results are appended as a markdown section.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

TASK = 0  # LIBERO-OBJECT task 0


def _frames(n: int) -> tuple[list[dict[str, np.ndarray]], str]:
    """``n`` consecutive real observations (two 128x128 cameras) from a LIBERO-OBJECT episode."""
    from sim.envs import EnvConfig, make_env

    rng = np.random.default_rng(0)
    with make_env("libero_object", TASK, EnvConfig()) as env:
        obs = [env.reset(0)]
        for _ in range(n - 1):
            obs.append(env.step(np.concatenate([rng.uniform(-0.3, 0.3, 6), [-1.0]]))[0])
        return obs, env.instruction


def _reencode_act(policy, history: list[dict[str, np.ndarray]], lang: torch.Tensor, L: int) -> np.ndarray:
    """The authors' way: keep the last L raw observations and encode all of them at every step."""
    from eval.rollout import obs_batch
    from train.config import PROPRIO_PARTS

    window = [history[max(0, len(history) - L + i)] for i in range(L)]  # first step repeated before the start
    batch = {
        k: torch.cat([obs_batch(o)[k] for o in window])
        for k in ("agentview_rgb", "eye_in_hand_rgb", *PROPRIO_PARTS)
    }
    H = policy.front.encode_step(batch, lang.expand(L, -1))  # [L, M, E]
    return policy.back.act(H.unsqueeze(0))[0].numpy()


def bench_step_cost(policy, frames, instruction: str, repeats: int) -> dict[str, float]:
    from eval.rollout import PolicyRunner

    L = policy.config.window
    ring_ms, full_ms = [], []
    with torch.inference_mode():
        lang = policy.front.language_features([instruction])
        for _ in range(repeats):
            runner = PolicyRunner(policy, L)
            runner.start(instruction)
            for obs in frames:
                t = time.perf_counter()
                runner.act(obs)
                ring_ms.append(1000 * (time.perf_counter() - t))
            history: list[dict[str, np.ndarray]] = []
            for obs in frames:
                history.append(obs)
                t = time.perf_counter()
                _reencode_act(policy, history, lang, L)
                full_ms.append(1000 * (time.perf_counter() - t))
    return {"ring_ms": statistics.median(ring_ms), "full_ms": statistics.median(full_ms), "window": L}


def bench_batch_cost(policy, frames, instruction: str, batch: int) -> float:
    """Median ms per env per step when ``batch`` envs share one front + decoder forward."""
    from eval.rollout import BatchedPolicyRunner

    runner = BatchedPolicyRunner(policy, policy.config.window, slots=batch)
    for slot in range(batch):
        runner.start_slot(slot, instruction, seed=slot)
    slots = list(range(batch))
    per_env = []
    for obs in frames:
        t = time.perf_counter()
        runner.act_batch(slots, [obs] * batch)
        per_env.append(1000 * (time.perf_counter() - t) / batch)
    return statistics.median(per_env)


def bench_workers(
    ckpt: Path, episodes: int, max_steps: int, workers: int, lod: str = "fast", batch: int = 1
) -> dict[str, float]:
    from eval.plan import EvalConfig, checkpoint_plan
    from eval.workers import run_episodes
    from sim.envs import EnvConfig, RenderConfig
    from train.protocols import get_protocol, task_name

    name = task_name(get_protocol("libero_object").base[TASK])
    config = EvalConfig(episodes=episodes, max_steps=max_steps, tasks="base")
    with tempfile.TemporaryDirectory() as out:
        env = EnvConfig(render=RenderConfig(lod=lod))
        plan = checkpoint_plan(ckpt, "libero_object", config, env, out).restricted([name])
        t = time.perf_counter()
        records = run_episodes(plan.jobs, plan.episode_log, workers=workers, progress=False, batch=batch)
        wall = time.perf_counter() - t
    steps = sum(r.steps for r in records)
    return {
        "episodes": len(records),
        "wall_s": wall,
        "ep_per_min": 60 * len(records) / wall,
        "steps_per_s": steps / wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench/results/eval.md")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--max-steps", type=int, default=60)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from train.checkpoint import save_checkpoint
    from train.config import preset
    from train.policy import Policy

    torch.manual_seed(0)
    policy = Policy(preset("cpu")).eval()
    frames, instruction = _frames(args.frames)
    step = bench_step_cost(policy, frames, instruction, args.repeats)
    with torch.inference_mode():
        batch_cost = {b: bench_batch_cost(policy, frames, instruction, b) for b in (1, 4, 8)}
    settings = [("full", 1, 2), ("fast", 1, 2), ("fast", 4, 1), ("fast", 4, 2)]  # (LOD, batch, workers)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = save_checkpoint(Path(tmp) / "cpu.pt", policy, policy.config, {"seed": 0})
        pool = {}
        for lod, batch, workers in settings:
            pool[(lod, batch, workers)] = r = bench_workers(
                ckpt, args.episodes, args.max_steps, workers, lod, batch
            )
            print(f"{lod} batch {batch} workers {workers}: {r}", flush=True)

    load = os.getloadavg()
    lines = [
        f"## {time.strftime('%Y-%m-%d %H:%M')} on {platform.node()} ({os.cpu_count()} CPUs, load avg "
        f"{load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f} at the end, machine shared with other jobs)",
        "",
        "Command: `.venv/bin/python bench/bench_eval.py "
        f"--frames {args.frames} --repeats {args.repeats} --episodes {args.episodes} --max-steps {args.max_steps}`",
        "",
        f"Policy per-step cost, `cpu` preset (E={policy.config.embed_dim}, L={step['window']}, EfficientNet-Lite0 "
        f"on 2 cameras), 1 torch thread, median over {args.frames} real LIBERO-OBJECT steps x {args.repeats}:",
        "",
        "| policy step | ms / step |",
        "|---|---|",
        f"| ring buffer (encode 1 step, decode window) | {step['ring_ms']:.1f} |",
        f"| re-encode all L={step['window']} steps every step (authors' way) | {step['full_ms']:.1f} |",
        f"| speed-up | {step['full_ms'] / step['ring_ms']:.1f}x |",
        "",
        "Policy cost per env when B envs share one batched forward (ring buffer; median ms per env per step):",
        "",
        "| B | ms / env / step |",
        "|---|---|",
        *[f"| {b} | {ms:.1f} |" for b, ms in batch_cost.items()],
        "",
        f"Closed-loop episodes (render 2x128x128 cameras + policy), {args.episodes} episodes of "
        f"{args.max_steps} steps on LIBERO-OBJECT task {TASK}, including worker start and env build, one after "
        "another in this run:",
        "",
        "| render LOD | envs per worker (batch) | workers | wall s | episodes / hour | env steps / s | vs first row |",
        "|---|---|---|---|---|---|---|",
    ]
    base = next(iter(pool.values()))
    for (lod, batch, workers), r in pool.items():
        lines.append(
            f"| {lod} | {batch} | {workers} | {r['wall_s']:.1f} | {60 * r['ep_per_min']:.0f} | "
            f"{r['steps_per_s']:.1f} | {r['steps_per_s'] / base['steps_per_s']:.2f}x |"
        )
    text = "\n".join(lines) + "\n\n"
    print(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "a") as f:
        f.write(text)


if __name__ == "__main__":
    main()
