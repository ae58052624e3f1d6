"""Encode demonstrations into a feature store with the frozen front (dask job, resumable).

--kind latents: the M tokens of a pretrained policy's front per step (--checkpoint), for lifelong training.
--kind backbone: cached backbone features + proprio + actions for pretraining (--preset or --checkpoint), or
  for the lifelong algorithms that train the front (sequential, er: --input-store of `pipeline lifelong`).
--kind frames: raw frames + proprio + actions (no encoder), the input store of a LoRA backbone.
Each frame is encoded once; episodes are committed to the index after their data, so a re-run resumes.
Per task the first N demos in demo-key order are encoded: by default the protocol's counts (every base demo,
10 per lifelong task: the paper's), recorded in the store; a re-run with other counts is refused.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from featurestore.store import FeatureStore
    from pipeline.encode import EncodeConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.configs import STAGE_COMMANDS

    STAGE_COMMANDS["encode"].add_arguments(parser)


def stage_config(args: argparse.Namespace) -> EncodeConfig:
    """The job's ``EncodeConfig``: the suite's demo counts and this machine's cores, ``--config``, the named
    options, ``--set``; checked by ``EncodeConfig`` and ``EncoderSpec`` before anything is read or written."""
    from pipeline.configs import STAGE_COMMANDS

    return STAGE_COMMANDS["encode"].from_args(args)


def main(args: argparse.Namespace) -> int:
    run_encode_stage(stage_config(args))
    return 0


def run_encode_stage(config: EncodeConfig) -> FeatureStore:
    """Encode the job (resumable), print the store's size and return it; the config is recorded in the
    store's ``encode`` attribute (``pipeline store info`` shows it)."""
    from featurestore.verify import summary
    from pipeline.encode import run_encode

    store = run_encode(config)
    info = summary(store)
    print(
        f"{config.store}: {info['episodes']} episodes, {info['steps']} steps, "
        f"{info['stored_bytes_per_step']:.0f} stored bytes/step, {info['total_stored_bytes'] / 2**20:.1f} MiB"
    )
    return store
