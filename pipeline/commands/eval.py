"""Roll out policies in LIBERO: every stage of a lifelong run, or one checkpoint, and record each episode.

`--run RUN`: for each finished stage, the full policy (frozen front + that stage's decoder and head) on every
lifelong task learned so far (`--tasks all` adds the base tasks); writes RUN/eval/{episodes.jsonl,
success_matrix.json, summary.json, eval_config.json}. `--checkpoint CKPT --suite S`: one policy on the
protocol's base (default), lifelong or all tasks; writes --out (default CKPT_DIR/eval_<ckpt name>).
Beside the JSON files, Parquet tables (docs/tables.md): episodes.parquet, and for runs success.parquet and
metrics.parquet; episodes.parquet is also written when the eval fails or is interrupted.
Episode k starts from the task's fixed init state k mod 50; an interrupted eval resumes from its records.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from train.config import ACT_MODES

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--run", help="lifelong run directory (train.lifelong.rundir layout)")
    what.add_argument("--checkpoint", help="a policy checkpoint (e.g. the pretrain checkpoint)")
    parser.add_argument("--suite", help="protocol for --checkpoint: libero_object, libero_goal, libero_50")
    parser.add_argument(
        "--tasks",
        choices=("base", "lifelong", "all"),
        help="which tasks (default: lifelong for --run, base for --checkpoint)",
    )
    parser.add_argument("--only", help="comma-separated task names: evaluate only these of the chosen tasks")
    parser.add_argument(
        "--cells",
        choices=("all", "own", "last"),
        default="all",
        help="for --run: every (stage, task) cell (default), each task at the stage that learned it only"
        " (own: the cells FWT reads), or the last stage only (last); records are shared, so a later"
        " --cells all evaluates only what is missing",
    )
    parser.add_argument("--episodes", type=int, default=20, help="episodes per task and stage (default 20)")
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    parser.add_argument(
        "--batch",
        type=int,
        default=1,
        help="envs each worker steps in lockstep, with one batched policy forward per step (default 1)",
    )
    parser.add_argument("--scheduler", help="dask scheduler address: run the episodes on that cluster")
    parser.add_argument(
        "--max-steps",
        type=int,
        help="max env steps per episode (default per suite: 280 OBJECT, 300 GOAL, 400 LIBERO-90, 520 LIBERO-10)",
    )
    parser.add_argument("--seed", type=int, default=0, help="eval seed (per-episode seeds derive from it)")
    parser.add_argument(
        "--mode",
        choices=ACT_MODES,
        default="mean",
        help="GMM action: the most likely mode's mean, a sample, the mean of a mode drawn by the mixture"
        " weights (mode_sample, robomimic's low-noise evaluation), or the most likely mode's mean on the"
        " gripper side (open/close) whose modes weigh more in total (gripper_vote)",
    )
    parser.add_argument("--env-cache", type=int, default=4, help="envs kept per worker (one per task)")
    parser.add_argument(
        "--render-lod",
        choices=("fast", "full"),
        help="render level of detail (default: the one the policy's training frames were rendered at)",
    )
    parser.add_argument("--out", help="output directory (default RUN/eval, or CKPT_DIR/eval_<ckpt name>)")


def main(args: argparse.Namespace) -> int:
    from eval.plan import EvalConfig, check_settings, checkpoint_plan, run_plan
    from eval.workers import run_episodes
    from featurestore.errors import InputError
    from sim.envs import EnvConfig, RenderConfig
    from train.protocols import get_protocol

    config = EvalConfig(  # every option range-checked, before any file is read or written
        episodes=args.episodes,
        max_steps=args.max_steps,
        seed=args.seed,
        mode=args.mode,
        tasks=args.tasks or ("lifelong" if args.run else "base"),
        workers=args.workers,
        env_cache=args.env_cache,
        batch=args.batch,
        cells=args.cells,
    )
    if args.run and args.suite:
        raise InputError("--suite is for --checkpoint; a run directory records its own suite")
    if args.checkpoint:
        if not args.suite:
            raise InputError("--checkpoint needs --suite (libero_object, libero_goal or libero_50)")
        get_protocol(args.suite)  # InputError naming --suite
        if not Path(args.checkpoint).is_file():
            raise InputError(f"--checkpoint: no such file {args.checkpoint}")
    env_config = EnvConfig(render=RenderConfig(lod=_render_lod(args)))
    if args.run:
        plan = run_plan(args.run, config, env_config, args.out)
    else:
        ckpt = Path(args.checkpoint)
        out = args.out or ckpt.parent / f"eval_{ckpt.stem}"
        plan = checkpoint_plan(ckpt, args.suite, config, env_config, out)
    if args.only:
        plan = plan.restricted([t.strip() for t in args.only.split(",") if t.strip()])
    check_settings(plan)
    log.info("%d episodes planned (%s), writing %s", len(plan.jobs), config.tasks, plan.out)
    try:
        run_episodes(
            plan.jobs, plan.episode_log, workers=config.workers, scheduler=args.scheduler, batch=config.batch
        )
    finally:
        plan.write_episodes_table()
    records = plan.records()
    summary = plan.write_results(records)
    _print(summary)
    return 0


def _render_lod(args: argparse.Namespace) -> str:
    """``--render-lod``, else the LOD of the frames the policy was trained on; a mismatch is logged, since
    data rendered one way must never be evaluated the other way without saying so."""
    from featurestore.errors import InputError
    from sim.render_lod import level_of_identity, lod_identity, recorded_identity
    from train.checkpoint import trained_render_lod
    from train.lifelong.rundir import LifelongRunDir

    checkpoint = args.checkpoint or LifelongRunDir(args.run).meta["pretrain_checkpoint"]
    trained = recorded_identity(trained_render_lod(checkpoint)) if Path(checkpoint).is_file() else None
    if args.render_lod is None:
        if trained is None:
            raise InputError(
                f"no checkpoint {checkpoint} to read the training frames' LOD from: pass --render-lod"
            )
        log.info("rendering at LOD %r, the policy's training frames' (%s)", trained, checkpoint)
        return level_of_identity(trained)
    if trained is not None and lod_identity(args.render_lod) != trained:
        log.warning(
            "--render-lod %s: the policy was trained on frames rendered at %s", args.render_lod, trained
        )
    return args.render_lod


def _print(summary: dict) -> None:
    for cell in summary["cells"]:
        stage = "ckpt" if cell["stage"] < 0 else f"stage {cell['stage'] + 1}"
        print(
            f"{stage:>8}  {cell['split']:<8}  {cell['successes']:>3}/{cell['episodes']:<3} "
            f"{100 * cell['success_rate']:5.1f}%  {cell['task']}"
        )
    if summary.get("success_rate") is not None:
        print(f"overall success {100 * summary['success_rate']:.1f}% over {summary['episodes']} episodes")
    matrix = summary.get("matrix")
    if matrix:
        print("success matrix r[stage][task] (%):")
        for i, row in enumerate(matrix["r"]):
            print(f"  stage {i + 1}: " + " ".join("   -  " if x is None else f"{100 * x:5.1f}" for x in row))
        if matrix.get("metrics"):
            m = matrix["metrics"]
            nbt = "n/a" if m["nbt"] is None else f"{100 * m['nbt']:.1f}"
            print(f"FWT {100 * m['fwt']:.1f}  NBT {nbt}  AUC {100 * m['auc']:.1f}")
