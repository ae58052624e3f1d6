"""Simulation throughput: env steps/s with two 128x128 cameras (LIBERO's render settings vs ours), render cost
per camera of each setting, and demo-generation env steps/s with 1 vs 2 workers. Writes bench/results/sim.md.

    .venv/bin/python bench/bench_sim.py [--steps 60] [--demos 2] [--out bench/results/sim.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.envs import EnvConfig, RenderConfig, make_env  # noqa: E402
from pipeline.demos.generate import DemoGenConfig, generate_demos  # noqa: E402

RENDER_VARIANTS = {
    "LIBERO default (4x MSAA, shadows, reflections, skybox)": RenderConfig.libero_default(),
    "no multisampling, rest default": RenderConfig(
        multisamples=0, shadows=True, reflections=True, skybox=True
    ),
    "4x MSAA, no shadows/reflections/skybox": RenderConfig(multisamples=4),
    "chosen (RenderConfig())": RenderConfig(),
}


def env_steps_per_s(render: RenderConfig, steps: int) -> tuple[float, dict[str, float], float]:
    """(env steps/s with both cameras, ms per camera render, one agentview frame after reset)."""
    env = make_env("libero_object", 0, EnvConfig(render=render))
    env.reset(0)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(np.concatenate([rng.uniform(-0.3, 0.3, 6), [-1.0]]))
    rate = steps / (time.perf_counter() - t0)
    env.reset(0)
    per_cam = {}
    for cam in ("agentview", "robot0_eye_in_hand"):
        t0 = time.perf_counter()
        for _ in range(10):
            img = env.sim.render(camera_name=cam, width=128, height=128)
        per_cam[cam] = (time.perf_counter() - t0) / 10 * 1000
    frame = env.sim.render(camera_name="agentview", width=128, height=128).astype(np.float64)
    env.close()
    del img
    return rate, per_cam, frame


def generation_rate(workers: int, demos: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = DemoGenConfig("libero_object", (0, 6), tmp, per_task=demos, workers=workers, seed=1)
        return generate_demos(cfg)["run"]


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--demos", type=int, default=2, help="demos per task (2 tasks) per worker setting")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "sim.md"))
    args = parser.parse_args()
    load0 = os.getloadavg()
    rows, base = [], None
    for name, render in RENDER_VARIANTS.items():
        rate, per_cam, frame = env_steps_per_s(render, args.steps)
        base = frame if base is None else base
        diff = float(np.abs(frame - base).mean())
        rows.append((name, rate, per_cam, diff, dataclasses.asdict(render)))
        print(f"{name}: {rate:.2f} steps/s, {per_cam}, diff {diff:.2f}", flush=True)
    gen = {w: generation_rate(w, args.demos) for w in (1, 2)}
    for w, run in gen.items():
        print(f"generation, {w} worker(s): {run}", flush=True)
    load1 = os.getloadavg()
    lines = [
        "# Simulation throughput (bench/bench_sim.py)",
        "",
        f"Command: `.venv/bin/python bench/bench_sim.py --steps {args.steps} --demos {args.demos}`",
        "",
        f"Machine: {os.cpu_count()} CPU cores, Mesa llvmpipe via EGL, shared with other jobs: load average "
        f"{load0[0]:.1f} at start, {load1[0]:.1f} at end (numbers scale with the share of CPU this process got).",
        "",
        "## Env steps/s, LIBERO-OBJECT task 0, both 128x128 cameras on",
        "",
        "| render settings | env steps/s | agentview ms | eye-in-hand ms | mean abs pixel diff vs LIBERO default (agentview) |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for name, rate, per_cam, diff, _ in rows:
        lines.append(
            f"| {name} | {rate:.2f} | {per_cam['agentview']:.1f} | {per_cam['robot0_eye_in_hand']:.1f} | {diff:.2f} |"
        )
    lines += [
        "",
        f"## Demo generation (2 tasks x {args.demos} demos, scripted experts, cameras on)",
        "",
        "| workers | wall s | env steps | env steps/s | attempts | successes |",
        "| ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for w, run in gen.items():
        lines.append(
            f"| {w} | {run['wall_s']} | {run['env_steps']} | {run['env_steps_per_s']} | {run['attempts']} | "
            f"{run['successes']} |"
        )
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
