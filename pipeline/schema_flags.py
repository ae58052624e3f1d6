"""A command's flags generated from its config schema: one per leaf field, named by its dotted key.

Every leaf of the tree is ``--KEY VALUE`` with the key as in a ``--config`` file and ``--set KEY=VALUE``
(``--lifelong.lr 3e-4``), typed from the field: a ``Literal`` takes its choices, a tuple a comma list (the flag
repeated adds to it), a bool is ``--KEY`` / ``--no-KEY``, an ``Optional`` also takes ``null``. Its help is
the field's own documentation, its trailing ``# comment``, ``#:`` comment or attribute docstring (read by tyro,
``field_help``). A command's short names (``--lr``) are aliases of those flags, the same argparse option, so
they have the field's help, type and choices too. The flags of each subtree are grouped under its key in
``--help``.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

#: A flag's parsed value that sets its key to None (``null``, or ``--demos-lifelong all``: every demo); a value
#: of None means the flag was not given.
SET_NONE = object()
#: The word that sets an ``Optional`` field to None, as in YAML and ``--set``.
NULL = "null"


@dataclass(frozen=True)
class Leaf:
    """A leaf field of a schema: its dotted key, type (``None`` unwrapped), help and whether it has a default."""

    key: str
    hint: Any
    optional: bool
    required: bool
    help: str
    group: str  # the dotted key of the dataclass holding it ("" at the root)
    group_help: str

    @property
    def flag(self) -> str:
        return f"--{self.key}"


def leaves(schema: type, prefix: str = "") -> Iterator[Leaf]:
    """Every leaf field of dataclass ``schema``, depth first in field order (a nested dataclass is a subtree)."""
    hints = typing.get_type_hints(schema)
    for found in dataclasses.fields(schema):
        hint, optional = without_none(hints[found.name])
        key = prefix + found.name
        if dataclasses.is_dataclass(hint):
            yield from leaves(hint, f"{key}.")
            continue
        yield Leaf(
            key=key,
            hint=hint,
            optional=optional,
            required=found.default is dataclasses.MISSING and found.default_factory is dataclasses.MISSING,
            help=field_help(_declaring(schema, found.name), found.name) or "",
            group=prefix.rstrip("."),
            group_help=_first_line(schema.__doc__),
        )


def _declaring(schema: type, name: str) -> type:
    """The class of ``schema``'s bases whose body declares field ``name``: where its documentation is written (a
    dataclass built with ``make_dataclass``, the lifelong config, has no source of its own)."""
    return next(c for c in schema.__mro__ if name in vars(c).get("__annotations__", {}))


def field_help(owner: type, name: str) -> str | None:
    """The documentation of field ``name`` of dataclass ``owner``: its attribute docstring, trailing comment, or
    the comment lines above it (tyro's reading of a field's documentation, as its own CLIs show it)."""
    from tyro._docstrings import get_field_docstring

    doc = get_field_docstring(owner, name, ())
    return None if doc is None else " ".join(doc.split())


def without_none(hint: Any) -> tuple[Any, bool]:
    """(``hint`` without ``None``, whether it had it) for an optional; ``(hint, False)`` otherwise."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1 and len(args) < len(typing.get_args(hint)):
            return args[0], True
    return hint, False


def _first_line(doc: str | None) -> str:
    return (doc or "").strip().split("\n\n")[0].replace("\n", " ")


def comma_list(text: str) -> tuple[str, ...]:
    """``a, b,c`` -> ``("a", "b", "c")``."""
    return tuple(part.strip() for part in text.split(",") if part.strip())


def _comma_list_of(parse: Callable[[str], Any]) -> Callable[[str], tuple[Any, ...]]:
    def parse_list(text: str) -> tuple[Any, ...]:
        try:
            return tuple(parse(part) for part in comma_list(text))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected a comma list of {parse.__name__}, got {text!r}"
            ) from None

    return parse_list


def _or_null(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    def parse_or_null(text: str) -> Any:
        return SET_NONE if text == NULL else parse(text)

    parse_or_null.__name__ = parse.__name__  # argparse names the type in its message
    return parse_or_null


class _BoolFlag(argparse.Action):
    """``--KEY`` (and its aliases) sets True, ``--no-KEY`` False (argparse's BooleanOptionalAction, with the
    negative for the dotted name only)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: Any) -> None:
        negative = f"--no-{option_strings[0][2:]}"
        super().__init__([*option_strings, negative], dest, nargs=0, **kwargs)

    def __call__(self, parser: Any, namespace: Any, values: Any, option_string: str | None = None) -> None:
        setattr(namespace, self.dest, option_string != self.option_strings[-1])


def add_flags(
    parser: argparse.ArgumentParser,
    schema: type,
    aliases: Mapping[str, str],
    parsers: Mapping[str, Callable[[str], Any]],
    filled: set[str],
) -> None:
    """A flag for every leaf of ``schema``, with its ``aliases`` (flag -> key; one without dashes is a positional
    argument), in a group per subtree. ``parsers``: key -> argparse type where the field's is not enough (``all``
    for a demo count); ``filled``: the keys the bottom layer sets, so a leaf without a default is required only
    where they do not."""
    groups: dict[str, Any] = {}
    names_of: dict[str, list[str]] = {}
    for alias, key in aliases.items():
        names_of.setdefault(key, []).append(alias)
    known = set()
    for leaf in leaves(schema):
        known.add(leaf.key)
        if leaf.group not in groups:
            groups[leaf.group] = (
                parser if not leaf.group else parser.add_argument_group(leaf.group, leaf.group_help)
            )
        help_text = leaf.help + (
            " (required: here, in --config or with --set)" if leaf.required and leaf.key not in filled else ""
        )
        names = [leaf.flag, *(n for n in names_of.get(leaf.key, ()) if n.startswith("-") and n != leaf.flag)]
        kwargs = _argument(leaf, parsers.get(leaf.key))
        groups[leaf.group].add_argument(*names, dest=leaf.key, default=None, help=help_text, **kwargs)
        for positional in (n for n in names_of.get(leaf.key, ()) if not n.startswith("-")):
            parser.add_argument(
                _positional_dest(positional), nargs="*", metavar=_metavar(positional), help=leaf.help
            )
    # one line, not one entry per leaf: the flags are listed below it, by subtree
    positionals = "".join(f" [{_metavar(a)} ...]" for a in aliases if not a.startswith("-"))
    parser.usage = f"%(prog)s [--config FILE] [--set KEY=VALUE] [--KEY VALUE ...]{positionals}"
    unknown = sorted(set(aliases.values()) - known)
    if unknown:
        raise KeyError(f"aliases of keys not in {schema.__name__}: {unknown}")


def _argument(leaf: Leaf, parse: Callable[[str], Any] | None) -> dict[str, Any]:
    """argparse's ``action``, ``type``, ``choices`` and ``metavar`` of ``leaf``'s flag."""
    hint = leaf.hint
    if hint is bool:
        return {"action": _BoolFlag}
    metavar = leaf.key.rsplit(".", 1)[-1].upper()
    if typing.get_origin(hint) is Literal:
        return {"choices": [*typing.get_args(hint), *([NULL] if leaf.optional else [])]}
    if typing.get_origin(hint) is tuple:
        item = typing.get_args(hint)[0]
        return {
            "action": "extend",
            "type": parse or _comma_list_of(item if item in (int, float) else str),
            "metavar": f"{metavar}[,...]",
        }
    base = parse or (hint if hint in (int, float) else str)
    return {"type": _or_null(base) if leaf.optional else base, "metavar": metavar}


def _metavar(positional: str) -> str:
    return positional.rstrip("s").upper()


def _positional_dest(alias: str) -> str:
    """Where a positional alias is parsed to: not its key's, which the flag's value is parsed to."""
    return f"{alias}_positional"


def given(args: argparse.Namespace, schema: type, aliases: Mapping[str, str]) -> list[tuple[str, str, Any]]:
    """``(flag, key, value)`` of every leaf of ``schema`` the command line gave, in schema order (the flag as the
    leaf's dotted name; a positional's by its name), its value as the tree takes it (None for ``null``, a list
    for a tuple)."""
    found = []
    positionals = {key: alias for alias, key in aliases.items() if not alias.startswith("-")}
    for leaf in leaves(schema):
        sources = [(leaf.flag, getattr(args, leaf.key, None))]
        if leaf.key in positionals:
            name = positionals[leaf.key]
            sources.append((name, getattr(args, _positional_dest(name), None) or None))  # [] for none
        for flag, value in sources:
            if value is None:
                continue
            if value is SET_NONE or (leaf.optional and value == NULL):
                value = None
            found.append((flag, leaf.key, list(value) if isinstance(value, tuple | list) else value))
    return found
