"""A command's settings from a preset, a config file and the command line, as one typed dataclass tree.

A command's *schema* is a dataclass tree (``pipeline.configs``) whose dataclasses check their own values. It is
resolved in layers, each over the last:

1. the defaults that depend on other keys: a preset's values (``--preset NAME``, else the ``preset`` key of
   the file or of ``--set``, else the schema's default), the suite's demo counts;
2. ``--config FILE``: YAML or JSON, any part of the tree (the ``config.yaml`` written beside an artefact is all
   of it, so passing it back reproduces the artefact);
3. the flags: one per leaf of the tree, named by its dotted key (``--lifelong.lr 3e-4`` is ``--set
   lifelong.lr=3e-4``; ``pipeline.schema_flags``), some with a short alias (``--lr``);
4. ``--set KEY=VALUE``, dotted keys, repeatable, in order.

OmegaConf's structured configs merge the layers and check each value against the dataclass field's type
(``Literal`` choices included); a misspelt key or a wrong value is refused naming the layer it came from and
the key, before anything is read or written. The dataclasses' own checks then run on the result.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from featurestore.errors import InputError
from featurestore.persist import atomic_path
from pipeline.schema_flags import add_flags, given, leaves

T = TypeVar("T")

#: The resolved config's file name, beside the artefact it made.
CONFIG_FILE = "config.yaml"


@dataclass(frozen=True)
class ConfigCommand:
    """A command's config tree: its schema, the short names of some of its keys, and its bottom layer.

    ``aliases``: flag -> dotted key, names the command had before its flags were generated (``--lr`` for
    ``lifelong.lr``), each an alias of the key's flag (``pipeline.schema_flags``); one without dashes is a
    positional argument. ``parsers``: key -> argparse type where the field's is not enough. ``defaults``: the
    bottom layer, from what the other layers say (module docstring)."""

    schema: type
    aliases: Mapping[str, str] = dataclasses.field(default_factory=dict)
    defaults: Callable[[dict[str, Any]], dict[str, Any]] | None = None
    parsers: Mapping[str, Callable[[str], Any]] = dataclasses.field(default_factory=dict)

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        """``--config``, ``--set`` and a flag for every leaf of the tree, with the aliases."""
        parser.add_argument(
            "--config",
            metavar="FILE",
            help=f"YAML or JSON settings, any part of the config tree (an artefact's {CONFIG_FILE} reproduces "
            "it); the flags and --set override it",
        )
        parser.add_argument(
            "--set",
            dest="overrides",
            metavar="KEY=VALUE",
            action="append",
            default=[],
            help="set a dotted key of the config tree (e.g. lifelong.lr=3e-4), over everything else; repeatable",
        )
        filled = _dotted_keys(self.defaults({})) if self.defaults is not None else set()
        add_flags(parser, self.schema, self.aliases, self.parsers, filled)

    def from_args(self, args: argparse.Namespace) -> Any:
        """The schema instance the parsed command line describes: ``--config``, the flags and ``--set`` over
        the defaults (module docstring)."""
        from omegaconf import OmegaConf

        layers: list[tuple[str, Any]] = []
        if args.config:
            layers.append((f"--config {args.config}", _read_config_file(args.config)))
        for flag, key, value in given(args, self.schema, self.aliases):
            layers.append((flag, OmegaConf.create(_nested(key, value))))
        for override in args.overrides:
            key, sep, _ = override.partition("=")
            if not sep or not key.strip():
                raise InputError(f"--set {override}: expected KEY=VALUE, a dotted key of the config tree")
            layers.append((f"--set {override}", OmegaConf.from_dotlist([override])))
        return build(self.schema, layers, self.defaults, self.flag_names())

    def build(self, values: dict[str, Any], source: str = "pipeline run") -> Any:
        """The schema instance of ``values`` (a nested dict of keys of the tree) over the defaults."""
        return build(self.schema, [(source, values)], self.defaults, self.flag_names())

    def flag_names(self) -> dict[str, str]:
        """key -> the flag a user knows it by: its alias, else its dotted flag."""
        names = {key: flag for flag, key in reversed(list(self.aliases.items()))}
        return {leaf.key: names.get(leaf.key, leaf.flag) for leaf in leaves(self.schema)}


def _dotted_keys(layer: dict[str, Any], prefix: str = "") -> set[str]:
    keys = set()
    for key, value in layer.items():
        keys.add(prefix + key)
        if isinstance(value, dict):
            keys |= _dotted_keys(value, f"{prefix}{key}.")
    return keys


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
