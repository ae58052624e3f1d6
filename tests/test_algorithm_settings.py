"""Each algorithm owns its settings subtree (``config_type``): a module dropped in the algorithms folder brings
``lifelong.<key>`` to ``--set``, the generated flags, ``--config`` files and its short flags, with no edit
elsewhere, and the subtree is recorded in its own runs only."""

from __future__ import annotations

import dataclasses
import json
import pickle
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from featurestore.persist import to_dict
from train.lifelong.algorithms import registry
from train.lifelong.algorithms.base import LifelongAlgorithm
from train.lifelong.config import LIFELONG_PRESETS, LifelongConfig

PACKAGE = Path(__file__).resolve().parent.parent / "train" / "lifelong" / "algorithms"

DROPPED = '''
from dataclasses import dataclass

from featurestore.errors import require
from train.lifelong.algorithms.base import LifelongAlgorithm
from train.lifelong.algorithms.registry import register


@dataclass(frozen=True)
class DroppedConfig:
    """The dropped algorithm's settings."""

    width: int = 2  # how wide
    mode: str = "a"  # which mode

    def __post_init__(self) -> None:
        require(self.width >= 1, "lifelong.dropped.width", ">= 1", self.width)


@register
class Dropped(LifelongAlgorithm):
    name = "dropped"
    config_type = DroppedConfig
    config_aliases = {"--dropped-width": "width"}
'''

#: Loads the algorithms package with a second folder holding ``dropped.py`` (a fresh process), then resolves
#: ``pipeline lifelong`` command lines and prints their recorded trees' ``lifelong`` part as JSON, one per line.
RESOLVE = """
import importlib.util, json, sys
import train.lifelong
spec = importlib.util.spec_from_file_location('train.lifelong.algorithms', {init!r},
    submodule_search_locations=[{package!r}, {extra!r}])
module = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = module
spec.loader.exec_module(module)
from featurestore.errors import InputError
from featurestore.persist import to_dict
from pipeline.cli import build_parser
from pipeline.configs import STAGE_COMMANDS
for argv in json.loads(sys.argv[1]):
    args = build_parser().parse_args(['lifelong', '--store', 's', '--checkpoint', 'c', '--out', 'o', *argv])
    try:
        print(json.dumps(to_dict(STAGE_COMMANDS['lifelong'].from_args(args))['lifelong']))
    except InputError as err:
        print(json.dumps({{'error': str(err)}}))
"""


def _resolve_with_dropped(tmp_path: Path, *argvs: list[str]) -> list[dict]:
    (tmp_path / "plugins").mkdir()
    (tmp_path / "plugins" / "dropped.py").write_text(DROPPED)
    code = RESOLVE.format(
        init=str(PACKAGE / "__init__.py"), package=str(PACKAGE), extra=str(tmp_path / "plugins")
    )
    result = subprocess.run(
        [sys.executable, "-c", code, json.dumps(list(argvs))], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    return [json.loads(line) for line in result.stdout.splitlines()]


def test_a_dropped_algorithm_module_brings_its_settings_subtree(tmp_path):
    config = tmp_path / "dropped.yaml"
    config.write_text("lifelong:\n  dropped:\n    mode: b\n")
    default, by_set, by_flag, by_alias, by_file, other, refused = _resolve_with_dropped(
        tmp_path,
        ["--algo", "dropped"],
        ["--algo", "dropped", "--set", "lifelong.dropped.width=5"],
        ["--algo", "dropped", "--lifelong.dropped.width", "6"],
        ["--algo", "dropped", "--dropped-width", "7"],
        ["--algo", "dropped", "--config", str(config)],
        ["--algo", "mlr", "--set", "lifelong.dropped.width=5"],
        ["--algo", "dropped", "--set", "lifelong.dropped.width=0"],
    )
    assert default["dropped"] == {"width": 2, "mode": "a"}
    assert by_set["dropped"]["width"] == 5
    assert by_flag["dropped"]["width"] == 6
    assert by_alias["dropped"]["width"] == 7
    assert by_file["dropped"] == {"width": 2, "mode": "b"}
    # recorded in its own runs only: another algorithm's run records what it recorded without the module
    mlr = to_dict(dataclasses.replace(LIFELONG_PRESETS["cpu"], algo="mlr"))
    assert other == mlr
    assert refused["error"].startswith("lifelong.dropped.width")


def test_each_algorithms_settings_are_recorded_in_its_own_runs_and_ifa_in_every_run():
    base = LIFELONG_PRESETS["cpu"]
    recorded = {algo: to_dict(dataclasses.replace(base, algo=algo)) for algo in ("mlr", "ewc", "m2distill")}
    assert "ewc" not in recorded["mlr"] and "m2distill" not in recorded["mlr"]
    assert recorded["ewc"]["ewc"] == {"strength": 5e4, "gamma": 0.9} and "m2distill" not in recorded["ewc"]
    assert "m2distill" in recorded["m2distill"] and "ewc" not in recorded["m2distill"]
    assert all("ifa" in r for r in recorded.values())  # as every run directory recorded it before


def test_the_built_config_is_a_frozen_typed_dataclass_that_pickles():
    config = LIFELONG_PRESETS["paper"]
    assert dataclasses.is_dataclass(LifelongConfig) and LifelongConfig.__dataclass_params__.frozen
    assert pickle.loads(pickle.dumps(config)) == config
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.ewc = None  # type: ignore[misc]


@dataclass(frozen=True)
class _Settings:
    size: int = 1


@dataclass
class _Unfrozen:
    size: int = 1


@pytest.mark.parametrize(
    ("attributes", "message"),
    [
        ({"config_type": _Unfrozen}, "frozen dataclass"),
        ({"config_type": _Settings, "config_key": "not a key"}, "not an identifier"),
        ({"config_aliases": {"--size": "size"}}, "without a config_type"),
        ({"config_type": _Settings, "config_key": "ifa"}, "declared differently"),
        ({"config_type": _Settings}, "registered after"),
    ],
)
def test_register_refuses_settings_it_cannot_give_a_subtree(attributes, message):
    cls = type("Probe", (LifelongAlgorithm,), {"name": "probe", **attributes})
    with pytest.raises(TypeError, match=message):
        registry.register(cls)
    assert "probe" not in registry.ALGORITHMS


@dataclass(frozen=True)
class _Other:
    width: int = 1


def test_the_subtrees_aliases_name_their_keys_and_no_flag_twice(monkeypatch):
    def probe(name, config_type, aliases):
        return type(
            name, (LifelongAlgorithm,), {"name": name, "config_type": config_type, "config_aliases": aliases}
        )

    monkeypatch.setattr(registry, "ALGORITHMS", {"a": probe("a", _Settings, {"--size": "sizes"})})
    with pytest.raises(
        TypeError, match=r"lifelong.a: config_aliases name keys not in _Settings: \['sizes'\]"
    ):
        registry.config_subtrees()
    monkeypatch.setattr(
        registry,
        "ALGORITHMS",
        {"a": probe("a", _Settings, {"--n": "size"}), "b": probe("b", _Other, {"--n": "width"})},
    )
    with pytest.raises(TypeError, match=r"lifelong.b: config_aliases \['--n'\] are another subtree's"):
        registry.config_subtrees()
