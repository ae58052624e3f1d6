"""The registry of lifelong algorithms: ``@register`` adds a class under its ``name``; ``--algo`` chooses one.
It also collects the settings the algorithms declare (``config_subtrees``), from which ``train.lifelong.config``
builds the lifelong config."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from featurestore.errors import InputError
from train.lifelong.algorithms.base import LifelongAlgorithm

ALGORITHMS: dict[str, type[LifelongAlgorithm]] = {}
#: True once ``config_subtrees`` has been read (the lifelong config is built from it): an algorithm with settings
#: registered later would have no subtree, so it is refused.
_sealed = False


@dataclass(frozen=True)
class ConfigSubtree:
    """One ``lifelong.<key>`` subtree: its settings' dataclass, the algorithms that declare it (its runs record
    it) and whether every run records it (``LifelongAlgorithm.config_in_every_run``)."""

    key: str
    config_type: type
    algorithms: frozenset[str]
    in_every_run: bool
    aliases: dict[str, str]  # flag -> key within the subtree


def register(cls: type[LifelongAlgorithm]) -> type[LifelongAlgorithm]:
    """Class decorator: make ``cls`` an ``--algo`` choice, checking what its class attributes promise."""
    if cls.trains_front and cls.replay_source not in (None, "front"):
        raise TypeError(f"{cls.name}: a trainable-front algorithm reads every window through the front")
    if cls.extra_loss is not LifelongAlgorithm.extra_loss and not cls.loss_terms:
        raise TypeError(f"{cls.name}: an algorithm with an extra loss names its terms (loss_terms)")
    if cls.name in ALGORITHMS and ALGORITHMS[cls.name] is not cls:
        raise TypeError(f"{cls.name}: already registered by {ALGORITHMS[cls.name].__module__}")
    if cls.config_type is not None:
        _check_settings(cls)
    elif cls.config_aliases:
        raise TypeError(f"{cls.name}: config_aliases without a config_type")
    ALGORITHMS[cls.name] = cls
    return cls


def _check_settings(cls: type[LifelongAlgorithm]) -> None:
    """``cls``'s settings are a frozen dataclass, registered before the lifelong config was built, under a key
    no other algorithm declares differently."""
    config_type, key = cls.config_type, subtree_key(cls)
    params = getattr(config_type, "__dataclass_params__", None)
    if params is None or not params.frozen:
        raise TypeError(f"{cls.name}: config_type must be a frozen dataclass, got {config_type!r}")
    if not key.isidentifier():
        raise TypeError(f"{cls.name}: config key {key!r} is not an identifier")
    for other in ALGORITHMS.values():
        if other.config_type is not None and subtree_key(other) == key:
            same = other.config_type is config_type and other.config_in_every_run == cls.config_in_every_run
            if not same:
                raise TypeError(f"{cls.name}: lifelong.{key} is already {other.name}'s, declared differently")
    if _sealed:
        raise TypeError(
            f"{cls.name}: registered after train.lifelong.config built the lifelong config, so "
            f"lifelong.{key} has no subtree; put its module in train/lifelong/algorithms/"
        )


def subtree_key(cls: type[LifelongAlgorithm]) -> str:
    """The key of ``cls``'s settings in the lifelong config: ``config_key``, else its name."""
    return cls.config_key or cls.name


def config_subtrees() -> list[ConfigSubtree]:
    """The settings subtrees the registered algorithms declare, by key; the registry is sealed from here on."""
    global _sealed
    _sealed = True
    found: dict[str, list[type[LifelongAlgorithm]]] = {}
    for cls in ALGORITHMS.values():
        if cls.config_type is not None:
            found.setdefault(subtree_key(cls), []).append(cls)
    subtrees: list[ConfigSubtree] = []
    for key in sorted(found):
        first = found[key][0]
        assert first.config_type is not None
        aliases = {flag: k for cls in found[key] for flag, k in cls.config_aliases.items()}
        names = {f.name for f in dataclasses.fields(first.config_type)}
        if unknown := sorted(set(aliases.values()) - names):
            raise TypeError(
                f"lifelong.{key}: config_aliases name keys not in {first.config_type.__name__}: {unknown}"
            )
        if taken := sorted(set(aliases) & set().union(*(s.aliases for s in subtrees))):
            raise TypeError(f"lifelong.{key}: config_aliases {taken} are another subtree's")
        subtrees.append(
            ConfigSubtree(
                key,
                first.config_type,
                frozenset(c.name for c in found[key]),
                first.config_in_every_run,
                aliases,
            )
        )
    return subtrees


def get_algorithm(name: str) -> LifelongAlgorithm:
    """A fresh instance of the algorithm registered as ``name`` (``InputError`` naming the choices)."""
    if name not in ALGORITHMS:
        raise InputError(f"--algo: unknown algorithm {name!r}; choose one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[name]()


def algorithm_names() -> list[str]:
    """The registered algorithms, sorted, for help texts and choices."""
    return sorted(ALGORITHMS)


def table_order() -> list[str]:
    """The registered algorithms in the reports' row order: by ``table_position`` (the paper's Table 1 methods,
    the other prior methods, the multitask reference, the frozen-front ablations), then by name."""
    return sorted(ALGORITHMS, key=lambda name: (ALGORITHMS[name].table_position, name))


def loss_label(algo: str, term: str) -> str:
    """What reports call ``algo``'s extra loss term ``term`` (its ``loss_terms`` label); the term's own name for
    an algorithm not registered here (a run made with a plugin this installation lacks)."""
    cls = ALGORITHMS.get(algo)
    return term if cls is None else cls.loss_terms.get(term, term)
