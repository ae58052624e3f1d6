"""A command's settings from a preset, a config file and the command line, as one typed dataclass tree.

A command's *schema* is a dataclass tree (``pipeline.configs``) whose dataclasses check their own values. It is
resolved in layers, each over the last:

1. the preset's values (``--preset NAME``, else the file's ``preset`` key, else the schema's default);
2. ``--config FILE``: YAML or JSON, any part of the tree (the ``config.yaml`` written beside an artefact is all
   of it, so passing it back reproduces the artefact);
3. the named options: each is a shorthand for one key (``--lr 3e-4`` is ``--set lifelong.lr=3e-4``);
4. ``--set KEY=VALUE``, dotted keys, repeatable, in order.

OmegaConf's structured configs merge the layers and check each value against the dataclass field's type
(``Literal`` choices included); a misspelt key or a wrong value is refused naming the layer it came from and
the key, before anything is read or written. The dataclasses' own checks then run on the result.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

from featurestore.errors import InputError
from featurestore.persist import atomic_path

T = TypeVar("T")

#: The resolved config's file name, beside the artefact it made.
CONFIG_FILE = "config.yaml"


@dataclass(frozen=True)
class Option:
    """A named command-line option: ``flag VALUE`` sets ``key`` (dotted, in the command's schema)."""

    flag: str
    key: str
    help: str
    # argparse ``type`` (a tuple field takes a comma list); None: from the field's type
    parse: Callable[[str], Any] | None = None

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


def comma_list(text: str) -> tuple[str, ...]:
    """``a, b,c`` -> ``("a", "b", "c")``."""
    return tuple(part.strip() for part in text.split(",") if part.strip())


def field_type(schema: type, key: str) -> Any:
    """The type hint of the dotted ``key`` in dataclass ``schema``, ``None`` unwrapped from an optional."""
    hint: Any = schema
    for name in key.split("."):
        if not dataclasses.is_dataclass(hint):
            raise KeyError(key)
        hints = typing.get_type_hints(hint)
        if name not in hints:
            raise KeyError(key)
        hint = _without_none(hints[name])
    return hint


def _without_none(hint: Any) -> Any:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _required(schema: type, key: str) -> bool:
    """Whether the dotted ``key`` is a field without a default (in a dataclass that has one itself)."""
    *parents, leaf = key.split(".")
    owner = field_type(schema, ".".join(parents)) if parents else schema
    found = {f.name: f for f in dataclasses.fields(owner)}[leaf]
    return found.default is dataclasses.MISSING and found.default_factory is dataclasses.MISSING


def add_config_arguments(parser: argparse.ArgumentParser, schema: type, options: Sequence[Option]) -> None:
    """``--config``, ``--set`` and the named ``options`` of ``schema``, each typed from its field. A named
    option defaults to None (not given: the layers below it decide)."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        help=f"YAML or JSON settings, any part of the config tree (an artefact's {CONFIG_FILE} reproduces it); "
        "the named options and --set override it",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        help="set a dotted key of the config tree (e.g. lifelong.lr=3e-4), over everything else; repeatable",
    )
    for option in options:
        hint = field_type(schema, option.key)
        text = option.help + (
            " (required: here, in --config or with --set)" if _required(schema, option.key) else ""
        )
        if hint is bool:
            parser.add_argument(option.flag, action="store_true", default=None, help=text)
            continue
        kwargs: dict[str, Any] = {"default": None, "help": text}
        if typing.get_origin(hint) is Literal:
            kwargs["choices"] = typing.get_args(hint)
        elif option.parse is not None:
            kwargs["type"] = option.parse
        elif typing.get_origin(hint) is tuple:
            kwargs["type"] = comma_list
        elif hint in (int, float):
            kwargs["type"] = hint
        parser.add_argument(option.flag, **kwargs)


def resolve(
    schema: type[T],
    args: argparse.Namespace,
    options: Sequence[Option],
    preset_values: Callable[[str], dict[str, Any]] | None = None,
) -> T:
    """The ``schema`` instance the layers describe (module docstring). ``preset_values(name)`` gives the
    preset's layer (a nested dict) for the resolved ``preset`` key."""
    from omegaconf import OmegaConf

    file_layer = _read_config_file(args.config) if args.config else OmegaConf.create()
    named = [(option, getattr(args, option.dest)) for option in options]
    config = OmegaConf.structured(schema)
    OmegaConf.set_readonly(
        config, False
    )  # a frozen dataclass's config is read-only; the instance stays frozen
    if preset_values is not None:
        name = next((v for o, v in named if o.key == "preset" and v is not None), None)
        name = name or file_layer.get("preset") or config.get("preset")
        _merge_into(config, preset_values(str(name)), "--preset")
    if args.config:
        _merge_into(config, file_layer, f"--config {args.config}")
    for option, value in named:
        if value is not None:
            _merge_into(
                config, _nested(option.key, list(value) if isinstance(value, tuple) else value), option.flag
            )
    for override in args.overrides:
        key, sep, _ = override.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--set {override}: expected KEY=VALUE, a dotted key of the config tree")
        _merge_into(config, OmegaConf.from_dotlist([override]), f"--set {override}")
    missing = sorted(OmegaConf.missing_keys(config))
    if missing:
        flags = {o.key: o.flag for o in options}
        named_missing = ", ".join(f"{flags[k]} ({k})" if k in flags else k for k in missing)
        raise InputError(f"required: {named_missing}; give each as an option, in --config or with --set")
    return OmegaConf.to_object(config)  # the dataclasses' __post_init__ checks run here


def _nested(key: str, value: Any) -> dict[str, Any]:
    *parents, leaf = key.split(".")
    layer: dict[str, Any] = {leaf: value}
    for parent in reversed(parents):
        layer = {parent: layer}
    return layer


def _merge_into(config: Any, layer: Any, source: str) -> None:
    """Merge ``layer`` into the structured ``config`` in place; a refused key or value names ``source``."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    try:
        config.merge_with(OmegaConf.create(layer) if isinstance(layer, dict) else layer)
    except OmegaConfBaseException as err:
        raise InputError(f"{source}: {_reason(err)}") from None


def _reason(err: Exception) -> str:
    """OmegaConf's message without its object dump: the reason, then the full key."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    key = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("full_key:")), None)
    reason = lines[0] if lines else type(err).__name__
    return f"{key}: {reason}" if key else reason


def _read_config_file(path: str) -> Any:
    from omegaconf import DictConfig, OmegaConf

    file = Path(path)
    if not file.is_file():
        raise InputError(f"--config {path}: no such file")
    try:
        layer = OmegaConf.load(file)  # YAML, of which JSON is a subset
    except Exception as err:  # yaml's parser errors have no common base worth naming
        raise InputError(f"--config {path}: not YAML or JSON ({type(err).__name__}: {err})") from None
    if not isinstance(layer, DictConfig):
        raise InputError(f"--config {path}: expected a mapping of config keys, got a list")
    return layer


def write_config(config: Any, path: str | Path) -> None:
    """Write the resolved ``config`` (a schema instance) as YAML to ``path``, atomically."""
    from omegaconf import OmegaConf

    with atomic_path(path) as tmp:
        tmp.write_text(OmegaConf.to_yaml(OmegaConf.structured(config)))
