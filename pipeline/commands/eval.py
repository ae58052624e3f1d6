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
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from eval.parallelism import Parallelism
    from eval.plan import EvalConfig
    from pipeline.configs import EvalStage

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.configs import STAGE_COMMANDS

    STAGE_COMMANDS["eval"].add_arguments(parser)


def stage_config(args: argparse.Namespace) -> EvalStage:
    """The eval's ``EvalStage``: every option range-checked (``EvalStage``, ``EvalConfig``) before any file is
    read or written."""
    from pipeline.configs import STAGE_COMMANDS

    return STAGE_COMMANDS["eval"].from_args(args)


def main(args: argparse.Namespace) -> int:
    run_eval(stage_config(args))
    return 0


def run_eval(stage: EvalStage) -> Path:
    """Roll out ``stage``'s episodes (resuming from the records already written), write the results and return
    their directory; the resolved config is written to OUT/config.yaml (the eval's own settings also to
    eval_config.json)."""
    from eval.plan import check_settings, checkpoint_plan, run_plan
    from eval.workers import pending, run_episodes
    from featurestore.errors import InputError
    from pipeline.config_layers import CONFIG_FILE, write_config
    from sim.envs import EnvConfig, RenderConfig
    from train.protocols import get_protocol

    config = stage.eval
    if stage.checkpoint:
        get_protocol(stage.suite)  # InputError naming --suite
        if not Path(stage.checkpoint).is_file():
            raise InputError(f"--checkpoint: no such file {stage.checkpoint}")
    env_config = EnvConfig(render=RenderConfig(lod=_render_lod(stage)))
    if stage.run:
        plan = run_plan(stage.run, config, env_config, stage.out)
    else:
        ckpt = Path(stage.checkpoint)
        out = stage.out or ckpt.parent / f"eval_{ckpt.stem}"
        plan = checkpoint_plan(ckpt, stage.suite, config, env_config, out)
    if stage.only:
        plan = plan.restricted(list(stage.only))
    check_settings(plan)
    log.info("%d episodes planned (%s), writing %s", len(plan.jobs), config.tasks, plan.out)
    spread = _parallelism(config, len(pending(plan.jobs, plan.episode_log)), env_config.render.lod)
    try:
        run_episodes(
            plan.jobs, plan.episode_log, workers=spread.workers, scheduler=stage.scheduler, batch=spread.batch
        )
    finally:
        plan.write_episodes_table()
    records = plan.records()
    summary = plan.write_results(records)
    write_config(stage, Path(plan.out) / CONFIG_FILE)
    _print(summary)
    return Path(plan.out)


def _parallelism(config: EvalConfig, episodes: int, lod: str) -> Parallelism:
    """``--workers`` and ``--batch``, each chosen from the machine where not given (``eval.parallelism``)."""
    from eval.parallelism import choose, usable_cores

    spread = choose(episodes, config.env_cache, lod, config.workers, config.batch)
    if spread.chosen:
        idle = (
            ""
            if spread.idle_cores is None
            else f"{spread.idle_cores} of {usable_cores()} usable cores idle, "
        )
        log.info(
            "%d worker(s) x %d env(s) in lockstep, chosen from the machine (%s%.1f GiB available;"
            " --workers / --batch to set them)",
            spread.workers,
            spread.batch,
            idle,
            spread.memory_gib,
        )
    return spread


def _render_lod(stage: EvalStage) -> str:
    """``--render-lod``, else the LOD of the frames the policy was trained on; a mismatch is logged, since
    data rendered one way must never be evaluated the other way without saying so."""
    from sim.render_lod import lod_identity, recorded_identity
    from train.checkpoint import trained_render_lod
    from train.lifelong.rundir import LifelongRunDir

    checkpoint = stage.checkpoint or LifelongRunDir(stage.run).meta["pretrain_checkpoint"]
    if stage.lod is None:
        return trained_lod(checkpoint)
    trained = recorded_identity(trained_render_lod(checkpoint)) if Path(checkpoint).is_file() else None
    if trained is not None and lod_identity(stage.lod) != trained:
        log.warning("--render-lod %s: the policy was trained on frames rendered at %s", stage.lod, trained)
    return stage.lod


def trained_lod(checkpoint: str | Path) -> str:
    """The render LOD of the frames ``checkpoint``'s policy was trained on (it is evaluated at the same)."""
    from featurestore.errors import InputError
    from sim.render_lod import level_of_identity, recorded_identity
    from train.checkpoint import trained_render_lod

    if not Path(checkpoint).is_file():
        raise InputError(
            f"no checkpoint {checkpoint} to read the training frames' LOD from: pass --render-lod"
        )
    trained = recorded_identity(trained_render_lod(checkpoint))
    log.info("rendering at LOD %r, the policy's training frames' (%s)", trained, checkpoint)
    return level_of_identity(trained)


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
            nbt = "n/a" if m["nbt"] is None else f"{100 * m['nbt']:z.1f}"
            print(f"FWT {100 * m['fwt']:z.1f}  NBT {nbt}  AUC {100 * m['auc']:z.1f}")
