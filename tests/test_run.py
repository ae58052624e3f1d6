"""`pipeline run`: every planned stage is a subcommand's config tree, written where the subcommand reads it
back; finished stages are skipped, including those recorded by argv before the config tree once `pipeline
migrate` has upgraded their record, which a run refuses before."""

import json
from pathlib import Path

import pytest
import yaml
from stage_fakes import recording_launcher

from featurestore.errors import InputError
from featurestore.persist import from_dict, to_dict
from pipeline import cli
from pipeline.configs import STAGE_COMMANDS
from pipeline.run import RunConfig, _work, plan_stages, run_pipeline
from pipeline.run_layout import PROGRESS_FILE
from pipeline.run_progress import PROGRESS_VERSION, read_progress
from pipeline.stage_runner import StageFailed
from train.protocols import get_protocol, task_name

LEGACY_PLANS = Path(__file__).parent / "data" / "argv_plans_before_config_tree.json"


def _planned(**kw):
    """The plan of ``RunConfig(**kw)``, by stage name."""
    return {s.name: s for s in plan_stages(RunConfig(**kw))}


def _read_back(stage, tmp_path):
    """What the stage's command resolves its written config file to."""
    from pipeline.config_layers import write_config

    path = tmp_path / f"{stage.name.replace(':', '_')}.yaml"
    write_config(stage.config, path)
    args = cli.build_parser().parse_args([stage.command, "--config", str(path)])
    return STAGE_COMMANDS[stage.command].from_args(args)


def test_every_planned_stage_reads_back_from_its_config_file(tmp_path):
    stages = plan_stages(RunConfig(algos=("mlr", "mlr_ifa", "sequential"), seeds=(0, 1)))
    names = [s.name for s in stages]
    assert names[:4] == ["demos", "demos:lifelong", "pretrain", "encode:backbone"] and names[-1] == "report"
    assert sum(n.startswith("lifelong:") for n in names) == 6
    for stage in stages:
        assert _read_back(stage, tmp_path) == stage.config, stage.name
    assert "demos" not in [s.name for s in plan_stages(RunConfig(data="official/"))]


def test_stages_recorded_by_argv_before_the_config_tree_are_migrated_to_the_same_stages(tmp_path):
    """Plans made before the config tree (their argv, tests/data), recorded as finished in a version-1
    progress.json, are upgraded by `pipeline migrate` to the config trees planned now, so a run directory of
    that time resumes with its finished stages skipped; except what has changed since: an
    evaluation's default horizon was then 280 steps for LIBERO-OBJECT (LIBERO's 600 now, the hour scale states
    its 280), the comparison scale's lifelong stages trained the preset's 10 epochs (40 now) from pooled
    batches (a third replayed now), and it pretrained one front for every seed (one per seed now, so those plans
    are made with ``fronts="shared"``)."""
    changed_since = {
        "eval": ("eval", ("max_steps",)),
        "lifelong": ("lifelong", ("epochs", "batch_mix", "replay_share")),
    }
    for n, case in enumerate(json.loads(LEGACY_PLANS.read_text())):
        made = {**case["run_config"], "fronts": "shared"}  # the one front of every plan of that time
        planned = {s.name: s for s in plan_stages(from_dict(RunConfig, made))}
        assert list(planned) == [s["name"] for s in case["stages"]]
        out = tmp_path / f"plan{n}"
        out.mkdir()
        # each stage finished twice over: as planned, and with one setting changed since (another stage now)
        recorded = {old["name"]: {"argv": old["argv"], "seconds": 1.0} for old in case["stages"]}
        for old in case["stages"]:
            other = [*old["argv"], "--set" if old["argv"][0] != "report" else "--out", "x=1"]
            recorded[f"{old['name']}:other"] = {"argv": other, "seconds": 1.0}
        (out / PROGRESS_FILE).write_text(json.dumps(recorded))
        with pytest.raises(
            InputError,
            match=rf"{out / PROGRESS_FILE}: format version 1, this code reads version 2.*`pipeline migrate {out}`",
        ):
            read_progress(out)
        assert cli.main(["migrate", str(out)]) == 0
        assert json.loads((out / PROGRESS_FILE).read_text())["schema_version"] == PROGRESS_VERSION
        migrated = read_progress(out)
        for old in case["stages"]:
            stage = planned[old["name"]]
            assert stage.after == tuple(old["after"])
            was, now = _work(migrated[old["name"]]["config"]), stage.work()
            if stage.command in changed_since:  # compared without the setting whose default moved
                part, keys = changed_since[stage.command]
                for key in keys:
                    was[part].pop(key, None), now[part].pop(key, None)
            assert was == now, old["name"]
            assert migrated[old["name"]]["command"] == stage.command
            other = migrated.get(f"{old['name']}:other")  # left out where the changed argv does not resolve
            assert other is None or _work(other["config"]) != stage.work()
        assert cli.main(["migrate", str(out)]) == 0  # already current: unchanged
        assert read_progress(out) == migrated


def test_a_run_refuses_an_older_progress_record_before_writing_anything(tmp_path):
    (tmp_path / PROGRESS_FILE).write_text(json.dumps({"demos": {"argv": ["demos"], "seconds": 1.0}}))
    with pytest.raises(InputError, match=rf"upgrade it in place with `pipeline migrate {tmp_path}`"):
        run_pipeline(RunConfig(out=str(tmp_path), algos=("mlr",)), launch=recording_launcher([]))
    assert sorted(p.name for p in tmp_path.iterdir()) == [PROGRESS_FILE]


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
    ran = [(argv[0], _written(argv)["out"] if argv[0] == "lifelong" else None) for argv in calls]
    new_runs = {str(tmp_path / "lifelong" / r) for r in ("er_seed0", "er_seed1", "mlr_seed1")}
    assert sorted(r for kind, r in ran if kind == "lifelong") == sorted(new_runs)
    assert [kind for kind, _ in ran].count("eval") == 3 and ran[-1][0] == "report"
    assert "demos" not in [kind for kind, _ in ran]
    assert len(_written(calls[-1])["runs"]) == 4
    progress = read_progress(tmp_path)
    assert progress["report"]["config"] == _written(calls[-1]) and progress["report"]["command"] == "report"


def _written(argv: list[str]) -> dict:
    """The config tree a stage was launched with (``COMMAND --config FILE``)."""
    assert argv[1] == "--config"
    return yaml.safe_load(Path(argv[2]).read_text())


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
    assert [Path(r).name for r in stages[-1].config.runs] == [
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
    assert "encode" not in read_progress(tmp_path)


def test_paper_preset_takes_clip_and_twenty_episodes_cpu_five():
    paper = _planned(preset="paper", clip="/models/clip-b16", algos=("mlr",))
    pretrain = paper["pretrain"].config
    assert pretrain.policy.vision.clip_model == "/models/clip-b16" and pretrain.preset == "paper"
    assert pretrain.policy.vision.backbone == "clip" and paper["lifelong:mlr:seed0"].config.preset == "paper"
    assert paper["eval:mlr_seed0"].config.eval.episodes == 20
    cpu = _planned(algos=("mlr",))
    assert cpu["eval:mlr_seed0"].config.eval.episodes == 5
    assert cpu["pretrain"].config.policy.vision.clip_model is None


def test_scales_size_generated_cpu_runs_and_explicit_options_win():
    """`hour` (the default) and `comparison` set the demo counts, the cpu pretraining epochs and the episodes;
    an explicit option overrides its scale; other presets keep their own epochs."""
    for scale, (base, lifelong, epochs, stage_epochs, episodes, mix, share, front) in {
        "hour": (10, 10, 16, 10, 5, "pooled", 0.5, ""),  # the share is unused by pooled batches
        # the cpu preset's own 24 pretraining epochs, 40 lifelong from batches a third replayed, a front per seed
        "comparison": (20, 10, 24, 40, 10, "fixed", 0.33, ":seed0"),
    }.items():
        stages = _planned(algos=("mlr",), scale=scale)
        assert stages["demos"].config.per_task == base
        assert stages["demos:lifelong"].config.per_task == lifelong
        assert stages[f"encode{front}"].config.demos.lifelong == lifelong
        assert stages[f"pretrain{front}"].config.policy.train.epochs == epochs
        assert stages["lifelong:mlr:seed0"].config.lifelong.epochs == stage_epochs
        assert stages["lifelong:mlr:seed0"].config.lifelong.batch_mix == mix
        assert stages["lifelong:mlr:seed0"].config.lifelong.replay_share == share
        assert stages["eval:mlr_seed0"].config.eval.episodes == episodes
    explicit = _planned(
        algos=("mlr",),
        scale="comparison",
        demos_per_base_task=3,
        pretrain_epochs=2,
        lifelong_epochs=3,
        episodes=4,
        batch_mix="pooled",
        fronts="shared",
    )
    assert explicit["demos"].config.per_task == 3
    assert explicit["pretrain"].config.policy.train.epochs == 2
    assert explicit["lifelong:mlr:seed0"].config.lifelong.epochs == 3
    assert explicit["lifelong:mlr:seed0"].config.lifelong.batch_mix == "pooled"
    assert explicit["eval:mlr_seed0"].config.eval.episodes == 4
    tiny = _planned(algos=("mlr",), preset="tiny")
    assert (
        tiny["pretrain"].config.policy.train.epochs == 2
        and tiny["lifelong:mlr:seed0"].config.lifelong.epochs == 2
    )
    with pytest.raises(InputError, match="--scale: unknown size 'day'"):
        RunConfig(scale="day")


def test_a_front_per_seed_pretrains_each_seed_from_one_step_store():
    """--fronts per-seed (the comparison scale's): seed S pretrains with seed S into OUT/pretrain_seedS, from the
    one step store encode:base makes first, and its lifelong runs read OUT/latents_seedS.zarr encoded through
    that front; --fronts shared keeps the one front (OUT/pretrain, seed 0) under every seed."""
    stages = _planned(algos=("mlr", "sequential"), seeds=(0, 2), fronts="per-seed", out="o")
    base = stages["encode:base"]
    assert base.config.store == "o/base_backbone.zarr" and base.config.encoder.kind == "backbone"
    assert base.config.encoder.feature_block == stages["pretrain:seed0"].config.policy.vision.feature_block
    for seed in (0, 2):
        pretrain, encode = stages[f"pretrain:seed{seed}"], stages[f"encode:seed{seed}"]
        assert pretrain.config.policy.train.seed == seed and pretrain.config.out == f"o/pretrain_seed{seed}"
        assert pretrain.config.store == "o/base_backbone.zarr" and pretrain.after == ("encode:base",)
        assert encode.config.encoder.checkpoint == f"o/pretrain_seed{seed}/policy.pt"
        assert encode.config.backbone_stores == ("o/base_backbone.zarr", "o/lifelong_backbone.zarr")
        assert encode.after == (f"pretrain:seed{seed}", "demos:lifelong", "encode:backbone")
        for algo in ("mlr", "sequential"):
            lifelong = stages[f"lifelong:{algo}:seed{seed}"]
            assert lifelong.config.store == f"o/latents_seed{seed}.zarr"
            assert lifelong.config.checkpoint == f"o/pretrain_seed{seed}/policy.pt"
            assert lifelong.after == (f"encode:seed{seed}",)
    assert not {"pretrain", "encode"} & set(stages)
    names = list(stages)  # the step store first, the lifelong inputs before the latents that reuse them
    assert names.index("encode:base") < names.index("pretrain:seed0") < names.index("encode:backbone")
    assert names.index("encode:backbone") < names.index("encode:seed0")
    shared = _planned(algos=("mlr",), seeds=(0, 2), scale="comparison", fronts="shared", out="o")
    assert shared["pretrain"].config.policy.train.seed == 0 and "encode:base" not in shared
    assert {shared[f"lifelong:mlr:seed{s}"].config.store for s in (0, 2)} == {"o/latents.zarr"}
    with pytest.raises(InputError, match="--fronts"):
        RunConfig(fronts="each")


def test_clip_flag_needs_a_clip_preset(tmp_path, capsys):
    argv = ["pretrain", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--clip", "/models/clip"]
    assert cli.main(argv) == 2
    assert "--clip" in capsys.readouterr().err


def test_generated_protocols_cover_every_task_with_a_scripted_expert():
    """Every LIBERO-OBJECT and LIBERO-GOAL task has an expert (docs/demos.md): the whole protocol, no --tasks."""
    for suite in ("libero_object", "libero_goal"):
        stages = _planned(suite=suite, algos=("mlr",))
        protocol = get_protocol(suite)
        assert list(stages["demos"].config.tasks) == [task_name(t) for t in protocol.base]
        assert stages["pretrain"].config.tasks == () and stages["lifelong:mlr:seed0"].config.tasks == ()
    official = _planned(suite="libero_goal", data="official/")
    assert (
        official["pretrain"].config.tasks == () and official["lifelong:sequential:seed0"].config.tasks == ()
    )


def test_generated_demos_of_chosen_tasks_cover_only_those():
    stages = _planned(suite="libero_goal", algos=("mlr",), demo_tasks="1,6,8")
    names = {
        t.index: task_name(t) for t in get_protocol("libero_goal").base + get_protocol("libero_goal").lifelong
    }
    assert stages["pretrain"].config.tasks == (names[1],)
    assert list(stages["lifelong:mlr:seed0"].config.tasks) == [names[i] for i in (1, 6, 8)]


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
    generated = _planned(algos=("mlr",))
    assert generated["demos:lifelong"].config.per_task == generated["encode"].config.demos.lifelong == 10
    chosen = _planned(algos=("mlr",), demos_per_lifelong_task=8)
    assert chosen["demos:lifelong"].config.per_task == chosen["encode"].config.demos.lifelong == 8
    official = _planned(algos=("mlr",), data="official/")
    assert official["encode"].config.demos == get_protocol("libero_object").demos  # every base demo, 10
    with pytest.raises(InputError, match="--demos-lifelong must be >= 1"):
        RunConfig(demos_per_lifelong_task=0)


def test_input_store_is_encoded_only_for_algorithms_that_train_the_front():
    """sequential and er train the front: one backbone store of the lifelong tasks' demos is encoded for
    them (the counts the latent store has) and passed as their --input-store; mlr never sees it. The latents
    reuse the cached features of pretraining's store and of that one (`--backbone-store`)."""
    frozen = _planned(algos=("mlr", "sequential_frozen"))
    assert not any(name.startswith("encode:") for name in frozen)
    assert frozen["encode"].config.backbone_stores == ("runs/libero_object/pretrain/backbone.zarr",)
    stages = _planned(algos=("sequential", "er", "mlr"))
    names = list(stages)
    assert names.index("encode:backbone") < names.index("encode") < names.index("lifelong:sequential:seed0")
    encode = stages["encode:backbone"].config
    assert stages["encode"].config.backbone_stores == (
        "runs/libero_object/pretrain/backbone.zarr",
        encode.store,
    )
    paper = _planned(preset="paper", algos=("sequential", "mlr"))
    assert paper["encode"].config.backbone_stores == ()  # a LoRA backbone caches frames, not features
    assert paper["encode:frames"].config.encoder.kind == "frames"
    assert encode.encoder.kind == "backbone" and encode.encoder.preset == "cpu"  # no policy needed
    lifelong = [task_name(t) for t in get_protocol("libero_object").lifelong]
    assert list(encode.tasks) == lifelong and encode.demos == stages["encode"].config.demos
    for algo in ("sequential", "er"):
        assert stages[f"lifelong:{algo}:seed0"].config.input_store == encode.store
    assert stages["lifelong:mlr:seed0"].config.input_store is None
    with pytest.raises(InputError, match="unknown algorithm 'bogus'"):
        plan_stages(RunConfig(algos=("bogus",)))


def test_run_config_json_reads_back_to_the_same_run(tmp_path):
    """`pipeline run --config OUT/run_config.json` is the run that wrote it (and resumes it)."""
    config = RunConfig(out=str(tmp_path), algos=("mlr", "er"), seeds=(0, 2), scale="comparison", episodes=3)
    run_pipeline(config, launch=recording_launcher([]))
    args = cli.build_parser().parse_args(["run", "--config", str(tmp_path / "run_config.json")])
    from pipeline.commands.run import run_config

    assert run_config(args) == config and to_dict(run_config(args)) == json.loads(
        (tmp_path / "run_config.json").read_text()
    )


def test_keep_best_validates_each_lifelong_stage_at_the_evals_horizon():
    """--keep best reaches every lifelong stage with the eval's --max-steps; the default keeps the last."""
    best = _planned(algos=("mlr",), keep="best", max_steps=123)["lifelong:mlr:seed0"].config.lifelong
    assert (best.selection.rule, best.selection.validate_max_steps) == ("best", 123)
    assert _planned(algos=("mlr",))["lifelong:mlr:seed0"].config.lifelong.selection.rule == "last"
    hour = _planned(algos=("mlr",), keep="best")  # the hour scale's horizon: the shorter limits
    assert hour["lifelong:mlr:seed0"].config.lifelong.selection.validate_max_steps == 280
    assert hour["eval:mlr_seed0"].config.eval.max_steps == 280
    assert _planned(algos=("mlr",), suite="libero_goal")["eval:mlr_seed0"].config.eval.max_steps == 300
    assert _planned(algos=("mlr",), scale="comparison")["eval:mlr_seed0"].config.eval.max_steps is None  # 600
    with pytest.raises(InputError, match="--keep"):
        RunConfig(keep="first")
    with pytest.raises(InputError, match="--batch-mix"):
        RunConfig(batch_mix="even")


def test_replay_share_sets_the_fixed_mix_and_is_refused_without_one():
    """--replay-share reaches every lifelong stage of a fixed mix, a scale's share applies only where its own
    mix does, and a share with pooled batches (which would ignore it) is refused naming the option."""
    half = _planned(algos=("mlr",), scale="comparison", replay_share=0.5)
    assert half["lifelong:mlr:seed0"].config.lifelong.replay_share == 0.5
    hour_fixed = _planned(algos=("mlr",), batch_mix="fixed")  # the hour scale has no share of its own
    assert hour_fixed["lifelong:mlr:seed0"].config.lifelong.replay_share == 0.5
    for bad in ({"replay_share": 0.0}, {"replay_share": 1.0}, {"replay_share": 0.3}):
        with pytest.raises(InputError, match="--replay-share"):
            RunConfig(**bad)  # 0 and 1 out of range; 0.3 with the hour scale's pooled batches
    with pytest.raises(InputError, match="--replay-share"):
        RunConfig(scale="comparison", batch_mix="pooled", replay_share=0.3)


def test_the_layout_names_every_path_the_run_writes_and_plans(tmp_path):
    config = RunConfig(out=str(tmp_path), algos=("mlr",), seeds=(0, 1), fronts="per-seed", workers=1)
    calls = []
    run_pipeline(config, launch=recording_launcher(calls))
    layout = config.layout
    assert layout.settings.is_file() and layout.progress.is_file()
    planned = plan_stages(config)
    assert [Path(argv[2]) for argv in calls] == [layout.stage_config(s.name) for s in planned]
    trees = {s.name: s.config for s in planned}
    assert trees["pretrain:seed1"].out == str(layout.pretrain(1))
    assert trees["encode:seed1"].store == str(layout.latents(1))
    assert trees["lifelong:mlr:seed1"].checkpoint == str(layout.checkpoint(1))
    assert trees["lifelong:mlr:seed1"].out == str(layout.lifelong_run("mlr", 1))
    assert trees["report"].out == str(layout.report)
