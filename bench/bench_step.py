"""Per-part cost of one closed-loop evaluation env step (policy, controller, render, physics, Python glue) for
the step paths of issue 41, side by side in one run.

    .venv/bin/python bench/bench_step.py [--steps 40] [--rounds 3] [--batch 4] [--out bench/results/eval.md]

Settings: ``robosuite step`` (``TaskEnv.fast_step = False``) with llvmpipe's default rasteriser threads (one per
core): the path before issue 41; ``osc step`` (``sim.osc_step``) with those threads; ``osc step`` with
``LP_NUM_THREADS=0`` (rasterising in the calling thread, what ``sim.runtime.prepare_simulator`` now sets).
Each setting runs in its own child process, since llvmpipe reads ``LP_NUM_THREADS`` once, when it loads; the
settings alternate round by round, and each part is the median over the rounds. A child steps ``--batch`` LIBERO-OBJECT task 0 envs (fast LOD, init
states 0..B-1) in lockstep under the `cpu` policy (untrained weights: its cost does not depend on them), one
batched policy call per step as ``eval.rollout.run_lockstep`` makes it, one torch thread. Parts are exclusive
wall times per env step: policy (``act_batch``), controller (robosuite's ``robot.control`` and the OSC
stepper's), physics (``mj_forward``, ``mj_step``, ``mj_step1``, ``mj_step2``), render (``mjv_updateScene``,
``mjr_render``, ``mjr_readPixels``) and glue (the rest: observables, LIBERO's success check, the observation
adapter). ``plain`` is the same steps without the timers.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CORES = str(min(os.cpu_count() or 1, 16))  # llvmpipe's default thread count: one per core, at most 16
SETTINGS = {  # name -> (TaskEnv.fast_step, LP_NUM_THREADS)
    f"robosuite step, LP_NUM_THREADS={CORES}": (False, CORES),
    f"osc step, LP_NUM_THREADS={CORES}": (True, CORES),
    "osc step, LP_NUM_THREADS=0": (True, "0"),
}
PARTS = ("policy", "controller", "physics", "render", "glue")
PATCHED = {
    "physics": ("mj_forward", "mj_step", "mj_step1", "mj_step2"),
    "render": ("mjv_updateScene", "mjr_render", "mjr_readPixels"),
}


class PartTimer:
    """Exclusive time per part on two clocks, wall and the process's CPU time (all its threads: llvmpipe's
    too): a call inside a timed call is charged to its own part only. On a loaded machine the wall time also
    counts the waits for a core, the CPU time does not."""

    CLOCKS = (time.perf_counter, time.process_time)

    def __init__(self) -> None:
        self.seconds: dict[tuple[str, int], float] = {}
        self._stack: list[list[Any]] = []

    def _now(self) -> list[float]:
        return [clock() for clock in self.CLOCKS]

    def _charge(self, part: str, start: list[float], end: list[float]) -> None:
        for k, (a, b) in enumerate(zip(start, end, strict=True)):
            self.seconds[part, k] = self.seconds.get((part, k), 0.0) + b - a

    def wrap(self, part: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            now = self._now()
            if self._stack:
                self._charge(*self._stack[-1], now)
            self._stack.append([part, now])
            try:
                return fn(*args, **kwargs)
            finally:
                end = self._now()
                self._charge(*self._stack.pop(), end)
                if self._stack:
                    self._stack[-1][1] = end

        return timed


def _instrument(timer: PartTimer, runner: Any) -> None:
    import mujoco
    from robosuite.robots.single_arm import SingleArm

    from sim.osc_step import OscStepper

    for part, names in PATCHED.items():
        for name in names:
            setattr(mujoco, name, timer.wrap(part, getattr(mujoco, name)))
    SingleArm.control = timer.wrap("controller", SingleArm.control)
    OscStepper._control = timer.wrap("controller", OscStepper._control)
    runner.act_batch = timer.wrap("policy", runner.act_batch)


def _lockstep(envs: list, runner: Any, observations: list, steps: int) -> float:
    """``steps`` lockstep steps of every env; returns the wall seconds."""
    slots = list(range(len(envs)))
    start = time.perf_counter()
    for _ in range(steps):
        actions = runner.act_batch(slots, observations)
        for i, env in enumerate(envs):
            observations[i], _ = env.step(actions[i])
    return time.perf_counter() - start


def child(setting: str, batch: int, steps: int) -> dict[str, float]:
    """Build the envs and the policy, step them, return ms per env step per part (and ``plain``)."""
    import torch

    from eval.rollout import BatchedPolicyRunner
    from sim.envs import EnvConfig, make_env
    from train.config import preset
    from train.policy import Policy

    torch.set_num_threads(1)
    torch.manual_seed(0)
    policy = Policy(preset("cpu")).eval()
    envs = [make_env("libero_object", 0, EnvConfig()) for _ in range(batch)]
    runner = BatchedPolicyRunner(policy, policy.config.window, slots=batch)
    observations = []
    for i, env in enumerate(envs):
        env.fast_step = SETTINGS[setting][0]
        observations.append(env.reset(i))
        runner.start_slot(i, env.instruction, seed=i)
    _lockstep(envs, runner, observations, 5)  # warm-up: numba kernels, torch's first calls
    plain = _lockstep(envs, runner, observations, steps)
    timer = PartTimer()
    _instrument(timer, runner)
    cpu = time.process_time()
    wall = _lockstep(envs, runner, observations, steps)
    totals = (wall, time.process_time() - cpu)
    per_step = 1000 / (steps * batch)
    row = {"plain wall": plain * per_step}
    for k, clock in enumerate(("wall", "cpu")):
        parts = {p: timer.seconds.get((p, k), 0.0) * per_step for p in PARTS if p != "glue"}
        parts["glue"] = totals[k] * per_step - sum(parts.values())
        row.update({f"{p} {clock}": v for p, v in parts.items()}, **{f"total {clock}": totals[k] * per_step})
    for env in envs:
        env.close()
    return row


def run_child(setting: str, batch: int, steps: int) -> dict[str, float]:
    env = {**os.environ, "LP_NUM_THREADS": SETTINGS[setting][1]}
    cmd = [sys.executable, __file__, "--child", setting, "--batch", str(batch), "--steps", str(steps)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def _table(median: dict[str, dict[str, float]], clock: str) -> list[str]:
    columns = [f"{p} {clock}" for p in (*PARTS, "total")] + (["plain wall"] if clock == "wall" else [])
    first, last = median[next(iter(median))], median[list(median)[-1]]
    lines = ["| setting | " + " | ".join(columns) + " |", "|---|" + "---:|" * len(columns)]
    for setting, row in median.items():
        lines.append(f"| {setting} | " + " | ".join(f"{row[c]:.2f}" for c in columns) + " |")
    ratios = (f"{first[c] / last[c]:.2f}x" if last[c] > 0 else "n/a" for c in columns)
    return [*lines, "| first row / last row | " + " | ".join(ratios) + " |", ""]


def report(results: dict[str, list[dict[str, float]]], args: argparse.Namespace, load: tuple) -> str:
    keys = next(iter(results.values()))[0].keys()
    median = {s: {k: statistics.median(r[k] for r in runs) for k in keys} for s, runs in results.items()}
    lines = [
        f"## {time.strftime('%Y-%m-%d %H:%M')} on {platform.node()}: one env step, part by part ({os.cpu_count()} "
        f"CPUs, load avg {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f} at the start, "
        f"{os.getloadavg()[0]:.1f} at the end)",
        "",
        f"Command: `.venv/bin/python bench/bench_step.py --steps {args.steps} --rounds {args.rounds} "
        f"--batch {args.batch}`",
        "",
        f"ms per env step, median over {args.rounds} rounds of {args.steps} lockstep steps of {args.batch} "
        "LIBERO-OBJECT envs (fast LOD, `cpu` policy, 1 torch thread); each setting in its own process, the "
        "settings alternating. CPU time (the process's, all threads), then wall time (`plain wall`: the same "
        "steps untimed):",
        "",
        *_table(median, "cpu"),
        *_table(median, "wall"),
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench/results/eval.md")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--child", choices=sorted(SETTINGS), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.batch, args.steps)))
        return
    load = os.getloadavg()
    results: dict[str, list[dict[str, float]]] = {s: [] for s in SETTINGS}
    for r in range(args.rounds):
        for setting in SETTINGS:
            results[setting].append(row := run_child(setting, args.batch, args.steps))
            print(f"round {r} {setting}: " + ", ".join(f"{k} {v:.2f}" for k, v in row.items()), flush=True)
    text = report(results, args, load)
    print(text)
    with open(Path(args.out), "a") as f:
        f.write(text)


if __name__ == "__main__":
    main()
