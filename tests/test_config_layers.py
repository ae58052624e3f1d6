"""Stage configs from a preset, --config, the flags and --set: order, round trip, refusals, and the aliases'
consistency across commands."""

import argparse
import dataclasses
import re

import pytest

from featurestore.errors import InputError
from pipeline.commands.run import COMMAND as RUN_COMMAND
from pipeline.config_layers import write_config
from pipeline.configs import STAGE_COMMANDS
from pipeline.schema_flags import leaves
from train.lifelong.config import LIFELONG_PRESETS

COMMANDS = {**STAGE_COMMANDS, "run": RUN_COMMAND}
REQUIRED = {
    "lifelong": ["--store", "s.zarr", "--checkpoint", "p.pt", "--out", "run"],
    "pretrain": ["--data", "demos", "--out", "run"],
    "encode": ["--data", "demos", "--store", "s.zarr", "--checkpoint", "p.pt"],
    "eval": ["--run", "runs/x"],
    "demos": ["--suite", "libero_goal", "--out", "demos"],
    "report": ["runs/a", "runs/b"],
    "run": [],
}


def _parser(command: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"pipeline {command}")
    COMMANDS[command].add_arguments(parser)
    return parser


def _resolve(command: str, argv: list[str]):
    return COMMANDS[command].from_args(_parser(command).parse_args(argv))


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


def test_aliases_are_keys_of_their_tree_and_one_name_each_across_commands() -> None:
    flag_of_leaf: dict[str, str] = {}
    leaf_of_flag: dict[str, str] = {}
    for command, config in COMMANDS.items():
        keys = {leaf.key for leaf in leaves(config.schema)}
        for flag, key in config.aliases.items():
            assert key in keys, f"{command} {flag}: {key} is not a key of {config.schema.__name__}"
            if command == "run":  # its keys size several stages at once (demos_per_base_task, ...)
                continue
            leaf = key.rsplit(".", 1)[-1]
            assert flag_of_leaf.setdefault(leaf, flag) == flag, f"{leaf}: two flags"
            assert leaf_of_flag.setdefault(flag, leaf) == leaf, f"{flag}: two settings"


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_leaf_has_its_own_help_from_its_field(command) -> None:
    """The help a flag shows is its field's documentation: every leaf has one, and no two fields of a dataclass
    share it (a comment block above several fields documents them all)."""
    seen: dict[tuple[str, str], str] = {}
    for leaf in leaves(COMMANDS[command].schema):
        assert leaf.help.strip(), f"{command} {leaf.flag}: no documentation on the field"
        # one style for a stated default: "(default: X)", or "X (default)" in a list of choices
        assert not re.search(r"\(default [^(]", leaf.help), f"{command} {leaf.flag}: say (default: X)"
        other = seen.setdefault((leaf.group, leaf.help), leaf.key)
        assert other == leaf.key, f"{command}: {other} and {leaf.key} share their help"


@pytest.mark.parametrize(
    "argv",
    [
        ["--lifelong.lr", "3e-4"],
        ["--lr", "3e-4"],
        ["--set", "lifelong.lr=3e-4"],
    ],
)
def test_a_dotted_flag_its_alias_set_and_a_file_are_one_setting(tmp_path, argv) -> None:
    config = tmp_path / "c.yaml"
    config.write_text("lifelong: {lr: 3.0e-4}\n")
    from_file = _resolve("lifelong", [*REQUIRED["lifelong"], "--config", str(config)])
    assert _resolve("lifelong", [*REQUIRED["lifelong"], *argv]) == from_file
    assert from_file.lifelong.lr == 3e-4


def test_every_leaf_is_a_flag_typed_from_its_field(tmp_path) -> None:
    required = REQUIRED["lifelong"]
    stage = _resolve(
        "lifelong",
        [*required, "--lifelong.selection.rule", "best", "--lifelong.ifa.modalities", "agentview, language"],
    )
    assert stage.lifelong.selection.rule == "best" and stage.lifelong.ifa.modalities == (
        "agentview",
        "language",
    )
    with pytest.raises(SystemExit):  # a Literal's choices
        _parser("lifelong").parse_args([*required, "--lifelong.batch_mix", "mixed"])
    with pytest.raises(SystemExit):  # an int field
        _parser("lifelong").parse_args([*required, "--lifelong.warmup_steps", "many"])
    # a tuple: a comma list, the flag repeated adds to it (an alias too)
    encode = _resolve("encode", [*REQUIRED["encode"], "--backbone_stores", "a,b", "--backbone-store", "c"])
    assert encode.backbone_stores == ("a", "b", "c")
    assert _resolve("run", ["--seeds", "0, 2"]).seeds == (0, 2)
    # an Optional takes null; a bool is --KEY / --no-KEY
    assert _resolve("lifelong", [*required, "--lifelong.ifa.alpha", "0.5"]).lifelong.ifa.alpha == 0.5
    config = tmp_path / "c.yaml"
    config.write_text("lifelong: {ifa: {alpha: 0.5}}\n")
    unset = _resolve("lifelong", [*required, "--config", str(config), "--lifelong.ifa.alpha", "null"])
    assert unset.lifelong.ifa.alpha is None
    assert _resolve("demos", [*REQUIRED["demos"], "--no-env.cameras"]).env.cameras is False
    assert _resolve("demos", [*REQUIRED["demos"], "--env.render.shadows"]).env.render.shadows is True
    assert _resolve("report", [*REQUIRED["report"], "--no-umap"]).no_umap is True


def test_help_shows_each_subtree_under_its_key_with_the_fields_documentation() -> None:
    text = _parser("lifelong").format_help()
    assert re.search(r"^lifelong\.selection:$", text, re.MULTILINE)
    assert re.search(r"--lifelong\.lr LR, --lr LR\s+peak learning rate", text)
    assert "(required: here, in --config or with --set)" in " ".join(text.split())  # --store has no default
