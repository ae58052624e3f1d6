"""Upgrade lifelong run directories, feature stores, policy checkpoints and `pipeline run` outputs in place to
the formats this code reads.

PATH is one of them (a run directory holding run.json, a store, either file of a checkpoint, X.pt or
X.safetensors, a `pipeline run` output holding progress.json) or a directory holding them, whose every one is
upgraded (pipeline.artefacts; a `pipeline run` output with every artefact below it). A run directory gets its
named loss terms and the record of what trains (train.lifelong.migrate); a store the checksums of the episodes
it committed without them, a digest of every attribute, and the records `pipeline encode` keeps that it lacks,
with the values its code assumed (pipeline.store_migrate); a checkpoint its render LOD in the header and its
whole config (train.checkpoint_migrate); a `pipeline run` output's progress.json its format version and, for a
stage recorded by its argv before the config tree, the tree that argv resolves to (pipeline.run_progress).
Each is upgraded atomically (its version written last, or each file whole with its own), an artefact already
current is left as it is, so running the command twice changes nothing; one in a version this code does not
know, or one that cannot be upgraded, is refused with its path (docs/reliability.md).
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "dir",
        metavar="PATH",
        help="a lifelong run directory, a feature store, a policy checkpoint, a `pipeline run` --out, or a "
        "directory of them",
    )


def output(args: argparse.Namespace) -> str:
    """The path this command rewrites (``pipeline.output_lock`` holds it)."""
    return args.dir


def main(args: argparse.Namespace) -> int:
    from pipeline.artefacts import artefacts_below

    for artefact in artefacts_below(args.dir):
        print(f"{artefact.path}: {artefact.kind} {artefact.migrate()}")
    return 0
