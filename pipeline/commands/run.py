"""The main job: demos -> pretrain -> encode -> lifelong -> eval -> report for one protocol, resumable.

Re-running with the same options skips every finished stage and resumes an interrupted one; so does
``--config OUT/run_config.json``, the settings the run was made with.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from pipeline.config_layers import ConfigCommand
from pipeline.run import RunConfig, run_pipeline
from pipeline.stage_runner import StageFailed

ALIASES = {
    "--demos-base": "demos_per_base_task",
    "--demos-lifelong": "demos_per_lifelong_task",
    "--tasks": "demo_tasks",
    "--max-steps": "max_steps",
    "--pretrain-epochs": "pretrain_epochs",
    "--state-inputs": "state_inputs",
    "--lifelong-epochs": "lifelong_epochs",
    "--batch-mix": "batch_mix",
    "--replay-share": "replay_share",
    "--eval-base": "eval_base",
}


def _defaults(given: dict[str, Any]) -> dict[str, Any]:
    """The output directory follows the suite: runs/<suite>."""
    return {"out": f"runs/{given.get('suite', RunConfig.suite)}"}


COMMAND = ConfigCommand(RunConfig, ALIASES, _defaults)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    COMMAND.add_arguments(parser)


def main(args: argparse.Namespace) -> int:
    try:
        report = run_pipeline(run_config(args))
    except StageFailed as failed:
        # the stage printed its own error; keep its exit code (2 bad input, 1 failure)
        print(f"error: {failed}", file=sys.stderr)
        return failed.code
    print(f"report: {report}")
    return 0


def output(args: argparse.Namespace) -> str:
    """The run directory this command writes (``pipeline.output_lock`` holds it)."""
    return run_config(args).out


def run_config(args: argparse.Namespace) -> RunConfig:
    """The RunConfig the layers describe: the defaults, ``--config`` (e.g. an earlier run's run_config.json),
    the flags, ``--set``."""
    return COMMAND.from_args(args)
