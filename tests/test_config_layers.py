"""Stage configs from a preset, --config, the named options and --set: order, round trip, refusals, and the
named options' consistency across commands."""

import argparse
import dataclasses
import re

import pytest

from featurestore.errors import InputError
from pipeline.commands.run import RUN_OPTIONS
from pipeline.config_layers import add_config_arguments, field_type, resolve, write_config
from pipeline.configs import STAGE_COMMANDS
from pipeline.run import RunConfig
from train.lifelong.config import LIFELONG_PRESETS

COMMANDS = {
    name: (command.schema, command.options, command.defaults) for name, command in STAGE_COMMANDS.items()
}
COMMANDS["run"] = (RunConfig, RUN_OPTIONS, None)
REQUIRED = {
    "lifelong": ["--store", "s.zarr", "--checkpoint", "p.pt", "--out", "run"],
    "pretrain": ["--data", "demos", "--out", "run"],
    "encode": ["--data", "demos", "--store", "s.zarr", "--checkpoint", "p.pt"],
    "eval": ["--run", "runs/x"],
    "demos": ["--suite", "libero_goal", "--out", "demos"],
    "report": ["runs/a", "runs/b"],
    "run": [],
}


def _resolve(command: str, argv: list[str]):
    schema, options, defaults = COMMANDS[command]
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, schema, options)
    return resolve(schema, parser.parse_args(argv), options, defaults or _run_defaults(command))


def _run_defaults(command: str):
    from pipeline.commands.run import _defaults

    return _defaults if command == "run" else None


def test_layers_apply_preset_then_file_then_options_then_set(tmp_path) -> None:
    config = tmp_path / "c.yaml"
    config.write_text("lifelong:\n  lr: 0.01\n  epochs: 7\n  batch_size: 5\n  ifa: {alpha: 0.2}\n")
    argv = [*REQUIRED["lifelong"], "--preset", "paper", "--config", str(config), "--epochs", "3"]
    stage = _resolve("lifelong", [*argv, "--set", "lifelong.batch_size=9", "--set", "lifelong.batch_size=11"])
    paper = LIFELONG_PRESETS["paper"]
    assert stage.lifelong.warmup_steps == paper.warmup_steps and stage.lifelong.loss_steps == paper.loss_steps
    assert stage.lifelong.lr == 0.01 and stage.lifelong.ifa.alpha == 0.2  # the file over the preset
    assert stage.lifelong.epochs == 3  # the named option over the file
    assert stage.lifelong.batch_size == 11  # --set over both, the last one winning
    assert stage.preset == "paper" and stage.store == "s.zarr"


def test_a_files_preset_is_the_base_of_its_values(tmp_path) -> None:
    config = tmp_path / "c.json"
    config.write_text('{"preset": "tiny", "lifelong": {"seed": 4}}')
    stage = _resolve("lifelong", [*REQUIRED["lifelong"], "--config", str(config)])
    assert stage.lifelong.epochs == LIFELONG_PRESETS["tiny"].epochs and stage.lifelong.seed == 4


@pytest.mark.parametrize("command", ["lifelong", "pretrain"])
@pytest.mark.parametrize("preset", ["cpu", "paper", "tiny"])
def test_the_written_config_reads_back_to_the_same_stage(tmp_path, command, preset) -> None:
    first = _resolve(command, [*REQUIRED[command], "--preset", preset, "--seed", "3", "--tasks", "a, b"])
    write_config(first, tmp_path / "config.yaml")
    again = _resolve(command, ["--config", str(tmp_path / "config.yaml")])
    assert again == first and dataclasses.is_dataclass(again) and again.tasks == ("a", "b")


@pytest.mark.parametrize(
    ("command", "argv"),
    [
        ("encode", ["--demos-lifelong", "all", "--backbone-store", "a.zarr", "--backbone-store", "b.zarr"]),
        ("eval", ["--episodes", "3", "--mode", "gripper_vote", "--render-lod", "full", "--only", "t1,t2"]),
        ("demos", ["--tasks", "0,put_the_bowl_on_the_plate", "--push-rate", "0.1", "--render-lod", "full"]),
        ("report", ["--no-umap", "--video", "1:T1:0", "--video", "2:T2:1", "--umap-stage", "2"]),
        ("run", ["--suite", "libero_goal", "--algos", "mlr,er", "--seeds", "0,2", "--scale", "comparison"]),
    ],
)
def test_every_command_reads_its_written_config_back(tmp_path, command, argv) -> None:
    first = _resolve(command, [*REQUIRED[command], *argv])
    write_config(first, tmp_path / "config.yaml")
    assert _resolve(command, ["--config", str(tmp_path / "config.yaml")]) == first


def test_defaults_that_follow_other_keys() -> None:
    assert _resolve("run", ["--suite", "libero_goal"]).out == "runs/libero_goal"
    assert _resolve("eval", ["--checkpoint", "p.pt", "--suite", "libero_object"]).eval.tasks == "base"
    assert _resolve("eval", ["--run", "r"]).eval.tasks == "lifelong"
    goal = _resolve("encode", [*REQUIRED["encode"], "--suite", "libero_goal"])
    assert (goal.demos.base, goal.demos.lifelong) == (None, 10)  # the protocol's: every base demo, 10
    assert _resolve("encode", [*REQUIRED["encode"], "--demos-lifelong", "all"]).demos.lifelong is None


def test_a_pretrain_key_nested_deep_is_set_by_its_dotted_name() -> None:
    stage = _resolve("pretrain", [*REQUIRED["pretrain"], "--set", "policy.vision.feature_block=4"])
    assert stage.policy.vision.feature_block == 4
    assert _resolve("pretrain", [*REQUIRED["pretrain"], "--feature-block", "4"]) == stage


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["--set", "lifelong.lr=abc"],
            r"--set lifelong.lr=abc: lifelong.lr: .*could not be converted to Float",
        ),
        (["--set", "lifelong.lrr=1"], r"lifelong.lrr: Key 'lrr' not in 'LifelongConfig'. Did you mean: 'lr'"),
        (["--set", "lifelong.loss_steps=bad"], r"expected one of \['last', 'all'\]"),
        (["--set", "lifelong.lr"], r"--set lifelong.lr: expected KEY=VALUE"),
        (["--epochs", "0"], r"--epochs must be >= 1"),  # the dataclass's own check
        (["--preset", "huge"], r"--preset: unknown preset 'huge'"),
    ],
)
def test_a_bad_value_is_refused_naming_where_it_came_from(argv, message) -> None:
    with pytest.raises(InputError, match=message):
        _resolve("lifelong", [*REQUIRED["lifelong"], *argv])


def test_a_bad_file_is_refused_naming_it(tmp_path) -> None:
    unknown = tmp_path / "unknown.json"
    unknown.write_text('{"lifelong": {"epochz": 1}}')
    with pytest.raises(
        InputError, match=r"--config .*unknown.json: lifelong.epochz: .*Did you mean: 'epochs'"
    ):
        _resolve("lifelong", [*REQUIRED["lifelong"], "--config", str(unknown)])
    listed = tmp_path / "list.yaml"
    listed.write_text("- 1\n")
    with pytest.raises(InputError, match=r"list.yaml: expected a mapping"):
        _resolve("lifelong", ["--config", str(listed)])
    with pytest.raises(InputError, match=r"--config .*absent.yaml: no such file"):
        _resolve("lifelong", ["--config", str(tmp_path / "absent.yaml")])


def test_missing_required_settings_are_named_with_their_options() -> None:
    with pytest.raises(InputError, match=r"required: --checkpoint \(checkpoint\), --out \(out\), --store"):
        _resolve("lifelong", ["--algo", "mlr"])


def test_clip_on_a_backbone_without_clip_is_refused() -> None:
    with pytest.raises(InputError, match=r"--clip \(policy.vision.clip_model\): preset 'cpu' has no CLIP"):
        _resolve("pretrain", [*REQUIRED["pretrain"], "--clip", "some/dir"])


def test_named_options_are_keys_of_their_tree_and_one_name_each_across_commands() -> None:
    flag_of_leaf: dict[str, str] = {}
    leaf_of_flag: dict[str, str] = {}
    for command, (schema, options, _) in COMMANDS.items():
        assert len({o.flag for o in options}) == len(options), command
        for option in options:
            field_type(schema, option.key)  # KeyError for a key that is not in the tree
            assert option.help.strip(), f"{command} {option.flag} has no help"
            # one style for a stated default: "(default: X)", or "X (default)" in a list of choices
            assert not re.search(r"\(default [^(]", option.help), f"{command} {option.flag}: say (default: X)"
            if command == "run":  # its keys size several stages at once (demos_per_base_task, ...)
                continue
            leaf = option.key.rsplit(".", 1)[-1]
            assert flag_of_leaf.setdefault(leaf, option.flag) == option.flag, f"{leaf}: two flags"
            assert leaf_of_flag.setdefault(option.flag, leaf) == leaf, f"{option.flag}: two settings"
