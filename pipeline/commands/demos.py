"""Generate scripted-expert demonstrations in LIBERO's HDF5 format (DIR/<suite>/<task>_demo.hdf5).

Worker processes run the experts in MuJoCo with both cameras on; only successful episodes are kept.
A re-run skips complete files and resumes partial ones; a JSON summary (attempts, failures, success rates,
env steps/s) is written next to the files.
"""

from __future__ import annotations

import argparse
import json
import logging

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--suite", required=True, help="libero_object, libero_goal, ...")
    parser.add_argument(
        "--tasks",
        default="all",
        help="comma-separated task indices or names, or 'all' (default: all supported)",
    )
    parser.add_argument("--per-task", type=int, default=20, help="demos per task (default 20)")
    parser.add_argument(
        "--per-task-lifelong",
        type=int,
        default=None,
        help="demos per lifelong task (a protocol's lifelong tasks: 6-9 of LIBERO-OBJECT and LIBERO-GOAL); "
        "default --per-task",
    )
    parser.add_argument("--out", required=True, help="output data directory")
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="base seed of the experts' perturbations")
    parser.add_argument(
        "--init-offset",
        type=int,
        default=20,
        help="first fixed init state used (default 20: states 0-19 stay unseen for evaluation)",
    )
    parser.add_argument(
        "--max-steps", type=int, default=None, help="episode step limit (default: the suite's)"
    )
    parser.add_argument(
        "--multisamples", type=int, default=None, help="render multisampling (default: EnvConfig)"
    )
    parser.add_argument(
        "--render-lod",
        choices=("fast", "full"),
        default="fast",
        help="visual mesh/texture level of detail, recorded in the files (default fast; full = as shipped)",
    )
    parser.add_argument(
        "--push-rate",
        type=float,
        default=0.0,
        help="per-step probability of starting an execution push while the gripper is open: the expert's "
        "action is recorded, a pushed one executed (DART; default 0 = clean demonstrations)",
    )
    parser.add_argument(
        "--push-magnitude",
        type=float,
        default=0.5,
        help="push speed in action units, 1.0 = 0.05 m per step (default 0.5)",
    )


def _parse_tasks(suite: str, text: str) -> tuple[int, ...]:
    from sim.envs import resolve_task
    from sim.experts import supported_tasks

    if text.strip() == "all":
        return tuple(supported_tasks(suite))
    return tuple(resolve_task(suite, t.strip()).index for t in text.split(",") if t.strip())


def main(args: argparse.Namespace) -> int:
    import dataclasses

    from pipeline.demos.generate import DemoGenConfig, generate_demos
    from pipeline.demos.perturb import PushConfig
    from sim.envs import EnvConfig, RenderConfig

    render = RenderConfig(lod=args.render_lod)
    if args.multisamples is not None:
        render = dataclasses.replace(render, multisamples=args.multisamples)
    env = EnvConfig(render=render)
    # Every option range-checked (DemoGenConfig, PushConfig, RenderConfig) before the tasks are looked up in
    # LIBERO and anything is written; then the tasks.
    cfg = DemoGenConfig(
        suite=args.suite,
        tasks=(),
        out_dir=args.out,
        per_task=args.per_task,
        per_task_lifelong=args.per_task_lifelong,
        workers=args.workers,
        seed=args.seed,
        init_offset=args.init_offset,
        max_steps=args.max_steps,
        env=env,
        push=PushConfig(rate=args.push_rate, magnitude=args.push_magnitude),
    )
    cfg = dataclasses.replace(cfg, tasks=_parse_tasks(args.suite, args.tasks))
    summary = generate_demos(cfg)
    rows = [
        f"{e['index']:>2} {name[:60]:60s} {e['status']:18s} kept {e['kept']:>3}/{e['wanted']:<3}"
        + (f" success {e['successes']}/{e['attempts']}" if "attempts" in e else "")
        for name, e in summary["tasks"].items()
    ]
    print("\n".join(rows))
    print(json.dumps(summary["run"]))
    bad = [
        n
        for n, e in summary["tasks"].items()
        if e["status"] not in ("done",) and not e["status"].startswith("skip")
    ]
    return 1 if bad else 0
