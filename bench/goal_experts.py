"""Success of the BDDL-planned expert (``sim.experts.composite.GoalExpert``) on LIBERO-50 tasks, as
``pipeline demos`` runs attempts: attempt a from fixed init state ``--init-offset`` + a, expert seed
``_attempt_seed(seed, task index, a)``, one env per task, cameras off, the suite's step limit. Each attempt is
appended to ``--out`` (JSON lines: task, attempt, success, steps, the stage it ended in, why).

    .venv/bin/python bench/goal_experts.py --tasks libero_90:19,libero_90:20 --attempts 20 --out rates.jsonl

``--tasks`` takes ``suite:index`` pairs or ``all`` (LIBERO-50's tasks in protocol order). ``--summary`` prints
the markdown table of docs/demos.md from ``--out`` instead of running anything.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.demos.generate import _attempt_seed  # noqa: E402
from sim.envs import EnvConfig, make_env  # noqa: E402
from sim.experts.base import UnsupportedTaskError  # noqa: E402
from sim.experts.composite import GoalExpert  # noqa: E402
from train.protocols import PROTOCOLS  # noqa: E402


def libero_50_refs() -> list[tuple[str, int]]:
    p = PROTOCOLS["libero_50"]
    return [(t.suite, t.index) for t in p.base + p.lifelong]


def run_task(suite: str, index: int, attempts: int, init_offset: int, seed: int) -> list[dict]:
    """``attempts`` episodes of the task; one record per attempt."""
    records = []
    with make_env(suite, index, EnvConfig(cameras=False)) as env:
        for a in range(attempts):
            t0 = time.perf_counter()
            try:
                expert = GoalExpert.from_bddl(env.task.bddl_file, _attempt_seed(seed, index, a))
            except UnsupportedTaskError as err:
                return [{"suite": suite, "index": index, "task": env.task.name, "unsupported": str(err)}]
            env.reset(init_offset + a)
            expert.reset(env)
            success = False
            while not success and env.steps < env.max_steps and not expert.failed:
                _, success = env.step(expert.act(env))
            reason = None if success else ("expert gave up" if expert.failed else "step limit")
            records.append(
                {
                    "suite": suite,
                    "index": index,
                    "task": env.task.name,
                    "attempt": a,
                    "success": success,
                    "steps": env.steps,
                    "stage": expert.index,
                    "stages": len(expert.stages),
                    "reason": reason,
                    "wall_s": round(time.perf_counter() - t0, 2),
                }
            )
            print(json.dumps(records[-1]), flush=True)
    return records


def summary(records: list[dict]) -> str:
    """Markdown rows, LIBERO-50 order: task, its stages' skills, successes / attempts, mean steps of the
    successes (min-max)."""
    from sim.experts.composite import stages
    from sim.experts.goal import parse_bddl, plan, scene_info, task_bddl_path

    by_task: dict[tuple[str, int], list[dict]] = {}
    for r in records:
        by_task.setdefault((r["suite"], r["index"]), []).append(r)
    p = PROTOCOLS["libero_50"]
    split = {(t.suite, t.index): "base" for t in p.base}
    split |= {(t.suite, t.index): f"stage {k}" for k, st in enumerate(p.stages, 1) for t in st}
    lines = ["| # | task | split | stages | success | mean steps (min-max) |", "|---|---|---|---|---|---|"]
    for i, ref in enumerate(libero_50_refs(), 1):
        recs = by_task.get(ref, [])
        task = parse_bddl(task_bddl_path(*ref))
        skills = " + ".join(st.step.skill.value for st in stages(plan(task.goal, scene_info(task))))
        name = f"{ref[0]} {ref[1]} `{task.path.stem}`"
        if not recs or "unsupported" in recs[0]:
            state = "no expert" if recs else "not measured"
            lines.append(f"| {i} | {name} | {split[ref]} | {skills} | {state} | |")
            continue
        ok = [r["steps"] for r in recs if r["success"]]
        steps = f"{sum(ok) / len(ok):.1f} ({min(ok)}-{max(ok)})" if ok else ""
        lines.append(f"| {i} | {name} | {split[ref]} | {skills} | {len(ok)}/{len(recs)} | {steps} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default="all", help="suite:index,... or all (LIBERO-50)")
    ap.add_argument("--attempts", type=int, default=20)
    ap.add_argument("--init-offset", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True, help="JSON lines, appended")
    ap.add_argument("--summary", action="store_true", help="print the table of --out's records and exit")
    args = ap.parse_args()
    if args.summary:
        print(summary([json.loads(line) for line in args.out.read_text().splitlines() if line.strip()]))
        return
    refs = (
        libero_50_refs()
        if args.tasks == "all"
        else [(s, int(i)) for s, i in (t.split(":") for t in args.tasks.split(","))]
    )
    with args.out.open("a") as f:
        for suite, index in refs:
            recs = run_task(suite, index, args.attempts, args.init_offset, args.seed)
            for r in recs:
                f.write(json.dumps(r) + "\n")
            f.flush()
            ok = sum(bool(r.get("success")) for r in recs)
            print(f"{suite} {index}: {ok}/{len(recs)}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
