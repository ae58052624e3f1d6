"""The main job: demos -> pretrain -> encode -> lifelong -> eval -> report for one protocol, resumable.

Re-running with the same options skips every finished stage and resumes an interrupted one.
"""

from __future__ import annotations

import argparse
import sys

from pipeline.run import GENERATED_LIFELONG_DEMOS, RunConfig, StageFailed, run_pipeline


def _csv(kind):
    return lambda text: tuple(kind(v.strip()) for v in text.split(",") if v.strip())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--suite", default="libero_object", help="protocol: libero_object, libero_goal, libero_50"
    )
    parser.add_argument(
        "--preset", default="cpu", help="cpu (default, this machine) or paper (GPU, official data)"
    )
    parser.add_argument(
        "--algos",
        type=_csv(str),
        default=RunConfig.algos,
        help=f"comma list of lifelong algorithms (default {','.join(RunConfig.algos)}; er is opt-in: slow)",
    )
    parser.add_argument("--seeds", type=_csv(int), default=(0,))
    parser.add_argument("--out", default=None, help="output directory (default runs/<suite>)")
    parser.add_argument("--data", help="use these demos (e.g. official LIBERO files) instead of generating")
    parser.add_argument(
        "--demos-base", type=int, default=RunConfig.demos_per_base_task, help="generated demos per base task"
    )
    parser.add_argument(
        "--demos-lifelong",
        type=int,
        default=RunConfig.demos_per_lifelong_task,
        help="demos per lifelong task: generated, and the first N of each file trained on (default "
        f"{GENERATED_LIFELONG_DEMOS} generated; with --data the protocol's, the paper's 10)",
    )
    parser.add_argument(
        "--tasks",
        default="all",
        help="tasks to generate demos for: comma-separated indices or names, or 'all' (default); "
        "pretraining uses the base tasks among them",
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--episodes",
        type=int,
        help="eval episodes per task and stage (default: 1 for cpu, 20 for paper)",
    )
    parser.add_argument(
        "--clip", help="CLIP model (local directory or cached hub id) for --preset paper; never downloads"
    )
    parser.add_argument("--max-steps", type=int, help="eval episode step limit (default per suite)")
    parser.add_argument("--pretrain-epochs", type=int)
    parser.add_argument(
        "--state-inputs",
        help="pretraining's --state-inputs (LeRobot LIBERO data, no joint angles: gripper_states,ee_pos)",
    )
    parser.add_argument("--lifelong-epochs", type=int)
    parser.add_argument("--stages", type=int, help="only the first N lifelong stages")
    parser.add_argument("--eval-base", action="store_true", help="also evaluate the base tasks")


def main(args: argparse.Namespace) -> int:
    try:
        report = run_pipeline(run_config(args))
    except StageFailed as failed:
        # the stage printed its own error; keep its exit code (2 bad input, 1 failure)
        print(f"error: {failed}", file=sys.stderr)
        return failed.code
    print(f"report: {report}")
    return 0


def run_config(args: argparse.Namespace) -> RunConfig:
    """The RunConfig these parsed options describe."""
    return RunConfig(
        suite=args.suite,
        preset=args.preset,
        algos=args.algos,
        seeds=args.seeds,
        out=args.out or f"runs/{args.suite}",
        data=args.data,
        demos_per_base_task=args.demos_base,
        demos_per_lifelong_task=args.demos_lifelong,
        demo_tasks=args.tasks,
        workers=args.workers,
        episodes=args.episodes,
        clip=args.clip,
        max_steps=args.max_steps,
        pretrain_epochs=args.pretrain_epochs,
        state_inputs=args.state_inputs,
        lifelong_epochs=args.lifelong_epochs,
        stages=args.stages,
        eval_base=args.eval_base,
    )
