"""Write demonstrations in another format: `export lerobot DATA OUT`, LIBERO HDF5 demos as a LeRobot v3.0 dataset.

DATA is a demo directory as `pipeline demos` writes it (DATA/<suite>/<task>_demo.hdf5); OUT, a new directory,
gets the dataset: meta/info.json, tasks, episodes and stats, one data Parquet file and one mp4 per camera per
task (`--codec h264_lossless`, the default, reads back to the same frames; `av1` is LeRobot's own lossy
encoding). Every input file is checked before anything is written; OUT appears only when complete. Fields:
docs/lerobot.md ("Export").
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.demos.lerobot_video import DEFAULT_GOP, VIDEO_CODECS

    sub = parser.add_subparsers(dest="export_format", metavar="FORMAT", required=True)
    lerobot = sub.add_parser("lerobot", help="a LeRobot v3.0 dataset (parquet + mp4)")
    lerobot.add_argument("data", help="demo directory: DATA/<suite>/<task>_demo.hdf5")
    lerobot.add_argument("out", help="the dataset directory to create (must not exist)")
    lerobot.add_argument(
        "--suite",
        action="append",
        default=[],
        help="export this suite's folder only (repeatable; default: every suite folder of DATA)",
    )
    lerobot.add_argument(
        "--codec",
        choices=tuple(VIDEO_CODECS),
        default="h264_lossless",
        help="video encoding (default h264_lossless: lossless RGB H.264; av1: LeRobot's default, lossy)",
    )
    lerobot.add_argument(
        "--gop",
        type=int,
        default=DEFAULT_GOP,
        help=f"key frame every N frames (default {DEFAULT_GOP}, LeRobot's: cheap random access; larger: smaller "
        "files)",
    )


def main(args: argparse.Namespace) -> int:
    from pipeline.demos.lerobot_export import ExportConfig, export_lerobot

    out = export_lerobot(ExportConfig(args.data, args.out, tuple(args.suite), args.codec, args.gop))
    print(out)
    return 0
