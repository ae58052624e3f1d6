"""Labels for tables, plot axes and legends: suite titles, and what tells a set of LIBERO task names apart."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence

SUITE_TITLES = {"libero_object": "LIBERO-OBJECT", "libero_goal": "LIBERO-GOAL", "libero_50": "LIBERO-50"}


#: Column order of the tables (the paper's), then any other suite alphabetically.
SUITE_ORDER = ("libero_object", "libero_goal", "libero_50")


def ordered(values: set[str], order: tuple[str, ...]) -> list[str]:
    """``values`` in ``order``, then any others alphabetically."""
    return [v for v in order if v in values] + sorted(values - set(order))


def in_suite_order(suites: set[str]) -> list[str]:
    """``suites`` in the paper's column order (``SUITE_ORDER``), then any others alphabetically."""
    return ordered(suites, SUITE_ORDER)


def suite_title(suite: str) -> str:
    """The paper's name of a protocol (``libero_object`` -> ``LIBERO-OBJECT``); other names as given."""
    return SUITE_TITLES.get(suite, suite)


#: Words dropped from a label: they never distinguish one LIBERO task from another.
FILLER = frozenset({"the", "a", "an", "it"})


def short_task_names(names: Sequence[str]) -> list[str]:
    """``names`` without the words every one of them starts and ends with, and without filler words.

    LIBERO-OBJECT's ``pick_up_the_butter_and_place_it_in_the_basket`` among its siblings becomes ``butter``;
    LIBERO-GOAL's ``put_the_bowl_on_the_stove`` becomes ``put bowl on stove``. A single name loses only fillers.
    """
    words = [n.split("_") for n in names]
    if len(words) > 1:
        head = _common_length(words)
        words = [w[head:] for w in words]
        tail = _common_length([w[::-1] for w in words])
        if tail and all(len(w) > tail for w in words):
            words = [w[: len(w) - tail] for w in words]
    labels = [" ".join(x for x in w if x not in FILLER) or " ".join(w) for w in words]
    return [label or name for label, name in zip(labels, names, strict=True)]


def _common_length(words: Sequence[Sequence[str]]) -> int:
    """How many leading words all sequences share, leaving each at least one word."""
    n = 0
    shortest = min(len(w) for w in words)
    while n < shortest - 1 and all(w[n] == words[0][n] for w in words):
        n += 1
    return n


def wrapped(label: str, width: int = 14) -> str:
    """``label`` broken into lines of at most ``width`` characters (at spaces) for a tick label."""
    return "\n".join(textwrap.wrap(label, width)) or label


def distinct_colours(n: int) -> list[tuple[float, float, float, float]]:
    """``n`` qualitative colours, neighbours far apart: tab10 up to 10; beyond, tab20's dark shades first and
    then its light ones (tab20 in order pairs each colour with its own lighter shade)."""
    import matplotlib

    if n <= 10:
        return [matplotlib.colormaps["tab10"](k) for k in range(n)]
    tab20 = matplotlib.colormaps["tab20"]
    order = [*range(0, 20, 2), *range(1, 20, 2)]
    return [tab20(order[k % 20]) for k in range(n)]
