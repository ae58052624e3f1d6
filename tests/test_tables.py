"""Parquet tables (`eval.tables`): documented schemas, round trips, the torn episode log, the report's dataset
over runs, the training tables of a run, the store index export."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from eval.records import EpisodeLog, EpisodeRecord
from eval.report import (
    aggregate,
    load_run_result,
    plot_lifelong_losses,
    results_from_tables,
    write_run_tables,
)
from eval.tables import (
    RUN_TABLES,
    SCHEMAS,
    RunKey,
    check_schema,
    read_table,
    run_dataset,
    write_episodes_table,
    write_table,
)
from featurestore.episodes import EpisodeMeta
from featurestore.errors import InputError
from featurestore.replay import ReplayBuffer, ReplayConfig
from featurestore.schema import ArraySpec, TaskInfo
from featurestore.similarity import similarity_matrix
from featurestore.store import FeatureStore
from pipeline.cli import main as cli_main
from train.lifelong.ifa_pairs import ifa_pairs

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
        version = b"2" if name == "losses" else b"1"  # losses 1 had the ifa_loss column, now loss_terms
        assert schema.metadata == {b"table": name.encode(), b"schema_version": version}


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
        (run / "stages" / f"stage_{k:02d}.safetensors").write_bytes(b"weights")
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


TASKS = ["butter", "milk", "pudding"]


def _matrix(fwt: float, drop: float) -> list[list[float | None]]:
    return [[None if j > i else max(0.0, fwt - drop * (i - j)) for j in range(3)] for i in range(3)]


def _write_eval_run(root: Path, name: str, algo: str, seed: int, r, episodes: int | None = 2) -> Path:
    run = root / name
    (run / "eval").mkdir(parents=True)
    doc = {
        "r": r,
        "tasks": TASKS,
        "stages": [[0], [1], [2]],
        "algo": algo,
        "suite": "libero_object",
        "seed": seed,
    }
    if episodes is not None:
        doc["episodes"] = {
            f"{i}/{t}": episodes for i in range(3) for j, t in enumerate(TASKS) if r[i][j] is not None
        }
    (run / "eval" / "success_matrix.json").write_text(json.dumps(doc))
    return run


def test_report_dataset_over_runs_gives_the_json_routes_metrics(tmp_path):
    runs = [
        _write_eval_run(tmp_path, "mlr0", "mlr", 0, _matrix(1.0, 0.5)),
        _write_eval_run(tmp_path, "mlr1", "mlr", 1, _matrix(0.5, 0.0), episodes=None),
        _write_eval_run(
            tmp_path, "seq0", "sequential", 0, _matrix(0.5, 0.5)[:2] + [[None] * 3]
        ),  # unfinished
    ]
    for run in runs:
        write_run_tables(run)
    from_json = [load_run_result(r) for r in runs]
    from_tables = results_from_tables(runs)
    for a, b in zip(from_json, from_tables, strict=True):
        assert (b.path, b.algo, b.suite, b.seed, b.tasks, b.r, b.stages) == (
            a.path,
            a.algo,
            a.suite,
            a.seed,
            a.tasks,
            a.r,
            a.stages,
        )
        assert b.metrics == a.metrics
    assert from_tables[2].metrics is None
    assert aggregate(from_tables) == aggregate(from_json)
    assert aggregate(from_tables)["mlr"]["libero_object"]["fwt"]["mean"] == pytest.approx(75.0)

    success = run_dataset(runs, "success").to_table()
    assert success.num_rows == 27 and set(success.column("run").to_pylist()) == {
        str(r.resolve()) for r in runs
    }
    cell = [
        c
        for c in success.to_pylist()
        if c["run"] == str(runs[0].resolve()) and (c["stage"], c["task"]) == (2, "butter")
    ]
    assert cell == [{**cell[0], "task_index": 0, "learned_at": 0, "successes": 0, "episodes": 2, "rate": 0.0}]
    not_counted = [c for c in success.to_pylist() if c["run"] == str(runs[1].resolve())]
    assert {c["episodes"] for c in not_counted} == {None}
    metrics = {m["run"]: m for m in run_dataset(runs, "metrics").to_table().to_pylist()}
    assert metrics[str(runs[2].resolve())]["complete"] is False
    assert metrics[str(runs[0].resolve())]["fwt"] == pytest.approx(1.0)


def test_report_cli_rewrites_and_lists_the_run_tables(tmp_path):
    runs = [_write_eval_run(tmp_path, f"mlr{s}", "mlr", s, _matrix(1.0, 0.5)) for s in range(2)]
    log = EpisodeLog(runs[0] / "eval" / "episodes.jsonl")
    log.append(_record(0))
    out = tmp_path / "report"
    assert cli_main(["report", *map(str, runs), "--out", str(out), "--no-umap"]) == 0
    doc = json.loads((out / "report.json").read_text())
    assert doc["tables"]["episodes"] == [str(runs[0] / "eval" / "episodes.parquet")]
    assert doc["tables"]["metrics"] == [str(r / RUN_TABLES["metrics"]) for r in runs]
    assert read_table(runs[0] / "eval" / "episodes.parquet", "episodes").column("seed").to_pylist() == [0]


# ---- a lifelong run's training tables ------------------------------------------------------------------------

M, E = 4, 8


def _store(path: Path) -> FeatureStore:
    store = FeatureStore.create(
        path,
        {"latents": ArraySpec((M, E), "float16"), "actions": ArraySpec((7,), "float32")},
        {"E": E, "M": M, "token_layout": ["agentview", "eye_in_hand", "state", "language"]},
        fingerprint="fp-tables",
        language_dim=E,
    )
    rng = np.random.default_rng(0)
    for k in range(3):
        task = store.add_task(
            TaskInfo(f"task{k}", "libero_object", f"do {k}", "base" if k == 0 else "lifelong"),
            rng.normal(size=E),
        )
        for d in range(2):
            n = 6 + d
            data = {"latents": rng.normal(size=(n, M, E)), "actions": np.zeros((n, 7))}
            store.append_episode(EpisodeMeta(task, n, f"task{k}.hdf5", f"demo_{d}", success=d == 0), data)
    return store


def _lifelong_run(
    tmp_path: Path, store: FeatureStore
) -> tuple[Path, list[tuple[int, int]], dict[int, np.ndarray]]:
    """An mlr_ifa run over task1 (stage 0) and task2 (stage 1) with the files the trainer writes."""
    from train.checkpoint import FORMAT, SCHEMA_VERSION
    from train.lifelong.rundir import FORMAT_VERSION

    run = tmp_path / "run"
    (run / "stages").mkdir(parents=True)
    checkpoint = tmp_path / "policy.pt"
    torch.save(
        {"format": FORMAT, "schema_version": SCHEMA_VERSION, "meta": {"epoch_losses": [2.0, 1.5]}}, checkpoint
    )
    ifa = {"modalities": ["agentview", "language"], "pair_proportion": 0.5}
    meta = {
        "schema_version": FORMAT_VERSION,
        "suite": "libero_object",
        "algo": "mlr_ifa",
        "config": {"seed": 3, "ifa": ifa},
        "stages": [["task1"], ["task2"]],
        "lifelong_tasks": ["task1", "task2"],
        "base_tasks": ["task0"],
        "pretrain_checkpoint": str(checkpoint),
        "store": store.url,
        "store_fingerprint": store.fingerprint,
        "trainable": ["back.decoder", "back.head"],
    }
    (run / "run.json").write_text(json.dumps(meta))
    buffer = ReplayBuffer(ReplayConfig(p=0.5, seed=3), store.fingerprint)
    buffer.add_task(store, 1)
    buffer.save(run / "stages" / "buffer_00.npz")
    steps = buffer.steps_by_task() | {2: store.steps_of(task_ids=[2])}
    pairs = ifa_pairs(store, [1], [2], proportion=0.5, steps_by_task=steps)
    cost = {
        "optimizer_steps": 4,
        "current_steps": 10,
        "replay_steps": 5,
        "buffer_bytes": 640,
        "buffer_steps": 5,
    }
    summaries = [
        {
            "new_tasks": ["task1"],
            "ifa_pairs": [],
            "epoch_bc_loss": [1.0, 0.8],
            "epoch_extra_losses": {"ifa": [None, None]},
            "wall_seconds": 2.5,
            **cost,
            "replay_steps": 0,
        },
        {
            "new_tasks": ["task2"],
            "ifa_pairs": [[f"task{o}", f"task{n}"] for o, n in pairs],
            "epoch_bc_loss": [0.9, 0.7],
            "epoch_extra_losses": {"ifa": [0.2, 0.1]},
            "epoch_lr": [1e-4, 5e-5],
            "epoch_replay_share": [0.5, 0.5],
            "wall_seconds": 3.5,
            **cost,
        },
    ]
    for k, summary in enumerate(summaries):
        (run / "stages" / f"stage_{k:02d}.json").write_text(json.dumps(summary))
        (run / "stages" / f"stage_{k:02d}.safetensors").write_bytes(b"weights")
    (run / "eval").mkdir()
    doc = {
        "r": [[1.0, None], [0.5, 0.5]],
        "tasks": ["task1", "task2"],
        "stages": [[0], [1]],
        "algo": "mlr_ifa",
    }
    (run / "eval" / "success_matrix.json").write_text(
        json.dumps({**doc, "suite": "libero_object", "seed": 3})
    )
    return run, pairs, steps


def test_training_tables_of_a_lifelong_run(tmp_path):
    store = _store(tmp_path / "latents.zarr")
    run, pairs, steps = _lifelong_run(tmp_path, store)
    assert pairs == [(1, 2)]
    write_run_tables(run)
    key = (str(run.resolve()), "mlr_ifa", "libero_object", 3)

    losses = read_table(run / RUN_TABLES["losses"], "losses").to_pylist()
    assert {(r["run"], r["algo"], r["suite"], r["seed"]) for r in losses} == {key}
    columns = ("phase", "stage", "epoch", "bc_loss", "lr", "replay_share")
    # stage 0's summary predates the learning rate and replay share: null there
    assert [tuple(r[c] for c in columns) for r in losses] == [
        ("pretrain", None, 1, 2.0, None, None),
        ("pretrain", None, 2, 1.5, None, None),
        ("lifelong", 0, 1, 1.0, None, None),
        ("lifelong", 0, 2, 0.8, None, None),
        ("lifelong", 1, 1, 0.9, 1e-4, 0.5),
        ("lifelong", 1, 2, 0.7, 5e-5, 0.5),
    ]
    terms = read_table(run / RUN_TABLES["loss_terms"], "loss_terms").to_pylist()
    assert {(r["run"], r["algo"], r["suite"], r["seed"]) for r in terms} == {key}
    assert [(r["stage"], r["epoch"], r["term"], r["loss"]) for r in terms] == [
        (0, 1, "ifa", None),
        (0, 2, "ifa", None),
        (1, 1, "ifa", 0.2),
        (1, 2, "ifa", 0.1),
    ]
    png = plot_lifelong_losses([run], tmp_path / "losses.png")
    assert png is not None and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot_lifelong_losses([tmp_path / "not_a_run"], tmp_path / "none.png") is None
    pair_rows = read_table(run / RUN_TABLES["ifa_pairs"], "ifa_pairs").to_pylist()
    assert [(r["stage"], r["old_task"], r["new_task"]) for r in pair_rows] == [(1, "task1", "task2")]
    stage_rows = read_table(run / RUN_TABLES["stages"], "stages").to_pylist()
    assert [(r["stage"], r["wall_seconds"], r["replay_steps"], r["buffer_bytes"]) for r in stage_rows] == [
        (0, 2.5, 0, 640),
        (1, 3.5, 5, 640),
    ]

    sims = read_table(run / RUN_TABLES["similarity"], "similarity").to_pylist()
    assert (
        len(sims) == 2 * 2 * 2
        and {r["stage"] for r in sims} == {1}
        and {r["store"] for r in sims} == {store.url}
    )
    for modality in ("agentview", "language"):
        expected = similarity_matrix(store, modality, [1, 2], steps)
        got = {(r["task_a_id"], r["task_b_id"]): r["similarity"] for r in sims if r["modality"] == modality}
        assert got == {
            (a, b): pytest.approx(expected[i, j]) for i, a in enumerate([1, 2]) for j, b in enumerate([1, 2])
        }


def test_the_loss_plot_has_a_panel_per_term_of_each_algorithm_labelled_by_it(tmp_path, monkeypatch):
    """Below the BC loss, one panel per extra loss term with a value, labelled as its algorithm names it
    (``loss_terms``), with that algorithm's runs only: mlr_ifa's IFA hinge, m2distill's two terms."""
    import shutil

    from eval import report

    ifa_run, _pairs, _steps = _lifelong_run(tmp_path, _store(tmp_path / "latents.zarr"))
    m2distill = tmp_path / "m2distill"
    shutil.copytree(ifa_run, m2distill)
    meta = json.loads((m2distill / "run.json").read_text())
    (m2distill / "run.json").write_text(json.dumps({**meta, "algo": "m2distill"}))
    matrix = json.loads((m2distill / "eval" / "success_matrix.json").read_text())
    (m2distill / "eval" / "success_matrix.json").write_text(json.dumps({**matrix, "algo": "m2distill"}))
    for k, latent in enumerate(([None, None], [0.3, 0.2])):
        path = m2distill / "stages" / f"stage_{k:02d}.json"
        policy = [None if x is None else x / 10 for x in latent]
        terms = {"distill_latent": latent, "distill_policy": policy}
        path.write_text(json.dumps({**json.loads(path.read_text()), "epoch_extra_losses": terms}))
    for run in (m2distill, ifa_run):
        write_run_tables(run)
    figures = []
    monkeypatch.setattr(report, "save_figure_png", lambda fig, path: figures.append(fig) or path)
    report.plot_lifelong_losses([m2distill, ifa_run], tmp_path / "losses.png")
    (fig,) = figures
    labels = [ax.get_ylabel().replace("\n", " ") for ax in fig.axes]
    assert labels == ["BC loss (NLL)", "IFA hinge", "M2Distill latent distillation", "M2Distill policy KL"]
    assert [ax.get_title(loc="left") for ax in fig.axes[1:]] == ["mlr_ifa", "m2distill", "m2distill"]
    curves = [[line.get_ydata() for line in ax.lines if len(line.get_xdata()) == 4] for ax in fig.axes[1:]]
    assert [len(c) for c in curves] == [1, 1, 1]  # each panel: its algorithm's one run, not the other's
    np.testing.assert_allclose(curves[1][0], [np.nan, np.nan, 0.3, 0.2])
    np.testing.assert_allclose(curves[2][0], [np.nan, np.nan, 0.03, 0.02])


def test_a_run_gets_the_tables_its_algorithm_records(tmp_path, monkeypatch):
    """The report writes what the run's algorithm's ``run_tables`` returns, with the run's identity columns: no
    IFA tables for an algorithm without IFA, and a table a throwaway algorithm records."""
    from train.lifelong.algorithms import ALGORITHMS
    from train.lifelong.algorithms.base import LifelongAlgorithm

    run, _pairs, _steps = _lifelong_run(tmp_path, _store(tmp_path / "latents.zarr"))
    meta = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps({**meta, "algo": "mlr"}))
    write_run_tables(run)
    assert not (run / RUN_TABLES["ifa_pairs"]).exists() and not (run / RUN_TABLES["similarity"]).exists()

    class Recording(LifelongAlgorithm):
        name = "recording"

        def run_tables(self, run, summaries):
            return {
                "ifa_pairs": [
                    {"stage": i, "old_task": "a", "new_task": s["new_tasks"][0]} for i, s in summaries
                ]
            }

    monkeypatch.setitem(ALGORITHMS, "recording", Recording)
    (run / "run.json").write_text(json.dumps({**meta, "algo": "recording"}))
    matrix = json.loads((run / "eval" / "success_matrix.json").read_text())
    (run / "eval" / "success_matrix.json").write_text(json.dumps({**matrix, "algo": "recording"}))
    write_run_tables(run)
    rows = read_table(run / RUN_TABLES["ifa_pairs"], "ifa_pairs").to_pylist()
    key = {"run": str(run.resolve()), "algo": "recording", "suite": "libero_object", "seed": 3}
    assert rows == [
        {**key, "stage": 0, "old_task": "a", "new_task": "task1"},
        {**key, "stage": 1, "old_task": "a", "new_task": "task2"},
    ]


def test_similarity_cli_writes_its_tables(tmp_path):
    store = _store(tmp_path / "latents.zarr")
    out = tmp_path / "sim"
    assert (
        cli_main(
            [
                "similarity",
                "--store",
                store.url,
                "--new-tasks",
                "2",
                "--proportion",
                "1",
                "--parquet",
                str(out),
            ]
        )
        == 0
    )
    sims = read_table(out / "similarity.parquet", "similarity").to_pylist()
    assert len(sims) == 2 * 3 * 3 and {(r["run"], r["stage"]) for r in sims} == {(None, None)}
    pairs = read_table(out / "ifa_pairs.parquet", "ifa_pairs").to_pylist()
    assert [(r["old_task"], r["new_task"]) for r in pairs] == [("task0", "task2"), ("task1", "task2")]


def test_store_export_has_one_row_per_committed_episode(tmp_path, capsys):
    store = _store(tmp_path / "latents.zarr")
    store.plan([EpisodeMeta(1, 5, "task1.hdf5", "demo_9")])  # planned, never written
    out = tmp_path / "index"
    assert cli_main(["store", "export-index", store.url, str(out)]) == 0
    assert "store_episodes.parquet" in capsys.readouterr().out
    episodes = read_table(out / "store_episodes.parquet", "store_episodes").to_pylist()
    committed = FeatureStore.open(store.url).episodes()
    assert len(episodes) == len(committed) == 6
    assert [e["episode_id"] for e in episodes] == committed.id.tolist()
    assert [e["start"] for e in episodes] == committed.start.tolist()
    assert [e["task"] for e in episodes] == [f"task{t}" for t in committed.task_id]
    assert [e["success"] for e in episodes] == [True, False] * 3
    tasks = read_table(out / "store_tasks.parquet", "store_tasks").to_pylist()
    assert [(t["name"], t["split"], t["episodes"], t["steps"]) for t in tasks] == [
        ("task0", "base", 2, 13),
        ("task1", "lifelong", 2, 13),
        ("task2", "lifelong", 2, 13),
    ]
