"""Lifelong protocols: which tasks are pretrained on (base) and which arrive stage by stage.

Tasks are named ``(suite, index)`` against the installed LIBERO package's default task order and resolved to
names there, so a reordered package is caught by name checks rather than silently trained on the wrong tasks.
LIBERO-OBJECT / LIBERO-GOAL (LOTUS, the paper): tasks 0-5 are base, 6, 7, 8, 9 arrive one per stage.
LIBERO-50 (LOTUS's kitchen protocol): indices into LIBERO-100 = libero_90 ++ libero_10 (index 90 + i is
libero_10 task i); all 50 are the KITCHEN scenes; 25 base tasks then 5 stages of 5.
Demonstrations per task (all three, the paper Sec. 4 and Supp. 1.1): every demo of a base task (the official
files hold 50), the first 10 of a lifelong task.
"""

from __future__ import annotations

import contextlib
import functools
import io
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any

from featurestore.errors import InputError


@dataclass(frozen=True)
class TaskRef:
    """One LIBERO task: its suite and index in that suite's default order."""

    suite: str
    index: int


@dataclass(frozen=True)
class DemoCounts:
    """Demonstrations used per task of each split: the first N of its file in demo-key order (None: all).

    The selection is a prefix so that it is deterministic and recorded by the demo keys the store holds.
    """

    base: int | None = None  # demos per base task, the first N of each file, or 'all' (default: all)
    lifelong: int | None = 10  # demos per lifelong task, the first N of each file, or 'all' (default: 10)

    def __post_init__(self) -> None:
        for split in ("base", "lifelong"):
            n = getattr(self, split)
            if n is not None and n < 1:
                raise InputError(f"--demos-{split} must be >= 1 (or 'all'), got {n}")

    def of(self, split: str) -> int | None:
        """The count for ``split`` ("base" or "lifelong")."""
        return getattr(self, split)


@dataclass(frozen=True)
class Protocol:
    """Base tasks for pretraining and the lifelong stages, in order, and the demonstrations used per task."""

    name: str
    base: tuple[TaskRef, ...]
    stages: tuple[tuple[TaskRef, ...], ...]
    demos: DemoCounts = DemoCounts()

    @property
    def lifelong(self) -> tuple[TaskRef, ...]:
        """All lifelong tasks in the order they arrive (the columns of the success matrix)."""
        return tuple(t for stage in self.stages for t in stage)

    @property
    def suites(self) -> tuple[str, ...]:
        return tuple(sorted({t.suite for t in self.base + self.lifelong}))

    def restricted(self, keep: Collection[TaskRef]) -> Protocol:
        """This protocol on the tasks in ``keep`` only: the other base tasks go, and the other lifelong tasks
        with the stages they leave empty. InputError when no base task or no stage is left."""
        base = tuple(t for t in self.base if t in keep)
        stages = tuple(s for s in (tuple(t for t in stage if t in keep) for stage in self.stages) if s)
        if not base or not stages:
            part = "base task" if not base else "lifelong task"
            raise InputError(f"protocol {self.name}: no {part} left among the {len(keep)} task(s) kept")
        return Protocol(self.name, base, stages, self.demos)

    def restricted_by_name(self, names: Collection[str]) -> Protocol:
        """``restricted`` to the tasks named (LIBERO names); an unknown name is an InputError listing them."""
        refs = {task_name(ref): ref for ref in self.base + self.lifelong}
        unknown = sorted(set(names) - set(refs))
        if unknown:
            raise InputError(f"--tasks: {unknown} are not tasks of {self.name}; its tasks are {sorted(refs)}")
        return self.restricted({refs[n] for n in names})


def _libero100(index: int) -> TaskRef:
    return TaskRef("libero_90", index) if index < 90 else TaskRef("libero_10", index - 90)


def _ten_task_protocol(suite: str) -> Protocol:
    return Protocol(
        name=suite,
        base=tuple(TaskRef(suite, i) for i in range(6)),
        stages=tuple((TaskRef(suite, i),) for i in range(6, 10)),
    )


_LIBERO50_BASE = [
    0,
    1,
    2,
    6,
    7,
    11,
    12,
    13,
    18,
    19,
    20,
    22,
    23,
    24,
    28,
    29,
    30,
    33,
    35,
    36,
    38,
    40,
    41,
    92,
    93,
]
_LIBERO50_STAGES = [
    [3, 4, 5, 8, 9],
    [10, 14, 15, 16, 17],
    [21, 25, 26, 27, 31],
    [32, 34, 37, 39, 42],
    [43, 44, 45, 98, 99],
]

PROTOCOLS: dict[str, Protocol] = {
    "libero_object": _ten_task_protocol("libero_object"),
    "libero_goal": _ten_task_protocol("libero_goal"),
    "libero_50": Protocol(
        name="libero_50",
        base=tuple(_libero100(i) for i in _LIBERO50_BASE),
        stages=tuple(tuple(_libero100(i) for i in stage) for stage in _LIBERO50_STAGES),
    ),
}


def get_protocol(name: str) -> Protocol:
    """The protocol for ``--suite NAME``; an unknown name is an InputError listing the choices."""
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise InputError(f"--suite: unknown protocol {name!r}; choose one of {sorted(PROTOCOLS)}") from None


def lifelong_indices(suite: str) -> frozenset[int]:
    """Indices of the LIBERO suite's tasks that arrive in a protocol's lifelong stages (LIBERO-OBJECT and
    LIBERO-GOAL: 6-9)."""
    return frozenset(t.index for p in PROTOCOLS.values() for t in p.lifelong if t.suite == suite)


def task_name(ref: TaskRef) -> str:
    """The installed LIBERO package's name for ``ref`` (imports LIBERO lazily)."""
    return libero_benchmark(ref.suite).get_task_names()[ref.index]


@functools.cache
def libero_benchmark(suite: str) -> Any:
    """The installed LIBERO package's benchmark for ``suite`` in its default task order, built once per
    process with the task-order line the package prints on stdout silenced."""
    from libero.libero import benchmark

    with contextlib.redirect_stdout(io.StringIO()):
        return benchmark.get_benchmark_dict()[suite](task_order_index=0)
