"""One attempt of the BDDL-planned expert (``sim.experts.composite.GoalExpert``) on a LIBERO-50 task, as
``bench/goal_experts.py`` runs it (fixed init state ``--init-offset`` + attempt, expert seed
``_attempt_seed(seed, task index, attempt)``), with the cameras on: a contact sheet of both cameras (upright) and a
trace, every ``--every`` steps, of the running stage, its expert's phase and waypoint, the hand and the stage's
object. For looking at why an attempt fails.

    .venv/bin/python bench/expert_trace.py --task libero_90:42 --attempt 3 --out /tmp/trace_42_3
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.demos.contact_sheet import save_sheet, upright  # noqa: E402
from pipeline.demos.generate import _attempt_seed  # noqa: E402
from sim.envs import CAMERAS, EnvConfig, make_env  # noqa: E402
from sim.experts.composite import GoalExpert  # noqa: E402
from sim.experts.scene import body_pos, eef_pose  # noqa: E402


def phase(expert: GoalExpert) -> tuple[str, str]:
    """The running stage expert's own stage and its current waypoint's name (``-`` where it has none)."""
    e = expert.experts[expert.index]
    inner = getattr(e, "place", None) if getattr(e, "stage", None) == "place" else None
    e = inner if inner is not None else e
    follower = getattr(e, "follower", None)
    wp = follower.current if follower is not None else None
    return str(getattr(e, "stage", "-")), wp.name if wp is not None else "-"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, help="suite:index")
    ap.add_argument("--attempt", type=int, default=0)
    ap.add_argument("--init-offset", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=10, help="frames on the contact sheet")
    ap.add_argument("--every", type=int, default=10, help="trace a line every this many steps")
    ap.add_argument("--size", type=int, default=256, help="camera image side, pixels")
    ap.add_argument("--out", type=Path, required=True, help="writes OUT.png and OUT.jsonl")
    args = ap.parse_args()
    suite, index = args.task.split(":")
    frames: list[dict[str, np.ndarray]] = []
    trace = []
    with make_env(suite, int(index), EnvConfig(camera_size=args.size)) as env:
        expert = GoalExpert.from_bddl(env.task.bddl_file, _attempt_seed(args.seed, int(index), args.attempt))
        obs = env.reset(args.init_offset + args.attempt)
        expert.reset(env)
        frames.append(obs)
        success = False
        while not success and env.steps < env.max_steps and not expert.failed:
            obs, success = env.step(expert.act(env))
            frames.append(obs)
            if env.steps % args.every == 0 or success or expert.failed:
                obj = expert.stages[expert.index].step.obj
                stage, wp = phase(expert)
                trace.append(
                    {
                        "step": env.steps,
                        "stage": expert.index,
                        "skill": expert.stages[expert.index].step.skill.value,
                        "phase": stage,
                        "waypoint": wp,
                        "eef": [round(float(v), 3) for v in eef_pose(env)[0]],
                        obj: [round(float(v), 3) for v in body_pos(env, obj)],
                    }
                )
                print(json.dumps(trace[-1]), flush=True)
    print(f"success={success} steps={env.steps} failed={expert.failed}", flush=True)
    idx = np.unique(np.linspace(0, len(frames) - 1, num=min(args.frames, len(frames))).round().astype(int))
    rows = [np.concatenate([upright(frames[i][k]) for i in idx], axis=1) for k in CAMERAS]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_sheet(np.concatenate(rows, axis=0), args.out.with_suffix(".png"))
    args.out.with_suffix(".jsonl").write_text("".join(json.dumps(t) + "\n" for t in trace))


if __name__ == "__main__":
    main()
