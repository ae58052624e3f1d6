"""`pipeline report`: heatmaps, the Table-1 aggregation over seeds, and the UMAP of g from a real store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from eval.report import (
    RunResult,
    aggregate,
    coverage_markdown,
    load_run_result,
    mean_matrices,
    plot_mean_heatmaps,
    protocol_coverage,
    table_markdown,
)
from pipeline.cli import main as cli_main
from train.lifelong.rundir import FORMAT_VERSION
from train.protocols import get_protocol, task_name

torch.set_num_threads(1)  # 2 shared cores: avoid OpenMP oversubscription

TASKS = ["butter", "milk", "pudding", "juice"]


def _matrix(fwt: float, drop: float) -> list[list[float | None]]:
    """4x4 lower-triangular matrix: r[m][m] = fwt, each later stage loses ``drop`` on every old task."""
    return [[None if j > i else max(0.0, fwt - drop * (i - j)) for j in range(4)] for i in range(4)]


def _write_run(root: Path, name: str, algo: str, suite: str, seed: int, r, extra_meta=None) -> Path:
    run = root / name
    (run / "eval").mkdir(parents=True)
    doc = {"r": r, "tasks": TASKS, "stages": [[0], [1], [2], [3]], "algo": algo, "suite": suite, "seed": seed}
    (run / "eval" / "success_matrix.json").write_text(json.dumps(doc))
    if extra_meta is not None:
        (run / "run.json").write_text(json.dumps(extra_meta))
    return run


@pytest.fixture
def runs(tmp_path):
    return [
        _write_run(tmp_path, "er0", "er", "libero_object", 0, _matrix(0.6, 0.1)),
        _write_run(tmp_path, "er1", "er", "libero_object", 1, _matrix(0.8, 0.2)),
        _write_run(tmp_path, "mlr0", "mlr_ifa", "libero_object", 0, _matrix(0.9, 0.0)),
        _write_run(tmp_path, "mlrg", "mlr_ifa", "libero_goal", 0, _matrix(0.7, 0.05)),
        # an unfinished run: the last stage not evaluated -> listed, but not in the table
        _write_run(
            tmp_path,
            "er2",
            "er",
            "libero_object",
            2,
            [row[:] for row in _matrix(0.5, 0.1)[:3]] + [[None] * 4],
        ),
    ]


def test_aggregate_mean_std_over_seeds(runs):
    results = [load_run_result(r) for r in runs]
    assert results[-1].metrics is None
    table = aggregate(results)
    er = table["er"]["libero_object"]
    # FWT: 60 and 80 -> 70 +- 10; NBT of the drop-per-stage matrix: mean over (m, q>m) weighted per m
    assert er["fwt"]["mean"] == pytest.approx(70.0) and er["fwt"]["std"] == pytest.approx(10.0)
    assert er["fwt"]["n"] == 2 and er["fwt"]["seeds"] == [0, 1]
    # NBT for drop d: NBT_1 = mean(d, 2d, 3d) = 2d, NBT_2 = 1.5d, NBT_3 = d -> 1.5 d; d = 10, 20 -> 15, 30
    assert er["nbt"]["mean"] == pytest.approx(22.5) and er["nbt"]["std"] == pytest.approx(7.5)
    assert table["mlr_ifa"]["libero_object"]["nbt"]["mean"] == pytest.approx(0.0)
    assert table["mlr_ifa"]["libero_object"]["auc"]["mean"] == pytest.approx(90.0)
    md = table_markdown(table)
    lines = md.splitlines()
    assert lines[0].startswith("| Method | LIBERO-OBJECT FWT")
    assert "LIBERO-GOAL AUC" in lines[0]
    assert lines[2].startswith("| er | 70.0 ± 10.0 (n=2)")
    assert lines[2].endswith("n/a | n/a | n/a |")  # er has no LIBERO-GOAL runs
    assert lines[3].startswith("| mlr_ifa | 90.0 ± 0.0 (n=1) | 0.0 ± 0.0 (n=1)")


def test_mean_matrices_average_complete_runs_per_algorithm(runs):
    means = mean_matrices([load_run_result(r) for r in runs])
    assert list(means) == [("er", "libero_object"), ("mlr_ifa", "libero_object"), ("mlr_ifa", "libero_goal")]
    er, n = means[("er", "libero_object")]
    assert n == 2  # the unfinished seed 2 is left out
    assert er[0, 0] == pytest.approx(70.0) and er[3, 0] == pytest.approx(25.0)  # (30 + 20) / 2
    assert np.isnan(er[0, 1])  # never evaluated: not learned yet at stage 1


def test_mean_heatmaps_put_each_suite_on_its_own_row(runs, tmp_path):
    from matplotlib.image import imread

    results = [load_run_result(r) for r in runs]
    one = imread(plot_mean_heatmaps([r for r in results if r.suite == "libero_object"], tmp_path / "one.png"))
    both = imread(plot_mean_heatmaps(results, tmp_path / "both.png"))
    # the same two algorithm columns; LIBERO-GOAL adds a second row of panels, not two more columns
    assert both.shape[1] == one.shape[1]
    assert both.shape[0] == pytest.approx(2 * one.shape[0], rel=0.05)


def test_report_cli_writes_markdown_json_heatmaps(runs, tmp_path, capsys):
    out = tmp_path / "report"
    assert cli_main(["report", *map(str, runs), "--out", str(out), "--no-umap"]) == 0
    doc = json.loads((out / "report.json").read_text())
    assert len(doc["runs"]) == 5
    for run in doc["runs"]:
        png = out / run["heatmap"]
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "report.md").read_text()
    assert "| er | 70.0 ± 10.0 (n=2)" in md and "incomplete" in md
    assert "![er/libero_object/seed0]" in md
    assert (out / doc["mean_heatmap"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"![mean success matrices]({doc['mean_heatmap']})" in md
    assert "| Method |" in capsys.readouterr().out
    assert not list(out.glob(".*tmp"))


def test_report_states_the_lifelong_tasks_its_runs_leave_out():
    def result(suite: str, tasks: list[str]) -> RunResult:
        return RunResult(Path(suite), "mlr", suite, 0, tasks, [], [], None)

    goal = [task_name(t) for t in get_protocol("libero_goal").lifelong]
    obj = [task_name(t) for t in get_protocol("libero_object").lifelong]
    coverage = protocol_coverage([result("libero_object", obj), result("libero_goal", goal[:1] + goal[2:])])
    assert coverage == {"libero_goal": {"covered": 3, "of": 4, "missing": ["turn_on_the_stove"]}}
    (line,) = coverage_markdown(coverage)
    assert line.startswith(
        "LIBERO-GOAL: these runs cover 3 of the protocol's 4 lifelong tasks; not covered: turn_on"
    )


def test_report_bad_input(tmp_path, capsys):
    assert cli_main(["report", str(tmp_path), "--no-umap"]) == 2
    assert "pipeline eval --run" in capsys.readouterr().err
    bad = tmp_path / "bad"
    (bad / "eval").mkdir(parents=True)
    (bad / "eval" / "success_matrix.json").write_text(json.dumps({"r": [[1.0]]}))
    assert cli_main(["report", str(bad), "--no-umap"]) == 2
    assert "missing key(s)" in capsys.readouterr().err


def test_umap_of_global_latents_from_store(tmp_path):
    """A real latent store of 3 tasks, a stage checkpoint of the tiny policy: the UMAP embeds g of every task."""
    from featurestore.episodes import EpisodeMeta
    from featurestore.schema import ArraySpec, TaskInfo
    from featurestore.store import FeatureStore
    from train.checkpoint import save_checkpoint
    from train.config import preset
    from train.lifelong.rundir import stage_checkpoint_path
    from train.policy import Policy
    from train.weights import save_weights

    torch.manual_seed(0)
    policy = Policy(preset("tiny")).eval()
    E = policy.config.embed_dim
    ckpt = save_checkpoint(tmp_path / "pretrain.pt", policy, policy.config, {})
    store = FeatureStore.create(
        tmp_path / "latents.zarr",
        {"latents": ArraySpec((4, E), "float16"), "actions": ArraySpec((7,), "float32")},
        attrs={"E": E, "M": 4},
        fingerprint=policy.front.fingerprint(),
        language_dim=8,
    )
    rng = np.random.default_rng(0)
    for k, name in enumerate(["soup", "butter", "milk"]):
        task = store.add_task(
            TaskInfo(name, "libero_object", name, split="base" if k == 0 else "lifelong"), np.zeros(8)
        )
        centre = rng.normal(size=(1, 4, E)) * 3
        for ep in range(2):
            latents = (centre + rng.normal(size=(30, 4, E))).astype(np.float16)
            store.append_episode(
                EpisodeMeta(task, 30, f"{name}.hdf5", f"demo_{ep}"),
                {"latents": latents, "actions": np.zeros((30, 7), np.float32)},
            )
    run = _write_run(
        tmp_path,
        "run",
        "mlr_ifa",
        "libero_object",
        0,
        _matrix(0.9, 0.0),
        extra_meta={
            "schema_version": FORMAT_VERSION,
            "suite": "libero_object",
            "algo": "mlr_ifa",
            "config": {"seed": 0},
            "stages": [[t] for t in TASKS],
            "lifelong_tasks": TASKS,
            "base_tasks": ["soup"],
            "pretrain_checkpoint": str(ckpt),
            "store": str(tmp_path / "latents.zarr"),
            "store_fingerprint": store.fingerprint,
            "trainable": ["back.decoder", "back.head"],
        },
    )
    (run / "stages").mkdir()
    back = {f"back.{k}": v for k, v in policy.back.state_dict().items()}
    save_weights(stage_checkpoint_path(run, 0), back, {"stage": 0}, readable_copy=False)
    out = tmp_path / "report"
    assert cli_main(["report", str(run), "--out", str(out), "--umap-per-task", "40"]) == 0
    doc = json.loads((out / "report.json").read_text())
    assert doc["umap"]["n"] == 120 and doc["umap"]["stage"] == 0
    points = np.load(out / doc["umap"]["points"])
    assert points["xy"].shape == (120, 2) and np.isfinite(points["xy"]).all()
    assert sorted(np.unique(points["task_id"]).tolist()) == [0, 1, 2]
    assert (out / doc["umap"]["png"]).read_bytes()[:4] == b"\x89PNG"
    assert "UMAP" in (out / "report.md").read_text()
    assert cli_main(["report", str(run), "--out", str(out), "--umap-stage", "3"]) == 2


def test_umap_skips_runs_that_train_the_front(tmp_path):
    """A run that trains the front (sequential, er) has no latent store for its stages: the default UMAP run is
    the first frozen-front one, none when every run trains its front, and asking for it is refused."""
    from eval.umap_plot import stage_back
    from featurestore.errors import InputError
    from pipeline.commands.report import _first_frozen_front_run
    from train.lifelong.rundir import LifelongRunDir

    def run(name: str, algo: str, trainable: list[str]) -> str:
        meta = {
            "suite": "libero_object",
            "algo": algo,
            "config": {"seed": 0},
            "stages": [[t] for t in TASKS],
            "lifelong_tasks": TASKS,
            "base_tasks": [],
            "pretrain_checkpoint": str(tmp_path / "none.pt"),
            "trainable": trainable,
        }
        return str(_write_run(tmp_path, name, algo, "libero_object", 0, _matrix(0.5, 0.1), meta))

    seq = run("seq", "sequential", ["front.agentview_head", "back.decoder"])
    mlr = run("mlr", "mlr", ["back.decoder"])
    assert _first_frozen_front_run([seq, mlr]) == mlr
    assert _first_frozen_front_run([seq]) is None
    with pytest.raises(InputError, match="trains the front"):
        stage_back(LifelongRunDir(seq), 0)


def test_short_task_labels_keep_what_tells_tasks_apart():
    from eval.labels import distinct_colours, short_task_names, wrapped
    from train.protocols import get_protocol, task_name

    objects = [task_name(ref) for ref in get_protocol("libero_object").lifelong]
    assert short_task_names(objects) == ["butter", "milk", "chocolate pudding", "orange juice"]
    goal = short_task_names([task_name(ref) for ref in get_protocol("libero_goal").lifelong])
    assert goal[1] == "turn on stove" and len(set(goal)) == len(goal)
    assert short_task_names(["put_the_bowl_on_the_stove"]) == ["put bowl on stove"]  # alone: fillers only
    assert short_task_names(["a_b", "a_b"]) == ["b", "b"]  # never emptied
    assert wrapped("put wine bottle on rack") == "put wine\nbottle on rack"
    colours = distinct_colours(12)
    assert len(set(colours)) == 12 and colours[0] != colours[1]


def test_report_says_whether_the_seeds_share_one_front(tmp_path):
    """From the runs' pretrain_checkpoint: one front under every seed, one per seed, or a mix, per suite."""
    from eval.fronts import fronts_by_suite, fronts_markdown

    def run(name, suite, seed, front):
        meta = {"pretrain_checkpoint": f"out/{front}/policy.pt"}
        path = _write_run(tmp_path, name, "mlr", suite, seed, _matrix(0.9, 0.0), meta)
        return load_run_result(path)

    results = [
        run("a0", "libero_object", 0, "pretrain"),
        run("a1", "libero_object", 1, "pretrain"),
        run("g0", "libero_goal", 0, "pretrain_seed0"),
        run("g1", "libero_goal", 1, "pretrain_seed1"),
        run("m0", "libero_10", 0, "pretrain_seed0"),
        run("m1", "libero_10", 1, "pretrain_seed0"),
        run("m1b", "libero_10", 1, "pretrain_seed1"),
    ]
    fronts = fronts_by_suite(results)
    assert fronts["libero_goal"] == {0: ["out/pretrain_seed0/policy.pt"], 1: ["out/pretrain_seed1/policy.pt"]}
    shared, per_seed, mixed = fronts_markdown(fronts)
    assert "one front under every seed (`out/pretrain`)" in shared and "leaves the front's out" in shared
    assert "one front per seed (2 fronts)" in per_seed
    assert "mixed" in mixed and "seed 1: `out/pretrain_seed0`, `out/pretrain_seed1`" in mixed


def test_report_says_what_the_start_fit_gate_read_for_each_front(tmp_path):
    """A front's start_fit.json (train.pretrain_attempts) gives a line under the suite's: the kept seed's fit
    and the seeds set aside before it; a front without one (no gate) gets none."""
    from eval.fronts import fronts_markdown
    from train.pretrain_attempts import RECORD_NAME

    gated, plain = tmp_path / "pretrain_seed1", tmp_path / "pretrain_seed0"
    gated.mkdir()
    attempts = [
        {"seed": 1, "gate_value": 0.877, "accepted": False},
        {"seed": 1001, "gate_value": 1.0, "accepted": True},
    ]
    (gated / RECORD_NAME).write_text(json.dumps({"attempts": attempts}))
    fronts = {"libero_object": {0: [str(plain / "policy.pt")], 1: [str(gated / "policy.pt")]}}
    suite, gate = fronts_markdown(fronts)
    assert "one front per seed (2 fronts)" in suite
    assert gate == f"- `{gated}`: start fit 1.000 (seed 1001); set aside before it: seed 1 at 0.877."
