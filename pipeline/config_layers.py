"""A command's settings from a preset, a config file and the command line, as one typed dataclass tree.

A command's *schema* is a dataclass tree (``pipeline.configs``) whose dataclasses check their own values. It is
resolved in layers, each over the last:

1. the defaults that depend on other keys: a preset's values (``--preset NAME``, else the ``preset`` key of
   the file or of ``--set``, else the schema's default), the suite's demo counts;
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
    # a tuple field whose flag is given once per element (``--backbone-store A --backbone-store B``)
    repeat: bool = False

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


def comma_list(text: str) -> tuple[str, ...]:
    """``a, b,c`` -> ``("a", "b", "c")``."""
    return tuple(part.strip() for part in text.split(",") if part.strip())


def comma_ints(text: str) -> tuple[int, ...]:
    """``0, 1,2`` -> ``(0, 1, 2)``; argparse names the option for anything else."""
    try:
        return tuple(int(part) for part in comma_list(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma list of integers, got {text!r}") from None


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


def _dotted_keys(layer: dict[str, Any], prefix: str = "") -> set[str]:
    keys = set()
    for key, value in layer.items():
        keys.add(prefix + key)
        if isinstance(value, dict):
            keys |= _dotted_keys(value, f"{prefix}{key}.")
    return keys


def _required(schema: type, key: str) -> bool:
    """Whether the dotted ``key`` is a field without a default (in a dataclass that has one itself)."""
    *parents, leaf = key.split(".")
    owner = field_type(schema, ".".join(parents)) if parents else schema
    found = {f.name: f for f in dataclasses.fields(owner)}[leaf]
    return found.default is dataclasses.MISSING and found.default_factory is dataclasses.MISSING


def add_config_arguments(
    parser: argparse.ArgumentParser,
    schema: type,
    options: Sequence[Option],
    base: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> None:
    """``--config``, ``--set`` and the named ``options`` of ``schema``, each typed from its field. A named
    option defaults to None (not given: the layers below it decide); one whose key has no default, in the
    schema or in ``base`` (the bottom layer, ``resolve``), says it is required."""
    filled = _dotted_keys(base({})) if base is not None else set()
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
            " (required: here, in --config or with --set)"
            if option.key not in filled and _required(schema, option.key)
            else ""
        )
        if hint is bool:
            parser.add_argument(option.flag, action="store_true", default=None, help=text)
            continue
        kwargs: dict[str, Any] = {"default": None, "help": text}
        if not option.flag.startswith("-"):  # positional: none given leaves it to the file or --set
            kwargs["nargs"] = "*"
            kwargs["metavar"] = option.flag.rstrip("s").upper()
        elif option.repeat:
            kwargs["action"] = "append"
        elif typing.get_origin(hint) is Literal:
            kwargs["choices"] = typing.get_args(hint)
        elif option.parse is not None:
            kwargs["type"] = option.parse
        elif typing.get_origin(hint) is tuple:
            kwargs["type"] = comma_list
        elif hint in (int, float):
            kwargs["type"] = hint
        parser.add_argument(option.flag, **kwargs)


#: A named option's parsed value that sets its key to None (``--demos-lifelong all``: every demo), where a
#: value of None means the option was not given.
SET_NONE = object()


def resolve(
    schema: type[T],
    args: argparse.Namespace,
    options: Sequence[Option],
    base: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> T:
    """The ``schema`` instance the command line describes: ``--config``, the named ``options`` and ``--set``
    over ``base`` (module docstring)."""
    from omegaconf import OmegaConf

    layers: list[tuple[str, Any]] = []
    if args.config:
        layers.append((f"--config {args.config}", _read_config_file(args.config)))
    for option in options:
        value = getattr(args, option.dest)
        if value is not None and (option.flag.startswith("-") or value):  # argparse gives [] for none
            value = None if value is SET_NONE else list(value) if isinstance(value, tuple) else value
            layers.append((option.flag, OmegaConf.create(_nested(option.key, value))))
    for override in args.overrides:
        key, sep, _ = override.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--set {override}: expected KEY=VALUE, a dotted key of the config tree")
        layers.append((f"--set {override}", OmegaConf.from_dotlist([override])))
    return build(schema, layers, base, flags={o.key: o.flag for o in options})


def build(
    schema: type[T],
    layers: Sequence[tuple[str, Any]],
    base: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    flags: dict[str, str] | None = None,
) -> T:
    """The ``schema`` instance of ``layers`` (``(source, nested dict or DictConfig)``, each over the last) over
    ``base(given)``, where ``given`` is what the layers say, merged and untyped. A refused value names its
    source; a missing required key names its option (``flags``: key -> flag)."""
    from omegaconf import OmegaConf

    config = _writable(OmegaConf.structured(schema))
    if base is not None:
        given = OmegaConf.to_container(OmegaConf.merge(*(layer for _, layer in layers))) if layers else {}
        _merge_into(config, base(given), "the defaults")
    for source, layer in layers:
        _merge_into(config, layer, source)
    missing = sorted(OmegaConf.missing_keys(config))
    if missing:
        flags = flags or {}
        named_missing = ", ".join(f"{flags[k]} ({k})" if k in flags else k for k in missing)
        raise InputError(f"required: {named_missing}; give each as an option, in --config or with --set")
    return OmegaConf.to_object(config)  # the dataclasses' __post_init__ checks run here


def _writable(node: Any) -> Any:
    """``node`` with every frozen dataclass's node made writable (the instances built from it are frozen)."""
    from omegaconf import DictConfig, OmegaConf

    OmegaConf.set_readonly(node, False)
    if isinstance(node, DictConfig):
        for key in node:
            child = node._get_node(key)
            if isinstance(child, DictConfig):
                _writable(child)
    return node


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
