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
from typing import TYPE_CHECKING

from train.config import LOSS_STEPS

if TYPE_CHECKING:
    from featurestore.store import FeatureStore


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", required=True, help="latent store written by `pipeline encode`")
    parser.add_argument("--checkpoint", required=True, help="pretrained policy checkpoint")
    from train.lifelong.algorithms import algorithm_names

    parser.add_argument(  # checked in main (an InputError naming the option, as every other option)
        "--algo", required=True, help=f"lifelong algorithm: {', '.join(algorithm_names())} (docs/lifelong.md)"
    )
    parser.add_argument("--out", required=True, help="run directory")
    parser.add_argument(
        "--suite", default="libero_object", help="protocol: libero_object, libero_goal, libero_50"
    )
    parser.add_argument("--preset", default="cpu", help="optimisation preset: cpu, paper, tiny")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--data",
        help="demo directory (raw frames: er_frozen's replay, the size of er's and er_frozen's buffer)",
    )
    parser.add_argument(
        "--input-store",
        help="for sequential and er (the front trains): the front's inputs for the lifelong tasks' demos, a "
        "backbone store (pipeline encode --kind backbone --checkpoint CKPT), or a frames store with a LoRA "
        "backbone (--kind frames)",
    )
    parser.add_argument(
        "--tasks",
        help="comma-separated LIBERO names of the protocol tasks to keep (default all): base and lifelong "
        "tasks left out are dropped, with the stages they leave empty",
    )
    parser.add_argument("--stages", type=int, help="train only the first N stages (after --tasks)")
    parser.add_argument("--epochs", type=int, help="epochs per stage (default: the preset's)")
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--lr", type=float)
    parser.add_argument(
        "--loss-steps", choices=LOSS_STEPS, help="BC loss on the window's last step or on every step"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads for training (default 1)")
    parser.add_argument("--replay-p", type=float, help="probability a finished task's step is kept (0.5)")
    parser.add_argument(
        "--gripper-hold-steps",
        type=int,
        help="hold the fingers in the state token for 0..N steps after each gripper flip of the current tasks'"
        " windows, as pretraining does (default: the preset's; cpu 12, paper 0 = plain BC)",
    )
    parser.add_argument(
        "--gripper-hold-weight",
        type=float,
        help="loss weight of the held steps (default: the preset's; cpu 3)",
    )
    ifa = parser.add_argument_group("IFA ablations")
    ifa.add_argument("--alpha", type=float, help="margin scale (default per suite: 0.3 / 0.7 / 0.1)")
    ifa.add_argument("--lam", type=float, help="IFA loss weight (0.1)")
    ifa.add_argument("--distance", choices=("angle", "cosine"))
    ifa.add_argument("--reference", choices=("language", "mean-global"))
    ifa.add_argument("--pair-proportion", type=float, help="top proportion of pairs in every modality (0.5)")
    ifa.add_argument("--modalities", help="similarity modalities, comma separated (agentview,language)")


def build_config(args: argparse.Namespace):
    """The run's LifelongConfig: the preset, then every option given on the command line; every option is
    range-checked here (``LifelongConfig`` and ``IFAConfig``), before anything is read or written."""
    import copy
    import dataclasses

    from featurestore.errors import InputError, require
    from train.lifelong.config import LIFELONG_PRESETS

    if args.preset not in LIFELONG_PRESETS:
        raise InputError(
            f"--preset: unknown preset {args.preset!r}; choose one of {sorted(LIFELONG_PRESETS)}"
        )
    config = copy.deepcopy(LIFELONG_PRESETS[args.preset])
    top = {
        "epochs": args.epochs,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "replay_probability": args.replay_p,
        "loss_steps": args.loss_steps,
        "gripper_hold_steps": args.gripper_hold_steps,
        "gripper_hold_weight": args.gripper_hold_weight,
    }
    config = dataclasses.replace(
        config,
        suite=args.suite,
        algo=args.algo,
        seed=args.seed,
        **{k: v for k, v in top.items() if v is not None},
    )
    modalities = tuple(m.strip() for m in args.modalities.split(",")) if args.modalities else None
    ifa = {
        "alpha": args.alpha,
        "lam": args.lam,
        "distance": args.distance,
        "reference": args.reference,
        "pair_proportion": args.pair_proportion,
        "modalities": modalities,
    }
    config.ifa = dataclasses.replace(config.ifa, **{k: v for k, v in ifa.items() if v is not None})
    require(args.threads >= 1, "--threads", ">= 1", args.threads)
    require(args.stages is None or args.stages >= 1, "--stages", ">= 1", args.stages)
    return config


def _log_demo_counts(store: FeatureStore, protocol_count: int | None, preset: str) -> None:
    """Say how many demos per lifelong task the store holds (recorded in run.json); warn when a paper-preset
    run trains on other than the protocol's count."""
    import logging

    record = store.attrs.get("demos")
    if record is None:
        held, text = "?", "an unrecorded number of demos (encoded before the record)"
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
    from pathlib import Path

    import torch

    from featurestore.errors import InputError
    from featurestore.store import FeatureStore
    from pipeline.raw_frames import HDF5FrameLoader
    from train.checkpoint import load_checkpoint
    from train.lifelong.algorithms import get_algorithm
    from train.lifelong.trainer import train_lifelong
    from train.protocols import get_protocol, task_name

    config = build_config(args)
    algorithm = get_algorithm(config.algo)
    # The inputs, before the (slow) policy is built and anything is written.
    if args.data is not None and not Path(args.data).is_dir():
        raise InputError(f"--data {args.data}: no such directory")
    if not Path(args.checkpoint).is_file():
        raise InputError(f"--checkpoint: no such file {args.checkpoint}")
    torch.set_num_threads(args.threads)
    protocol = get_protocol(config.suite)
    if args.tasks:
        protocol = protocol.restricted_by_name([t.strip() for t in args.tasks.split(",") if t.strip()])
    stages = [[task_name(t) for t in stage] for stage in protocol.stages]
    if args.stages is not None:
        if not 1 <= args.stages <= len(stages):
            raise InputError(f"--stages must be in 1..{len(stages)}, got {args.stages}")
        stages = stages[: args.stages]
    store = FeatureStore.open(args.store)
    input_store = FeatureStore.open(args.input_store) if args.input_store else None
    for given in (store, input_store):  # before the policy is built (train_lifelong checks it too)
        if given is not None:
            given.check_complete()
    policy, _pcfg, _meta = load_checkpoint(args.checkpoint)
    _log_demo_counts(store, protocol.demos.lifelong, args.preset)
    loader = HDF5FrameLoader(args.data) if algorithm.raw_buffer else None
    summaries = train_lifelong(
        store,
        policy,
        args.checkpoint,
        config,
        args.out,
        stages,
        [task_name(t) for t in protocol.base],
        frame_loader=loader,
        input_store=input_store,
    )
    print(
        f"{'stage':>5}  {'new tasks':<48} {'steps':>6} {'replay':>6} {'buffer MiB':>10} {'BC':>8}  IFA pairs"
    )
    for s in summaries:
        pairs = "; ".join(f"{a} / {b}" for a, b in s.ifa_pairs) or "-"
        print(
            f"{s.stage + 1:>5}  {', '.join(s.new_tasks)[:48]:<48} {s.current_steps:>6} {s.replay_steps:>6} "
            f"{s.buffer_bytes / 2**20:>10.2f} {s.epoch_bc_loss[-1]:>8.3f}  {pairs}"
        )
    if summaries:
        last = summaries[-1]
        print(
            f"trainable: {', '.join(last.trainable)} ({last.parameters.get('trainable', 0):,} parameters, "
            f"{last.parameters.get('frozen', 0):,} frozen)"
        )
    print(f"run directory: {args.out}")
    return 0
