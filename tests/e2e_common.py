"""What the end-to-end modules share: `pipeline run` as a console command in a subprocess, and its outputs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
MAX_STEPS = 40  # per eval episode: the tiny runs check plumbing, not success
TIMEOUT_S = 1800  # a hang guard: a run took 2.7 min un-niced here, 11 min at nice 10 beside other jobs
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}  # conftest sets the headless MUJOCO_GL for the children too
ALGOS = ("sequential", "mlr")
#: The tiny protocol: task 0 as the base task, task 6 as the one lifelong stage, one demo each, the tiny preset,
#: sequential and mlr, one eval episode of MAX_STEPS, one stage at a time (also bench/kill_harness.py's run).
TINY_RUN = [
    "run",
    "--suite",
    "libero_object",
    "--preset",
    "tiny",
    "--tasks",
    "0,6",
    "--demos-base",
    "1",
    "--demos-lifelong",
    "1",
    "--stages",
    "1",
    "--algos",
    ",".join(ALGOS),
    "--seeds",
    "0",
    "--episodes",
    "1",
    "--max-steps",
    str(MAX_STEPS),
    "--workers",
    "1",
]


def cli_command(argv: list[str], out: Path) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", *argv, "--out", str(out)]


def run_cli(argv: list[str], out: Path) -> subprocess.CompletedProcess:
    """Run ``pipeline ARGV --out OUT`` to completion; fail the test with its stderr if it fails."""
    proc = subprocess.run(
        cli_command(argv, out), cwd=REPO, env=ENV, capture_output=True, text=True, timeout=TIMEOUT_S
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def pretrained_checkpoint(out: Path) -> dict:
    return torch.load(out / "pretrain" / "policy.pt", map_location="cpu", weights_only=False)
