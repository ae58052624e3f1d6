"""The main job: demos -> pretrain -> encode -> lifelong -> eval -> report for one protocol, resumable.

Re-running with the same options skips every finished stage and resumes an interrupted one.
"""

from __future__ import annotations

import argparse
import sys

from pipeline.run import RUN_SCALES, RunConfig, run_pipeline
from pipeline.stage_runner import StageFailed
from train.lifelong.algorithms import algorithm_names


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
        help=f"comma list of lifelong algorithms, of {', '.join(algorithm_names())} (default "
        f"{','.join(RunConfig.algos)}; er is opt-in: slow)",
    )
    parser.add_argument("--seeds", type=_csv(int), default=(0,))
    parser.add_argument("--out", default=None, help="output directory (default runs/<suite>)")
    parser.add_argument("--data", help="use these demos (e.g. official LIBERO files) instead of generating")
    parser.add_argument(
        "--scale",
        choices=sorted(RUN_SCALES),
        default=RunConfig.scale,
        help="named size of the run, the defaults of --demos-base, --demos-lifelong, --pretrain-epochs, "
        "--lifelong-epochs and --episodes: "
        + "; ".join(
            f"{name}: {s.demos_base}/{s.demos_lifelong} demos per base/lifelong task, "
            f"{s.pretrain_epochs or 'the preset default'} pretraining and "
            f"{s.lifelong_epochs or 'the preset default'} lifelong epochs (cpu), {s.episodes} episodes per cell"
            for name, s in RUN_SCALES.items()
        )
        + f" (default {RunConfig.scale})",
    )
    parser.add_argument("--demos-base", type=int, help="generated demos per base task (default: the scale's)")
    parser.add_argument(
        "--demos-lifelong",
        type=int,
        help="demos per lifelong task: generated, and the first N of each file trained on (default: the "
        "scale's; with --data the protocol's, the paper's 10)",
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
        help="eval episodes per task and stage (default: the scale's; 20 for --preset paper)",
    )
    parser.add_argument(
        "--clip", help="CLIP model (local directory or cached hub id) for --preset paper; never downloads"
    )
    parser.add_argument("--max-steps", type=int, help="eval episode step limit (default per suite)")
    parser.add_argument(
        "--pretrain-epochs",
        type=int,
        help="pretraining epochs (default: the scale's for --preset cpu, else the preset's)",
    )
    parser.add_argument(
        "--state-inputs",
        help="pretraining's --state-inputs (LeRobot LIBERO data, no joint angles: gripper_states,ee_pos)",
    )
    parser.add_argument(
        "--lifelong-epochs",
        type=int,
        help="epochs per lifelong stage (default: the scale's for --preset cpu, else the preset's)",
    )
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
        scale=args.scale,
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
