"""Representative command lines of every stage command and `pipeline run`, and the config trees they resolve
to (with `pipeline run`'s planned stage trees), as plain dicts: what `tests/test_cli_equivalence.py` compares
with the trees recorded before the CLI was generated from the schema (`tests/data/resolved_trees_before.json`).

``python -m tests.resolved_trees FILE``, from the repository root, writes them (run on the commit whose trees
are to be recorded).
"""

from __future__ import annotations

import json
import shlex
import sys
from typing import Any

COMMAND_LINES: list[list[str]] = [
    shlex.split(line)
    for line in """
demos --suite libero_object --per-task 20 --per-task-lifelong 10 --out d
demos --suite libero_goal --tasks 0,1,2 --workers 1 --seed 3 --out d
demos --suite libero_goal --out d --push-rate 0.1 --render-lod full
demos --suite libero_object --out d --max-steps 200 --multisamples 4
demos --suite libero_object --out d --init-offset 5 --push-magnitude 0.3
pretrain --data d --out p
pretrain --data d --out p --preset paper --clip some/dir --epochs 3
pretrain --data d --out p --preset tiny --seed 3 --tasks 'a, b'
pretrain --data d --out p --feature-block 4 --state-inputs gripper_states,ee_pos
pretrain --data d --out p --batch-size 8 --loss-steps all
pretrain --data d --out p --gripper-hold-steps 4 --gripper-hold-weight 2
pretrain --data d --out p --start-fit-min 0 --reseeds 1 --max-windows 9
pretrain --data d --out p --proprio-noise 0.1 --gripper-switch-weight 3
pretrain --data d --out p --text-lora-rank 0 --preset paper
pretrain --data d --out p --workers 1 --threads 2 --resume --no-progress
pretrain --data d --out p --store s.zarr --suite libero_goal
pretrain --data d --out p --set policy.vision.feature_block=4
encode --checkpoint p.pt --data d --store s.zarr
encode --kind backbone --preset cpu --data d --store b.zarr --tasks 0
encode --checkpoint p.pt --data d --store s.zarr --demos-lifelong all
encode --checkpoint p.pt --data d --store s.zarr --demos-base 5 --batch 8
encode --checkpoint p.pt --data d --store s.zarr --backbone-store a.zarr
encode --checkpoint p.pt --data d --store s --backbone-store a --backbone-store b
encode --kind frames --preset cpu --data d --store f --suite libero_goal
encode --checkpoint p.pt --data d --store s --workers 1 --torch-threads 2
encode --checkpoint p.pt --data d --store s --scheduler tcp://h:8786
lifelong --store s --checkpoint p.pt --out r
lifelong --store s --checkpoint p.pt --out r --algo mlr --preset paper
lifelong --store s --checkpoint p.pt --out r --preset tiny --seed 2
lifelong --store s --checkpoint p.pt --out r --epochs 40 --lr 3e-4
lifelong --store s --checkpoint p.pt --out r --batch-mix fixed --replay-share 0.33
lifelong --store s --checkpoint p.pt --out r --keep best --validate-every 2
lifelong --store s --checkpoint p.pt --out r --keep best --validate-from 0.5
lifelong --store s --checkpoint p.pt --out r --validate-episodes 3 --validate-max-steps 280
lifelong --store s --checkpoint p.pt --out r --alpha 0.5 --lam 0.2
lifelong --store s --checkpoint p.pt --out r --distance cosine --pair-proportion 0.3
lifelong --store s --checkpoint p.pt --out r --modalities language
lifelong --store s --checkpoint p.pt --out r --algo ewc --ewc-lambda 10 --ewc-gamma 0.5
lifelong --store s --checkpoint p.pt --out r --tasks a,b --stages 2 --threads 2
lifelong --store s --checkpoint p.pt --out r --algo er --data d --input-store i
lifelong --store s --checkpoint p.pt --out r --replay-p 0.3 --batch-size 16
lifelong --store s --checkpoint p.pt --out r --gripper-hold-steps 0 --gripper-hold-weight 2
lifelong --store s --checkpoint p.pt --out r --loss-steps all --suite libero_goal
lifelong --store s --checkpoint p.pt --out r --set lifelong.lr=1e-3 --set lifelong.ifa.alpha=0.5
eval --run r
eval --run r --cells own --episodes 10 --workers 1 --batch 4
eval --checkpoint p.pt --suite libero_object --tasks base --only t1,t2
eval --checkpoint p.pt --suite libero_goal --episodes 10 --max-steps 600
eval --run r --mode gripper_vote --render-lod full --seed 4 --env-cache 2
eval --run r --tasks all --scheduler tcp://h:8786 --out e
report runs/a runs/b
report runs/a --no-umap --video 1:T1:0 --video 2:T2:1 --umap-stage 2
report runs/a --umap-run runs/a --umap-store s --umap-per-task 50 --seed 1
report runs/a --out rep --no-video
run
run --suite libero_object --scale comparison
run --suite libero_object --scale comparison --seeds 0,1,2 --algos mlr,er
run --suite libero_goal --algos mlr,er --seeds 0,2 --workers 1
run --suite libero_object --keep best --episodes 3 --max-steps 200
run --suite libero_object --demos-base 5 --demos-lifelong 4 --tasks 0,1,6,7
run --suite libero_object --pretrain-epochs 2 --lifelong-epochs 3 --stages 1
run --suite libero_object --batch-mix fixed --replay-share 0.25 --fronts shared
run --suite libero_object --eval-base --state-inputs gripper_states,ee_pos --out o
run --suite libero_50 --data official --preset paper --clip clip/dir
""".strip().splitlines()
]


def resolved(argv: list[str]) -> dict[str, Any]:
    """The config tree ``pipeline ARGV`` resolves to, as a dict; for `pipeline run` also its planned stages'
    trees, by stage name."""
    from featurestore.persist import to_dict
    from pipeline.cli import build_parser

    args = build_parser().parse_args(argv)
    if argv[0] != "run":
        from pipeline.configs import STAGE_COMMANDS

        return {"config": to_dict(STAGE_COMMANDS[argv[0]].from_args(args))}
    from pipeline.commands.run import run_config
    from pipeline.run import plan_stages

    config = run_config(args)
    stages = {
        s.name: {"command": s.command, "config": to_dict(s.config), "after": list(s.after)}
        for s in plan_stages(config)
    }
    return {"config": to_dict(config), "stages": stages}


def fixed_machine() -> None:
    """The encode command's machine-dependent default (one worker per core) fixed at 2."""
    import pipeline.encode

    pipeline.encode.default_workers = lambda: 2


if __name__ == "__main__":
    fixed_machine()
    trees = {" ".join(argv): resolved(argv) for argv in COMMAND_LINES}
    with open(sys.argv[1], "w") as file:
        json.dump(trees, file, indent=1, sort_keys=True)
        file.write("\n")
