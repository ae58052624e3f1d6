"""Lifelong training throughput of the trainer itself (``train.lifelong.trainer.train_lifelong``): optimizer steps
per second of an ``mlr`` run on a real latent store, one torch thread, for the code of each ``--code`` tree
(this checkout, and e.g. a worktree of an older commit), run alternately in fresh processes so that load
drifts hit every tree alike. Only the trainer's public entry point is used, so any commit that has it can be
timed. ``--profile`` adds a torch-profiler table of the first tree's stage 1.

    git worktree add /tmp/old 3ff8d7d
    python bench/bench_lifelong_steps.py --store runs/main/latents.zarr --checkpoint runs/main/pretrain/policy.pt \
        --code /tmp/old --code . --repeats 2 --out bench/results/lifelong_steps.md
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WORKER = r"""
import json, sys, time
sys.path.insert(0, sys.argv[1])
import torch
torch.set_num_threads(1)
import dataclasses
import train
assert train.__file__.startswith(sys.argv[1]), f"imported {train.__file__}, not the tree {sys.argv[1]}"
from featurestore.store import FeatureStore
from train.checkpoint import load_checkpoint
from train.lifelong.config import LIFELONG_PRESETS
from train.lifelong.trainer import train_lifelong
from train.protocols import get_protocol, task_name

store_url, ckpt, out, epochs, stages, profile = sys.argv[2:8]
store = FeatureStore.open(store_url)
policy, _cfg, _meta = load_checkpoint(ckpt)
config = dataclasses.replace(LIFELONG_PRESETS["cpu"], algo="mlr", epochs=int(epochs))
protocol = get_protocol(config.suite)
names = [[task_name(t) for t in s] for s in protocol.stages][: int(stages)]
base = [task_name(t) for t in protocol.base]
if profile != "-":
    from torch.profiler import ProfilerActivity, profile as torch_profile
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        summaries = train_lifelong(store, policy, ckpt, config, out, names[:1], base)
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=18)
    open(profile, "w").write(table)
else:
    summaries = train_lifelong(store, policy, ckpt, config, out, names, base)
print(json.dumps([{"stage": s.stage + 1, "steps": s.optimizer_steps, "seconds": s.wall_seconds,
                   "data_seconds": s.data_seconds, "windows": s.current_steps + s.replay_steps}
                  for s in summaries]))
"""


def time_tree(code: Path, args: argparse.Namespace, profile: str = "-") -> list[dict]:
    with tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        command = [
            sys.executable,
            "-c",
            WORKER,
            str(code.resolve()),
            args.store,
            args.checkpoint,
            str(Path(out) / "run"),
            str(args.epochs),
            str(args.stages),
            profile,
        ]
        result = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
        if result.returncode != 0:
            raise SystemExit(f"{code}: the trainer failed:\n{result.stderr[-3000:]}")
        return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--store", required=True, help="latent store of a LIBERO-OBJECT run")
    parser.add_argument("--checkpoint", required=True, help="the store's pretrained policy")
    parser.add_argument("--code", type=Path, action="append", required=True, help="a source tree to time")
    parser.add_argument("--epochs", type=int, default=3, help="epochs per stage")
    parser.add_argument("--stages", type=int, default=2, help="stages per timed run (2: one with replay)")
    parser.add_argument("--repeats", type=int, default=2, help="timed runs per tree, alternating trees")
    parser.add_argument("--profile", action="store_true", help="also profile the first tree's stage 1")
    parser.add_argument("--note", default="", help="a paragraph on the conditions (machine, load)")
    parser.add_argument("--out", type=Path, required=True, help="markdown results file")
    args = parser.parse_args()
    rates: dict[str, list[list[float]]] = {str(c): [] for c in args.code}
    for _ in range(args.repeats):
        for code in args.code:
            stages = time_tree(code, args)
            rates[str(code)].append([s["steps"] / s["seconds"] for s in stages])
            print(code, stages, flush=True)
    lines = [
        "# Lifelong trainer throughput: optimizer steps per second (mlr, cpu preset, one thread)",
        "",
        f"Command: `python bench/bench_lifelong_steps.py {shlex.join(sys.argv[1:])}`",
        "",
        *([args.note, ""] if args.note else []),
        f"{args.epochs} epochs per stage, batch 32, window 8, every-step loss on the new task's windows, held fingers"
        f" (the `cpu` preset); runs alternate between trees ({args.repeats} each).",
        "",
        "| code | "
        + " | ".join(f"stage {k + 1} steps/s" for k in range(args.stages))
        + " | mean | vs first |",
        "|---" * (args.stages + 3) + "|",
    ]
    first = None
    for code, runs in rates.items():
        per_stage = [sum(r[k] for r in runs) / len(runs) for k in range(args.stages)]
        mean = sum(per_stage) / len(per_stage)
        first = first or mean
        cells = " | ".join(f"{v:.2f}" for v in per_stage)
        lines.append(f"| `{code}` | {cells} | {mean:.2f} | {mean / first:.2f}x |")
    if args.profile:
        with tempfile.NamedTemporaryFile("r", suffix=".txt") as prof:
            time_tree(args.code[0], args, profile=prof.name)
            lines += ["", f"Profile of `{args.code[0]}`, stage 1 (torch profiler, self CPU time):", "", "```"]
            lines += [*Path(prof.name).read_text().splitlines(), "```"]
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
