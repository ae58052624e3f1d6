"""Inspect a feature store: `store info STORE [--json]`, `store verify STORE`, `store export-index STORE DIR`.

info: episodes, steps, tasks, bytes per step, total bytes. verify: index vs arrays vs attributes consistency
(and non-finite values, and with --sources the source files' hashes); exits 1 when it finds a problem.
export-index: the committed episodes and the tasks as DIR/store_episodes.parquet and DIR/store_tasks.parquet
(docs/tables.md).
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="store_command", metavar="ACTION", required=True)
    info = sub.add_parser("info", help="summary of a store")
    info.add_argument("store", help="store path or URL")
    info.add_argument("--json", action="store_true", help="print JSON")
    verify = sub.add_parser("verify", help="check a store's consistency (non-zero exit on problems)")
    verify.add_argument("store", help="store path or URL")
    verify.add_argument("--no-data", action="store_true", help="skip the scan for non-finite values")
    verify.add_argument("--sources", action="store_true", help="also re-hash the source files")
    export = sub.add_parser("export-index", help="episode and task index as Parquet tables")
    export.add_argument("store", help="store path or URL")
    export.add_argument("out", help="directory for store_episodes.parquet and store_tasks.parquet")


def main(args: argparse.Namespace) -> int:
    import json

    from featurestore.store import FeatureStore
    from featurestore.verify import summary, verify

    store = FeatureStore.open(args.store)
    if args.store_command == "export-index":
        from eval.tables import export_store_index

        for path in export_store_index(store, args.out).values():
            print(path)
        return 0
    if args.store_command == "info":
        info = summary(store)
        if args.json:
            print(json.dumps(info, indent=2))
        else:
            _print_info(info)
        return 0
    problems = verify(store, check_data=not args.no_data, check_sources=args.sources)
    for problem in problems:
        print(f"problem: {problem}")
    if not problems:
        print(f"{args.store}: ok ({len(store.episodes())} episodes, {store.n_steps} steps)")
    return 1 if problems else 0


def _print_info(info: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    console.print(
        f"[bold]{info['url']}[/] kind={info['kind']} fingerprint={info['fingerprint'][:16]}... "
        f"episodes={info['episodes']}/{info['episodes_planned']} steps={info['steps']} "
        f"complete={info['complete']}"
    )
    console.print(
        f"bytes/step: {info['bytes_per_step']} raw, {info['stored_bytes_per_step']:.0f} stored; "
        f"total stored {info['total_stored_bytes'] / 2**20:.2f} MiB"
    )
    arrays = Table("array", "shape per step", "dtype", "stored MiB")
    for name, a in info["arrays"].items():
        arrays.add_row(name, str(tuple(a["shape_tail"])), a["dtype"], f"{a['stored_bytes'] / 2**20:.2f}")
    console.print(arrays)
    tasks = Table("id", "task", "suite", "split", "episodes", "steps")
    for t in info["tasks"]:
        tasks.add_row(str(t["id"]), t["name"], t["suite"], t["split"], str(t["episodes"]), str(t["steps"]))
    console.print(tasks)
