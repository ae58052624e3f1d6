"""Train the lifelong stages of a protocol from a latent store.

Algorithms (docs/lifelong.md): the paper's Table 1 baselines ``sequential`` and ``er`` train every part that
pretraining trains (front head, decoder, GMM head; LoRA adapters with a LoRA preset) on windows their current
front builds from --input-store (``er`` replays the buffer's raw data; needs --data to size it);
``mlr`` (latent replay), ``mlr_ifa`` (MLR + Incremental Feature Adjustment), ``multitask`` (upper reference)
and the ablations ``sequential_frozen`` and ``er_frozen`` (raw frames through the frozen front; needs --data)
train the decoder and GMM head on store latents. A killed run resumes at the last finished stage when re-run
with the same arguments.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from eval.validation import RolloutValidator
    from featurestore.store import FeatureStore
    from pipeline.configs import LifelongStage


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.configs import STAGE_COMMANDS

    STAGE_COMMANDS["lifelong"].add_arguments(parser)


def stage_config(args: argparse.Namespace) -> LifelongStage:
    """The run's ``LifelongStage``: the preset, ``--config``, the flags, ``--set``; every value is
    checked here (``LifelongStage``, ``LifelongConfig`` and each algorithm's settings), before anything is read or written."""
    from pipeline.configs import STAGE_COMMANDS

    return STAGE_COMMANDS["lifelong"].from_args(args)


def _log_demo_counts(store: FeatureStore, protocol_count: int | None, preset: str) -> None:
    """Say how many demos per lifelong task the store holds (recorded in run.json); warn when a paper-preset
    run trains on other than the protocol's count."""
    import logging

    record = store.attrs.get("demos")
    if record is None:
        held, text = "?", "an unrecorded number of demos (a store `pipeline encode` did not make)"
    else:
        held = record["lifelong"]
        text = "every demo" if held is None else f"{held} demos"
    log = logging.getLogger(__name__)
    if preset == "paper" and held != protocol_count:
        log.warning(
            "%s holds %s per lifelong task; the paper's protocol uses %s (pipeline encode --demos-lifelong)",
            store.url,
            text,
            protocol_count,
        )
    else:
        log.info("%s holds %s per lifelong task", store.url, text)


def main(args: argparse.Namespace) -> int:
    run_lifelong(stage_config(args))
    return 0


def run_lifelong(stage: LifelongStage) -> Path:
    """Train ``stage``'s lifelong run (resumable) and return its run directory; the resolved config is written
    to OUT/config.yaml when the run has finished."""
    import torch

    from featurestore.errors import InputError
    from featurestore.store import FeatureStore
    from pipeline.config_layers import CONFIG_FILE, write_config
    from pipeline.raw_frames import HDF5FrameLoader
    from train.checkpoint import load_checkpoint
    from train.lifelong.algorithms import get_algorithm
    from train.lifelong.trainer import train_lifelong
    from train.protocols import get_protocol, task_name

    config = stage.lifelong
    algorithm = get_algorithm(config.algo)
    # The inputs, before the (slow) policy is built and anything is written.
    if stage.data is not None and not Path(stage.data).is_dir():
        raise InputError(f"--data {stage.data}: no such directory")
    if not Path(stage.checkpoint).is_file():
        raise InputError(f"--checkpoint: no such file {stage.checkpoint}")
    torch.set_num_threads(stage.threads)
    protocol = get_protocol(config.suite)
    if stage.tasks:
        protocol = protocol.restricted_by_name(list(stage.tasks))
    stages = [[task_name(t) for t in tasks] for tasks in protocol.stages]
    if stage.stages is not None:
        if not 1 <= stage.stages <= len(stages):
            raise InputError(f"--stages must be in 1..{len(stages)}, got {stage.stages}")
        stages = stages[: stage.stages]
    store = FeatureStore.open(stage.store)
    input_store = FeatureStore.open(stage.input_store) if stage.input_store else None
    for given in (store, input_store):  # before the policy is built (train_lifelong checks it too)
        if given is not None:
            given.check_complete()
    policy, _pcfg, _meta = load_checkpoint(stage.checkpoint)
    _log_demo_counts(store, protocol.demos.lifelong, stage.preset)
    loader = HDF5FrameLoader(stage.data) if algorithm.raw_buffer else None
    validator = _validator(stage) if config.selection.rule == "best" else None
    try:
        summaries = train_lifelong(
            store,
            policy,
            stage.checkpoint,
            config,
            stage.out,
            stages,
            [task_name(t) for t in protocol.base],
            frame_loader=loader,
            input_store=input_store,
            validator=validator,
        )
    finally:
        if validator is not None:
            validator.close()
    write_config(stage, Path(stage.out) / CONFIG_FILE)
    print(
        f"{'stage':>5}  {'new tasks':<48} {'steps':>6} {'replay':>6} {'buffer MiB':>10} {'BC':>8}  IFA pairs"
    )
    for s in summaries:
        pairs = "; ".join(f"{a} / {b}" for a, b in s.ifa_pairs) or "-"
        print(
            f"{s.stage + 1:>5}  {', '.join(s.new_tasks)[:48]:<48} {s.current_steps:>6} {s.replay_steps:>6} "
            f"{s.buffer_bytes / 2**20:>10.2f} {s.epoch_bc_loss[-1]:>8.3f}  {pairs}"
        )
        if s.validation_epochs:
            tried = ", ".join(
                f"{e}: {100 * v:.0f}%" for e, v in zip(s.validation_epochs, s.validation_success, strict=True)
            )
            print(f"       validation success by epoch ({tried}); kept epoch {s.kept_epoch}")
    if summaries:
        last = summaries[-1]
        print(
            f"trainable: {', '.join(last.trainable)} ({last.parameters.get('trainable', 0):,} parameters, "
            f"{last.parameters.get('frozen', 0):,} frozen)"
        )
    print(f"run directory: {stage.out} (settings: {CONFIG_FILE}, which --config reads back)")
    return Path(stage.out)


def _validator(stage: LifelongStage) -> RolloutValidator:
    """Rollouts on validation placements of the protocol's tasks, rendered as the policy's training frames were
    and stopped at the evaluation's horizon (``--keep best``)."""
    from eval.plan import EvalConfig, task_suites
    from eval.validation import RolloutValidator
    from pipeline.commands.eval import trained_lod
    from sim.envs import EnvConfig, RenderConfig

    selection = stage.lifelong.selection
    suites = task_suites(stage.lifelong.suite)
    horizon = EvalConfig(max_steps=selection.validate_max_steps)
    env_config = EnvConfig(render=RenderConfig(lod=trained_lod(stage.checkpoint)))
    return RolloutValidator(
        suites,
        env_config,
        episodes=selection.validate_episodes,
        seed=selection.seed,
        max_steps={suite: horizon.steps_for(suite) for suite in set(suites.values())},
    )
