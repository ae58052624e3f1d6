"""`pipeline run`: every planned stage is a valid subcommand invocation; finished stages are skipped."""

from pathlib import Path

import pytest
from stage_fakes import recording_launcher

from featurestore.errors import InputError
from pipeline import cli
from pipeline.run import RunConfig, plan_stages, run_pipeline
from pipeline.stage_runner import StageFailed
from train.protocols import get_protocol, task_name


def test_every_planned_stage_parses_as_a_subcommand():
    parser = cli.build_parser()
    stages = plan_stages(RunConfig(algos=("mlr", "mlr_ifa"), seeds=(0, 1)))
    names = [s.name for s in stages]
    assert names[:4] == ["demos", "demos:lifelong", "pretrain", "encode"] and names[-1] == "report"
    assert sum(n.startswith("lifelong:") for n in names) == 4
    for stage in stages:
        parser.parse_args(stage.argv)
    assert "demos" not in [s.name for s in plan_stages(RunConfig(data="official/"))]


def test_rerun_skips_finished_stages_and_refuses_other_settings(tmp_path):
    calls = []
    config = RunConfig(out=str(tmp_path), algos=("mlr",), workers=1)
    run_pipeline(config, launch=recording_launcher(calls))
    first = [argv[0] for argv in calls]
    assert first == ["demos", "demos", "pretrain", "encode", "lifelong", "eval", "report"]  # one at a time
    run_pipeline(config, launch=recording_launcher(calls))
    assert [argv[0] for argv in calls] == first  # nothing re-run
    with pytest.raises(InputError, match=r"other settings \(demos_per_base_task\)"):
        run_pipeline(RunConfig(out=str(tmp_path), algos=("mlr",), workers=1, demos_per_base_task=3))


def test_rerun_with_more_algorithms_and_seeds_runs_only_the_new_ones(tmp_path):
    calls = []
    run_pipeline(RunConfig(out=str(tmp_path), algos=("mlr",)), launch=recording_launcher(calls))
    calls.clear()
    run_pipeline(
        RunConfig(out=str(tmp_path), algos=("mlr", "er"), seeds=(0, 1)), launch=recording_launcher(calls)
    )
    ran = [(argv[0], argv[argv.index("--out") + 1] if argv[0] == "lifelong" else None) for argv in calls]
    new_runs = {str(tmp_path / "lifelong" / r) for r in ("er_seed0", "er_seed1", "mlr_seed1")}
    assert sorted(r for kind, r in ran if kind == "lifelong") == sorted(new_runs)
    assert [kind for kind, _ in ran].count("eval") == 3 and ran[-1][0] == "report"
    assert "demos" not in [kind for kind, _ in ran]
    report = calls[-1]
    assert len(report) == 1 + 4 + 2  # report, the four runs, --out DIR


def test_plan_trains_and_evaluates_whole_seeds_first():
    stages = plan_stages(RunConfig(algos=("sequential", "mlr"), seeds=(0, 1)))
    runs = [s.name for s in stages if s.name.startswith(("lifelong:", "eval:"))]
    assert runs == [
        "lifelong:sequential:seed0",
        "eval:sequential_seed0",
        "lifelong:mlr:seed0",
        "eval:mlr_seed0",
        "lifelong:sequential:seed1",
        "eval:sequential_seed1",
        "lifelong:mlr:seed1",
        "eval:mlr_seed1",
    ]
    report = stages[-1].argv
    assert [Path(r).name for r in report[1:-2]] == [
        "sequential_seed0",
        "sequential_seed1",
        "mlr_seed0",
        "mlr_seed1",
    ]


def test_failed_stage_stops_the_run_and_is_not_recorded(tmp_path):
    calls = []
    launch = recording_launcher(calls, lambda argv: 1 if argv[0] == "encode" else 0)
    with pytest.raises(StageFailed, match="stage encode failed") as failed:
        run_pipeline(RunConfig(out=str(tmp_path), algos=("mlr",)), launch=launch)
    assert "lifelong" not in [argv[0] for argv in calls]
    assert failed.value.code == 1
    assert '"encode"' not in (tmp_path / "progress.json").read_text()


def test_paper_preset_takes_clip_and_twenty_episodes_cpu_five():
    parser = cli.build_parser()
    paper = {
        s.name: s.argv
        for s in plan_stages(RunConfig(preset="paper", clip="/models/clip-b16", algos=("mlr",)))
    }
    assert paper["pretrain"][-2:] == ["--clip", "/models/clip-b16"] and "--preset" in paper["pretrain"]
    episodes = paper["eval:mlr_seed0"]
    assert episodes[episodes.index("--episodes") + 1] == "20"
    for argv in paper.values():
        parser.parse_args(argv)
    cpu = {s.name: s.argv for s in plan_stages(RunConfig(algos=("mlr",)))}
    assert cpu["eval:mlr_seed0"][cpu["eval:mlr_seed0"].index("--episodes") + 1] == "5"
    assert "--clip" not in cpu["pretrain"]


def test_scales_size_generated_cpu_runs_and_explicit_options_win():
    """`hour` (the default) and `comparison` set the demo counts, the cpu pretraining epochs and the episodes;
    an explicit option overrides its scale; other presets keep their own epochs."""

    def planned(**kw) -> dict[str, list[str]]:
        return {s.name: s.argv for s in plan_stages(RunConfig(algos=("mlr",), **kw))}

    for scale, (base, lifelong, epochs, stage_epochs, episodes) in {
        "hour": ("10", "10", "16", None, "5"),
        "comparison": ("20", "10", None, None, "10"),
    }.items():
        stages = planned(scale=scale)
        assert _option(stages["demos"], "--per-task") == base
        assert _option(stages["demos:lifelong"], "--per-task") == lifelong
        assert _option(stages["encode"], "--demos-lifelong") == lifelong
        assert _option(stages["pretrain"], "--epochs") == epochs  # None: the cpu preset's 24
        assert _option(stages["lifelong:mlr:seed0"], "--epochs") == stage_epochs  # None: the preset's 10
        assert _option(stages["eval:mlr_seed0"], "--episodes") == episodes
    explicit = planned(
        scale="comparison", demos_per_base_task=3, pretrain_epochs=2, lifelong_epochs=3, episodes=4
    )
    assert _option(explicit["demos"], "--per-task") == "3"
    assert _option(explicit["pretrain"], "--epochs") == "2"
    assert _option(explicit["lifelong:mlr:seed0"], "--epochs") == "3"
    assert _option(explicit["eval:mlr_seed0"], "--episodes") == "4"
    tiny = planned(preset="tiny")
    assert (
        _option(tiny["pretrain"], "--epochs") is None
        and _option(tiny["lifelong:mlr:seed0"], "--epochs") is None
    )
    with pytest.raises(InputError, match="--scale: unknown size 'day'"):
        RunConfig(scale="day")


def test_clip_flag_needs_a_clip_preset(tmp_path, capsys):
    argv = ["pretrain", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--clip", "/models/clip"]
    assert cli.main(argv) == 2
    assert "--clip" in capsys.readouterr().err


def _option(argv: list[str], flag: str) -> str | None:
    return argv[argv.index(flag) + 1] if flag in argv else None


def _options(argv: list[str], flag: str) -> list[str]:
    """Every value of a repeatable option."""
    return [argv[i + 1] for i, arg in enumerate(argv) if arg == flag]


def test_generated_protocols_cover_every_task_with_a_scripted_expert():
    """Every LIBERO-OBJECT and LIBERO-GOAL task has an expert (docs/demos.md): the whole protocol, no --tasks."""
    for suite in ("libero_object", "libero_goal"):
        stages = {s.name: s.argv for s in plan_stages(RunConfig(suite=suite, algos=("mlr",)))}
        protocol = get_protocol(suite)
        generated = _option(stages["demos"], "--tasks").split(",")
        assert generated == [task_name(t) for t in protocol.base]
        assert "--tasks" not in stages["pretrain"] and "--tasks" not in stages["lifelong:mlr:seed0"]
        for argv in stages.values():
            cli.build_parser().parse_args(argv)
    official = {s.name: s.argv for s in plan_stages(RunConfig(suite="libero_goal", data="official/"))}
    assert "--tasks" not in official["pretrain"] and "--tasks" not in official["lifelong:sequential:seed0"]


def test_generated_demos_of_chosen_tasks_cover_only_those():
    stages = {
        s.name: s.argv
        for s in plan_stages(RunConfig(suite="libero_goal", algos=("mlr",), demo_tasks="1,6,8"))
    }
    names = {
        t.index: task_name(t) for t in get_protocol("libero_goal").base + get_protocol("libero_goal").lifelong
    }
    assert _option(stages["pretrain"], "--tasks") == names[1]
    assert _option(stages["lifelong:mlr:seed0"], "--tasks").split(",") == [names[i] for i in (1, 6, 8)]


def test_generated_libero50_is_refused_and_points_at_official_data():
    with pytest.raises(InputError, match="no scripted expert.*--data DIR"):
        plan_stages(RunConfig(suite="libero_50"))
    assert plan_stages(RunConfig(suite="libero_50", data="official/"))[0].name == "pretrain"


def test_tasks_without_a_lifelong_task_are_refused_by_name():
    with pytest.raises(InputError, match="--tasks 0,1: .*no lifelong task left"):
        plan_stages(RunConfig(demo_tasks="0,1"))


def test_lifelong_demo_count_is_generated_and_encoded_alike():
    """Generated: the count made is the count encoded (default 10); with --data the protocol's (the paper's 10)
    unless given; a bad count is refused by option name before any stage."""
    generated = {s.name: s.argv for s in plan_stages(RunConfig(algos=("mlr",)))}
    assert _option(generated["demos:lifelong"], "--per-task") == "10"
    assert _option(generated["encode"], "--demos-lifelong") == "10"
    chosen = {s.name: s.argv for s in plan_stages(RunConfig(algos=("mlr",), demos_per_lifelong_task=8))}
    assert (
        _option(chosen["demos:lifelong"], "--per-task")
        == _option(chosen["encode"], "--demos-lifelong")
        == "8"
    )
    official = {s.name: s.argv for s in plan_stages(RunConfig(algos=("mlr",), data="official/"))}
    assert (
        _option(official["encode"], "--demos-lifelong") == "10" and "--demos-base" not in official["encode"]
    )
    cli.build_parser().parse_args(official["encode"])
    with pytest.raises(InputError, match="--demos-lifelong must be >= 1"):
        RunConfig(demos_per_lifelong_task=0)


def test_input_store_is_encoded_only_for_algorithms_that_train_the_front():
    """sequential and er train the front: one backbone store of the lifelong tasks' demos is encoded for
    them (the counts the latent store has) and passed as their --input-store; mlr never sees it. The latents
    reuse the cached features of pretraining's store and of that one (`--backbone-store`)."""
    frozen = {s.name: s.argv for s in plan_stages(RunConfig(algos=("mlr", "sequential_frozen")))}
    assert not any(name.startswith("encode:") for name in frozen)
    assert _options(frozen["encode"], "--backbone-store") == ["runs/libero_object/pretrain/backbone.zarr"]
    stages = {s.name: s.argv for s in plan_stages(RunConfig(algos=("sequential", "er", "mlr")))}
    names = list(stages)
    assert names.index("encode:backbone") < names.index("encode") < names.index("lifelong:sequential:seed0")
    encode = stages["encode:backbone"]
    assert _options(stages["encode"], "--backbone-store") == [
        "runs/libero_object/pretrain/backbone.zarr",
        _option(encode, "--store"),
    ]
    paper = {s.name: s.argv for s in plan_stages(RunConfig(preset="paper", algos=("sequential", "mlr")))}
    assert "--backbone-store" not in paper["encode"]  # a LoRA backbone caches frames, not features
    assert (
        _option(encode, "--kind") == "backbone" and _option(encode, "--preset") == "cpu"
    )  # no policy needed
    lifelong = [task_name(t) for t in get_protocol("libero_object").lifelong]
    assert _option(encode, "--tasks") == ",".join(lifelong)
    assert _option(encode, "--demos-lifelong") == _option(stages["encode"], "--demos-lifelong")
    for algo in ("sequential", "er"):
        assert _option(stages[f"lifelong:{algo}:seed0"], "--input-store") == _option(encode, "--store")
    assert "--input-store" not in stages["lifelong:mlr:seed0"]
    for argv in stages.values():
        cli.build_parser().parse_args(argv)
    with pytest.raises(InputError, match="unknown algorithm 'bogus'"):
        plan_stages(RunConfig(algos=("bogus",)))
