"""Simulation throughput, side by side in one run: the two-camera render cost per env step and env steps/s at
LIBERO's render settings, at today's full-detail ``RenderConfig(lod="full")`` and at the fast LOD
(``RenderConfig()``), the image difference over one recorded episode, and demo-generation env steps/s.
Writes bench/results/sim.md.

    .venv/bin/python bench/bench_sim.py [--steps 60] [--demos 3] [--out bench/results/sim.md]

Each render setting runs in a fresh process: with several robosuite envs in one process their GL contexts
interfere (a later env's context creation corrupts an earlier env's mesh buffers), which would make any
image comparison meaningless.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from featurestore.persist import write_lines_atomic  # noqa: E402
from sim.envs import EnvConfig, RenderConfig, make_env  # noqa: E402

RENDER_VARIANTS = {
    "LIBERO default (4x MSAA, shadows, reflections, skybox; full meshes)": RenderConfig.libero_default(),
    'full LOD (RenderConfig(lod="full"), the setting before the LOD)': RenderConfig(lod="full"),
    "fast LOD (RenderConfig(), the default for generated data)": RenderConfig(),
}
CAMERAS = ("agentview", "robot0_eye_in_hand")


def measure_render(render: RenderConfig, steps: int) -> dict:
    """One seeded random-walk episode of LIBERO-OBJECT task 0 (init state 0): env build time, env steps/s
    with both cameras, two-camera render ms, the frames, the triangles in the scene's meshes."""
    t0 = time.perf_counter()
    env = make_env("libero_object", 0, EnvConfig(render=render))
    build = time.perf_counter() - t0
    env.reset(0)
    rng = np.random.default_rng(0)
    actions = [np.r_[rng.uniform(-0.5, 0.5, 6), 1.0 if i > steps // 2 else -1.0] for i in range(steps)]
    frames, render_s = [], 0.0
    t0 = time.perf_counter()
    for action in actions:
        env.step(action)  # renders both cameras as part of the observation
    step_rate = steps / (time.perf_counter() - t0)
    env.reset(0)
    for action in actions:
        env.robosuite_env.step(action)  # the same states again, rendering timed on its own below
        t = time.perf_counter()
        frames.append(np.stack([env.sim.render(camera_name=c, width=128, height=128) for c in CAMERAS]))
        render_s += time.perf_counter() - t
    faces = int(env.sim.model.mesh_facenum.sum())
    env.close()
    return {
        "build_s": build,
        "steps_per_s": step_rate,
        "render_ms": 1000 * render_s / steps,
        "frames": np.array(frames),
        "faces": faces,
    }


def generation_rate(workers: int, demos: int, lod: str) -> dict:
    from pipeline.demos.generate import DemoGenConfig, generate_demos

    with tempfile.TemporaryDirectory() as tmp:
        cfg = DemoGenConfig(
            "libero_object",
            (0, 6),
            tmp,
            per_task=demos,
            workers=workers,
            seed=1,
            env=EnvConfig(render=RenderConfig(lod=lod)),
        )
        return generate_demos(cfg)["run"]


def _in_fresh_process(fn, *args):  # noqa: ANN001, ANN202
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def _diff(a: np.ndarray, b: np.ndarray) -> str:
    d = np.abs(a.astype(np.int16) - b.astype(np.int16))
    return f"{d[:, 0].mean():.2f} / {d[:, 1].mean():.2f} / {np.percentile(d, 99):.0f}"


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=60, help="env steps of the recorded episode")
    parser.add_argument("--demos", type=int, default=3, help="demos per task (2 tasks) per generation row")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "sim.md"))
    args = parser.parse_args()
    load0 = os.getloadavg()
    results = {}
    for name, render in RENDER_VARIANTS.items():
        results[name] = _in_fresh_process(measure_render, render, args.steps)
        r = results[name]
        print(f"{name}: {r['render_ms']:.1f} ms render, {r['steps_per_s']:.1f} steps/s", flush=True)
    names = list(RENDER_VARIANTS)
    libero, full = results[names[0]], results[names[1]]
    gen_rows = [("full", 2), ("fast", 1), ("fast", 2)]
    gen = {row: _in_fresh_process(generation_rate, row[1], args.demos, row[0]) for row in gen_rows}
    for row, run in gen.items():
        print(f"generation {row}: {run}", flush=True)
    load1 = os.getloadavg()
    lines = [
        "# Simulation throughput (bench/bench_sim.py)",
        "",
        f"Command: `.venv/bin/python bench/bench_sim.py --steps {args.steps} --demos {args.demos}`",
        "",
        f"Machine: {os.cpu_count()} CPU cores, Mesa llvmpipe via EGL; load average {load0[0]:.1f} at start, "
        f"{load1[0]:.1f} at end. Rows of one table ran one after another in this run, each in a fresh process.",
        "",
        f"## Rendering, LIBERO-OBJECT task 0, both 128x128 cameras, one {args.steps}-step episode",
        "",
        "The same seeded actions from init state 0 in every row (the states are identical: the LOD changes no",
        "physics). Pixel difference: mean |diff| agentview / eye-in-hand / 99th percentile, in 0-255 levels.",
        "",
        "| render settings | mesh triangles | env build s | two-camera render ms | speed-up vs LIBERO "
        "| env steps/s (cameras on) | diff vs LIBERO default | diff vs full LOD |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, r in results.items():
        lines.append(
            f"| {name} | {r['faces']:,} | {r['build_s']:.1f} | {r['render_ms']:.1f} | "
            f"{libero['render_ms'] / r['render_ms']:.1f}x | {r['steps_per_s']:.1f} | "
            f"{_diff(r['frames'], libero['frames'])} | {_diff(r['frames'], full['frames'])} |"
        )
    lines += [
        "",
        f"## Demo generation (LIBERO-OBJECT tasks 0 and 6, {args.demos} demos each, scripted experts, cameras on)",
        "",
        "| LOD | workers | wall s | env steps | env steps/s | attempts | successes |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for (lod, workers), run in gen.items():
        lines.append(
            f"| {lod} | {workers} | {run['wall_s']} | {run['env_steps']} | {run['env_steps_per_s']} | "
            f"{run['attempts']} | {run['successes']} |"
        )
    write_lines_atomic(Path(args.out), lines)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
