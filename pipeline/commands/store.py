"""Inspect and repair a feature store: `store info|verify|repair|export-index STORE`.

info: episodes, steps, tasks, bytes per step, total bytes. verify: index vs arrays vs attributes consistency,
attributes edited since the store wrote them, and every damaged episode by id, task and source file (a chunk
that does not decode, a missing shard, data that differs from its checksum, non-finite values; with --sources
the source files' hashes); exits 1 when it finds a problem. repair: re-encodes exactly the damaged episodes
with the store's recorded encode job (a store of an older schema version is upgraded by `pipeline migrate`).
export-index: the committed episodes and the tasks as DIR/store_episodes.parquet and DIR/store_tasks.parquet
(docs/tables.md). Damage and what each command prints: docs/reliability.md.
"""

from __future__ import annotations

import argparse

from featurestore.errors import InputError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="store_command", metavar="ACTION", required=True)
    info = sub.add_parser("info", help="summary of a store")
    info.add_argument("store", help="store path or URL")
    info.add_argument("--json", action="store_true", help="print JSON")
    verify = sub.add_parser("verify", help="check a store's consistency (non-zero exit on problems)")
    verify.add_argument("store", help="store path or URL")
    verify.add_argument(
        "--no-data",
        action="store_true",
        help="skip decoding and hashing every episode (attributes, index and missing shards only)",
    )
    verify.add_argument("--sources", action="store_true", help="also re-hash the source files")
    repair = sub.add_parser(
        "repair", help="re-encode the damaged episodes of a store (exit 1 if any is left)"
    )
    repair.add_argument("store", help="store path or URL")
    repair.add_argument("--dry-run", action="store_true", help="list the damaged episodes, change nothing")
    repair.add_argument(
        "--workers", type=int, default=0, help="encode worker processes (default 0: in this process)"
    )
    repair.add_argument("--scheduler", help="dask scheduler address for the re-encode")
    export = sub.add_parser("export-index", help="episode and task index as Parquet tables")
    export.add_argument("store", help="store path or URL")
    export.add_argument("out", help="directory for store_episodes.parquet and store_tasks.parquet")


def output(args: argparse.Namespace) -> str | None:
    """The store `store repair` rewrites (``pipeline.output_lock`` holds it); the other actions write none."""
    return args.store if args.store_command == "repair" else None


def main(args: argparse.Namespace) -> int:
    import json

    from featurestore.store import FeatureStore
    from featurestore.verify import summary, verify

    if args.store_command == "repair":
        return _repair(args)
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


def _repair(args: argparse.Namespace) -> int:
    """Report the damaged episodes; re-encode them with the store's recorded job (``pipeline encode`` re-plans
    the same episodes and encodes the un-committed ones), or un-commit them for the command that made the
    store; then verify."""
    from featurestore.store import FeatureStore
    from featurestore.verify import scan, verify
    from pipeline.encode import config_of_store, run_encode

    if args.workers < 0:
        raise InputError(f"--workers must be >= 0, got {args.workers}")
    store = FeatureStore.open(args.store, mode="r" if args.dry_run else "a")
    found = scan(store)
    for d in found.damage:
        print(f"damaged: {store.describe(d.episode_id)}: array {d.array!r} {d.reason}")
    ids = found.episode_ids
    if not ids:
        print(f"{args.store}: no damaged episodes")
    elif args.dry_run:
        print(f"{args.store}: {len(ids)} damaged episode(s), ids {ids} (dry run: nothing changed)")
        return 1
    elif "encode" in store.attrs:
        print(f"{args.store}: re-encoding {len(ids)} damaged episode(s), ids {ids}")
        run_encode(config_of_store(store, args.workers, args.scheduler))
    else:
        store.invalidate(ids)
        print(
            f"{args.store}: {len(ids)} damaged episode(s) un-committed, ids {ids}; this store "
            f"(kind {store.attrs.get('kind')!r}) was not made by `pipeline encode`: re-run the command that made "
            "it with the same options (`pipeline pretrain`, or `pipeline encode --kind frames`, for a frames "
            "store) to rebuild exactly them"
        )
    problems = verify(FeatureStore.open(args.store))
    for problem in problems:
        print(f"problem: {problem}")
    if not problems:
        print(f"{args.store}: ok")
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
