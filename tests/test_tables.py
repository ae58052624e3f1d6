"""Parquet tables (`eval.tables`): documented schemas, round trips, the torn episode log, the report's dataset
over runs, the training tables of a run, the store index export."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from eval.records import EpisodeLog, EpisodeRecord
from eval.tables import (
    RUN_TABLES,
    SCHEMAS,
    RunKey,
    check_schema,
    read_table,
    write_episodes_table,
    write_table,
)
from featurestore.errors import InputError

DOC = Path(__file__).resolve().parents[1] / "docs" / "tables.md"
IDENTITY = ["run", "algo", "suite", "seed"]


def _documented() -> dict[str, list[tuple[str, str, bool, str]]]:
    """docs/tables.md: heading -> [(column, type, nullable, meaning)] of the table under it."""
    tables: dict[str, list[tuple[str, str, bool, str]]] = {}
    current = None
    for line in DOC.read_text().splitlines():
        if heading := re.fullmatch(r"### `?([^`]+)`?", line):
            current = tables.setdefault(heading.group(1), [])
        elif current is not None and (
            row := re.fullmatch(r"\| `(\w+)` \| (\w+) \| (yes|no) \| (.*) \|", line)
        ):
            current.append((row.group(1), row.group(2), row.group(3) == "yes", row.group(4)))
    return tables


def test_schemas_are_the_documented_ones():
    documented = _documented()
    identity = documented.pop("Run identity columns")
    assert set(documented) == set(SCHEMAS)
    for name, schema in SCHEMAS.items():
        columns = [(f.name, str(f.type), f.nullable, f.metadata[b"description"].decode()) for f in schema]
        if schema.names[:4] == IDENTITY:
            assert columns[:4] == identity, name
            columns = columns[4:]
        assert columns == documented[name], name
        assert schema.metadata == {b"table": name.encode(), b"schema_version": b"1"}


def _example(field: pa.Field, k: int):
    values = {
        pa.string(): f"v{k}",
        pa.int32(): k,
        pa.int64(): 10**10 + k,
        pa.float64(): 0.5 + k,
        pa.bool_(): k % 2 == 0,
    }
    return None if field.nullable and k == 1 else values[field.type]


@pytest.mark.parametrize("name", sorted(SCHEMAS))
def test_tables_round_trip(tmp_path, name):
    schema = SCHEMAS[name]
    rows = [{f.name: _example(f, k) for f in schema} for k in range(3)]
    path = write_table(tmp_path / f"{name}.parquet", name, rows)
    table = read_table(path, name)
    assert table.schema.equals(schema, check_metadata=True)
    assert pq.read_schema(path).equals(schema, check_metadata=True)
    assert table.to_pylist() == rows
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{name}.parquet"]  # no temporary left
    with pytest.raises(ValueError, match="columns"):
        write_table(tmp_path / "x.parquet", name, [{**rows[0], "extra": 1}])


def test_wrong_or_unreadable_table_names_the_file(tmp_path):
    other = write_table(tmp_path / "metrics.parquet", "metrics", [])
    with pytest.raises(InputError, match=r"metrics\.parquet: columns .* 'success' table"):
        read_table(other, "success")
    junk = tmp_path / "junk.parquet"
    junk.write_text("not parquet")
    with pytest.raises(InputError, match=r"junk\.parquet: not a readable Parquet file"):
        check_schema(junk, "episodes")


def _record(k: int, stage: int = 0) -> EpisodeRecord:
    return EpisodeRecord(
        stage, "libero_object", f"task{k % 2}", "lifelong", k, k % 50, 1000 + k, 40 + k, k % 3 == 0, 1.5, "w0"
    )


def test_torn_episode_log_yields_a_table_of_its_complete_lines(tmp_path):
    log = EpisodeLog(tmp_path / "episodes.jsonl")
    records = [_record(k) for k in range(3)]
    for r in records:
        log.append(r)
    with open(log.path, "ab") as f:  # an eval killed mid-write
        f.write(json.dumps(dataclasses.asdict(_record(3)))[:30].encode())
    key = RunKey("/runs/a", "mlr", "libero_object", 4)
    path = write_episodes_table(tmp_path, key)
    rows = read_table(path, "episodes").to_pylist()
    assert len(rows) == 3
    first = rows[0]
    assert (first["run"], first["algo"], first["suite"], first["seed"]) == (
        "/runs/a",
        "mlr",
        "libero_object",
        4,
    )
    assert first["task_suite"] == "libero_object" and first["episode_seed"] == 1000
    assert [(r["task"], r["episode"], r["steps"], r["success"]) for r in rows] == [
        (r.task, r.episode, r.steps, r.success) for r in records
    ]
    assert write_episodes_table(tmp_path / "none", key) is None  # no log, no table


def test_eval_writes_its_tables_from_the_log_and_the_matrix(tmp_path):
    """What `pipeline eval --run` writes at its end (and, for the episodes, after a failure too)."""
    from eval.plan import EvalPlan

    run = tmp_path / "run"
    (run / "stages").mkdir(parents=True)
    meta = {
        "suite": "libero_object",
        "algo": "mlr",
        "config": {"seed": 2},
        "stages": [["task0"], ["task1"]],
        "lifelong_tasks": ["task0", "task1"],
        "base_tasks": [],
        "pretrain_checkpoint": str(tmp_path / "policy.pt"),
    }
    (run / "run.json").write_text(json.dumps(meta))
    for k in range(2):
        (run / "stages" / f"stage_{k:02d}.pt").write_bytes(b"weights")
    source = {"kind": "run", "path": str(run.resolve()), "mode": "mean"}
    plan = EvalPlan(run / "eval", [], {"source": source}, run_dir=run)
    records = [_record(0, stage=0), _record(0, stage=1), _record(1, stage=1)]
    for r in records:
        plan.episode_log.append(r)
    plan.write_episodes_table()
    plan.write_results(records)
    key = (str(run.resolve()), "mlr", "libero_object", 2)
    for name in ("episodes", "success", "metrics"):
        table = read_table(run / RUN_TABLES[name], name).to_pylist()
        assert {(r["run"], r["algo"], r["suite"], r["seed"]) for r in table} == {key}, name
    success = read_table(run / RUN_TABLES["success"], "success").to_pylist()
    assert [(c["stage"], c["task"], c["successes"], c["episodes"], c["rate"]) for c in success] == [
        (0, "task0", 1, 1, 1.0),
        (0, "task1", 0, 0, None),
        (1, "task0", 1, 1, 1.0),
        (1, "task1", 0, 1, 0.0),
    ]
    (metrics,) = read_table(run / RUN_TABLES["metrics"], "metrics").to_pylist()
    assert metrics["complete"] and (metrics["fwt"], metrics["nbt"], metrics["auc"]) == (0.5, 0.0, 0.5)

    checkpoint_eval = EvalPlan(
        tmp_path / "ckpt_eval", [], {"source": {"kind": "checkpoint", "path": "/p.pt"}}
    )
    checkpoint_eval.episode_log.append(_record(0, stage=-1))
    checkpoint_eval.write_episodes_table()
    (row,) = read_table(tmp_path / "ckpt_eval" / "episodes.parquet", "episodes").to_pylist()
    assert (row["run"], row["algo"], row["suite"], row["seed"], row["stage"]) == (
        "/p.pt",
        None,
        None,
        None,
        -1,
    )
