"""Closed-loop evaluation throughput of `pipeline eval`, side by side across source trees and settings.

For each ``--code`` tree and each ``--setting WORKERS:BATCH`` (``auto``: the tree's own default), one process
imports that tree, saves an untrained `cpu` policy with it (speed does not depend on the weights, and every
episode then runs to ``--max-steps``, so every run makes the same env steps) and times the tree's own
`pipeline eval --checkpoint` on the first ``--tasks`` LIBERO-OBJECT base tasks, worker start and env builds
included. Rounds alternate trees and settings so a change in the machine's load falls on all of them alike.

    git worktree add /tmp/old 1b2ea84
    .venv/bin/python bench/eval_throughput.py --code /tmp/old --code . --setting 1:1 --setting 2:1 \
        --setting 1:4 --setting auto --out bench/results/eval_throughput.md

A tree whose `pipeline eval` has no ``--batch`` (before lockstep batches) takes only ``W:1`` settings (its defaults
were ``1:1``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

WORKER = r"""
import json, sys, time
tree, out, tasks, episodes, max_steps, workers, batch, lod = sys.argv[1:9]
sys.path.insert(0, tree)
import torch
import train
assert train.__file__.startswith(tree), f"imported {train.__file__}, not the tree {tree}"
from pipeline.cli import main
from train.checkpoint import save_checkpoint
from train.config import preset
from train.policy import Policy
from train.protocols import get_protocol, task_name

torch.manual_seed(0)
policy = Policy(preset("cpu")).eval()
ckpt = save_checkpoint(f"{out}/cpu.pt", policy, policy.config, {"seed": 0})
names = [task_name(t) for t in get_protocol("libero_object").base][: int(tasks)]
argv = ["eval", "--checkpoint", str(ckpt), "--suite", "libero_object", "--tasks", "base", "--only",
        ",".join(names), "--episodes", episodes, "--max-steps", max_steps, "--out", f"{out}/eval"]
if lod != "-":
    argv += ["--render-lod", lod]
if workers != "auto":
    argv += ["--workers", workers] + (["--batch", batch] if batch != "1" else [])
start = time.perf_counter()
code = main(argv)
wall = time.perf_counter() - start
assert code in (0, None), f"pipeline eval exited {code}"
records = [json.loads(line) for line in open(f"{out}/eval/episodes.jsonl")]
print(json.dumps({"wall_s": wall, "episodes": len(records), "steps": sum(r["steps"] for r in records)}))
"""


def has_batches(code: Path) -> bool:
    """Whether the tree's `pipeline eval` has lockstep batches (``--batch``)."""
    return "def lockstep_batches" in (code / "eval" / "workers.py").read_text()


def has_render_lod(code: Path) -> bool:
    """Whether the tree renders at a level of detail of its own (``--render-lod``)."""
    return (code / "sim" / "render_lod.py").is_file() or (code / "eval" / "render_lod.py").is_file()


def run_setting(code: Path, setting: str, args: argparse.Namespace) -> dict | None:
    """Time one `pipeline eval` of ``code`` at ``setting`` (``W:B`` or ``auto``) in a fresh process; None for
    a batch the tree cannot run."""
    workers, batch = ("auto", "auto") if setting == "auto" else setting.split(":")
    if batch != "1" and not has_batches(code):
        return None  # before lockstep batches the defaults were one worker, one env: the 1:1 setting
    with tempfile.TemporaryDirectory() as out:
        tree = str(code.resolve())
        env = {**os.environ, "PYTHONPATH": tree}
        command = [sys.executable, "-c", WORKER, tree, out, str(args.tasks), str(args.episodes),
                   str(args.max_steps), workers, batch, args.render_lod if has_render_lod(code) else "-"]  # fmt: skip
        result = subprocess.run(command, env=env, capture_output=True, text=True, check=False, cwd=tree)
        if result.returncode != 0:
            raise SystemExit(f"{code} {setting}: pipeline eval failed:\n{result.stderr[-3000:]}")
        return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--code", type=Path, action="append", required=True, help="a source tree to time")
    parser.add_argument(
        "--setting", action="append", required=True, help="WORKERS:BATCH, or auto (the tree's defaults)"
    )
    parser.add_argument("--tasks", type=int, default=2, help="first N LIBERO-OBJECT base tasks")
    parser.add_argument("--episodes", type=int, default=8, help="episodes per task")
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument(
        "--render-lod", default="fast", help="LOD for trees that have one (an untrained policy records none)"
    )
    parser.add_argument("--out", default="bench/results/eval_throughput.md")
    args = parser.parse_args()
    start_load = os.getloadavg()
    results: dict[tuple[str, str], list[dict]] = {}
    for _ in range(args.rounds):
        for setting in args.setting:
            for code in args.code:
                if (r := run_setting(code, setting, args)) is None:
                    continue
                results.setdefault((str(code), setting), []).append(r)
                print(code, setting, r, flush=True)
    end_load = os.getloadavg()
    base = statistics.median(r["steps"] / r["wall_s"] for r in next(iter(results.values())))
    command = " ".join(
        ["python bench/eval_throughput.py", *[f"--code {c}" for c in args.code],
         *[f"--setting {s}" for s in args.setting], f"--tasks {args.tasks} --episodes {args.episodes}",
         f"--max-steps {args.max_steps} --rounds {args.rounds} --render-lod {args.render_lod}"]
    )  # fmt: skip
    lines = [
        f"## {time.strftime('%Y-%m-%d %H:%M')} on {platform.node()} ({os.cpu_count()} CPUs, load avg "
        f"{start_load[0]:.1f} at the start, {end_load[0]:.1f} at the end)",
        "",
        f"Command: `{command}`",
        "",
        f"{args.tasks} LIBERO-OBJECT base tasks x {args.episodes} episodes of {args.max_steps} steps (untrained "
        f"`cpu` policy), rendered at LOD `{args.render_lod}` where the tree has one, `pipeline eval` end to end including worker start and env builds; medians over "
        f"{args.rounds} round(s), trees and settings alternating.",
        "",
        "| code | setting (workers:batch) | wall s | episodes / hour | env steps / s | vs first row |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for (code, setting), runs in results.items():
        wall = statistics.median(r["wall_s"] for r in runs)
        rate = statistics.median(r["steps"] / r["wall_s"] for r in runs)
        lines.append(
            f"| `{code}` | {setting} | {wall:.1f} | "
            f"{3600 * runs[0]['episodes'] / wall:.0f} | {rate:.1f} | {rate / base:.2f}x |"
        )
    text = "\n".join(lines) + "\n\n"
    print(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "a") as f:
        f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
