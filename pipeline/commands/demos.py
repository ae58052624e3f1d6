"""Generate scripted-expert demonstrations in LIBERO's HDF5 format (DIR/<suite>/<task>_demo.hdf5).

Worker processes run the experts in MuJoCo with both cameras on; only successful episodes are kept.
A re-run skips complete files and resumes partial ones; a JSON summary (attempts, failures, success rates,
env steps/s) is written next to the files.
"""

from __future__ import annotations

import argparse
import json
import logging
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pipeline.demos.generate import DemoGenConfig

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.configs import STAGE_COMMANDS

    STAGE_COMMANDS["demos"].add_arguments(parser)


def stage_config(args: argparse.Namespace) -> DemoGenConfig:
    """What to generate: every option range-checked (``DemoGenConfig``, ``PushConfig``, ``RenderConfig``)
    before the tasks are looked up in LIBERO and anything is written."""
    from pipeline.configs import STAGE_COMMANDS

    return STAGE_COMMANDS["demos"].from_args(args)


def main(args: argparse.Namespace) -> int:
    summary = run_demos(stage_config(args))
    bad = [
        n for n, e in summary["tasks"].items() if e["status"] != "done" and not e["status"].startswith("skip")
    ]
    return 1 if bad else 0


def run_demos(cfg: DemoGenConfig) -> dict[str, Any]:
    """Generate (or complete) ``cfg``'s demo files, print a line per task and return the summary; the resolved
    config is in OUT/<suite>/demos_summary.json (``config``), and in every file's generation record."""
    from pipeline.demos.generate import generate_demos

    summary = generate_demos(cfg)
    rows = [
        f"{e['index']:>2} {name[:60]:60s} {e['status']:18s} kept {e['kept']:>3}/{e['wanted']:<3}"
        + (f" success {e['successes']}/{e['attempts']}" if "attempts" in e else "")
        for name, e in summary["tasks"].items()
    ]
    print("\n".join(rows))
    print(json.dumps(summary["run"]))
    return summary
