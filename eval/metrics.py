"""Lifelong-learning metrics over a success matrix: FWT, NBT and AUC (paper Sec. 4, as LOTUS computes them).

``r[i][j]`` is the success rate on lifelong task ``j`` after stage ``i`` (0-indexed here, 1-indexed in the paper).
With one new task per stage (LIBERO-OBJECT, LIBERO-GOAL) ``r`` is M x M and, writing ``m`` for the paper's index:

- ``FWT = mean_m r[m][m]``
- ``NBT_m = mean_{q>m} (r[m][m] - r[q][m])``, ``NBT = mean_{m<M} NBT_m``
- ``AUC_m = (r[m][m] + sum_{q>m} r[q][m]) / (M - m + 1)``, ``AUC = mean_m AUC_m``

Entries above the diagonal (tasks not learned yet) are ignored and may be ``None``.

Stages with several new tasks (LIBERO-50: 5 stages of 5) are handled by ``stage_of_task``: task ``j`` is learned
at stage ``s(j)``, its "diagonal" entry is ``r[s(j)][j]`` and the sums run over later stages ``q > s(j)``; the
per-task values are then averaged over tasks. With one task per stage this is exactly the paper's formula, and
with equal-sized stages it equals averaging per stage first.

NBT is undefined when no task has a later stage (M = 1): it is NaN in the Python API and ``null`` in JSON.
Units are the input's: fractions in, fractions out; percentages in, percentages out.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from featurestore.errors import InputError


class MatrixError(InputError):
    """A success matrix that is malformed (shape, missing key, non-numeric or missing required entry)."""


@dataclasses.dataclass(frozen=True)
class LifelongMetrics:
    """FWT, NBT, AUC (NBT may be NaN when undefined) and the per-task values they average."""

    fwt: float
    nbt: float
    auc: float
    fwt_per_task: tuple[float, ...]
    nbt_per_task: tuple[float | None, ...]
    auc_per_task: tuple[float, ...]

    def summary(self) -> dict[str, float | None]:
        """``{"fwt", "nbt", "auc"}`` with NaN as ``None`` (JSON ``null``)."""
        return {k: _nan_to_none(getattr(self, k)) for k in ("fwt", "nbt", "auc")}


def _nan_to_none(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def compute_metrics(
    r: Sequence[Sequence[float | None]] | np.ndarray,
    stage_of_task: Sequence[int] | None = None,
    where: str = "success matrix",
) -> LifelongMetrics:
    """FWT, NBT and AUC of success matrix ``r`` [stages x tasks].

    ``stage_of_task[j]`` is the 0-based stage at which task ``j`` is learned; by default task ``j`` is learned at
    stage ``j`` and ``r`` must be square. Raises ``MatrixError`` naming ``where`` on malformed input.
    """
    rows = _as_rows(r, where)
    n_stages, n_tasks = len(rows), len(rows[0])
    if stage_of_task is None:
        if n_stages != n_tasks:
            raise MatrixError(
                f"{where}: r is {n_stages}x{n_tasks}, expected square (one new task per stage) "
                "or a 'stages' list saying which tasks each stage learns"
            )
        stage_of_task = list(range(n_tasks))
    stage_of_task = list(stage_of_task)
    if len(stage_of_task) != n_tasks:
        raise MatrixError(f"{where}: {len(stage_of_task)} task stages given for {n_tasks} columns of r")
    for j, s in enumerate(stage_of_task):
        if not isinstance(s, int | np.integer) or not 0 <= s < n_stages:
            raise MatrixError(f"{where}: task {j} is assigned to stage {s!r}, outside 0..{n_stages - 1}")

    fwt_t, nbt_t, auc_t = [], [], []
    for j, s in enumerate(stage_of_task):
        column = [_entry(rows, q, j, where) for q in range(s, n_stages)]
        own, later = column[0], column[1:]
        fwt_t.append(own)
        nbt_t.append(float(np.mean([own - x for x in later])) if later else None)
        auc_t.append(float(np.mean(column)))
    defined = [x for x in nbt_t if x is not None]
    return LifelongMetrics(
        fwt=float(np.mean(fwt_t)),
        nbt=float(np.mean(defined)) if defined else math.nan,
        auc=float(np.mean(auc_t)),
        fwt_per_task=tuple(fwt_t),
        nbt_per_task=tuple(nbt_t),
        auc_per_task=tuple(auc_t),
    )


def _as_rows(r: Any, where: str) -> list[list[Any]]:
    if isinstance(r, np.ndarray):
        r = r.tolist()
    if not isinstance(r, list | tuple) or not r:
        raise MatrixError(f"{where}: 'r' must be a non-empty list of rows")
    rows = []
    for i, row in enumerate(r):
        if not isinstance(row, list | tuple):
            raise MatrixError(f"{where}: row {i} of 'r' is {type(row).__name__}, expected a list")
        rows.append(list(row))
    widths = {len(row) for row in rows}
    if len(widths) != 1 or 0 in widths:
        raise MatrixError(
            f"{where}: rows of 'r' have lengths {[len(row) for row in rows]}, expected equal, > 0"
        )
    return rows


def _entry(rows: list[list[Any]], i: int, j: int, where: str) -> float:
    value = rows[i][j]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MatrixError(f"{where}: r[{i}][{j}] = {value!r} is needed and must be a number")
    if not math.isfinite(value):
        raise MatrixError(f"{where}: r[{i}][{j}] = {value!r} is needed and must be finite")
    return float(value)


def stage_of_task_from_stages(stages: Sequence[Sequence[int]], n_tasks: int, where: str) -> list[int]:
    """Turn ``stages`` (stage -> list of task column indices) into ``stage_of_task``; every task exactly once."""
    owner: dict[int, int] = {}
    for s, tasks in enumerate(stages):
        if not isinstance(tasks, list | tuple):
            raise MatrixError(f"{where}: 'stages'[{s}] must be a list of task column indices")
        for j in tasks:
            if not isinstance(j, int) or not 0 <= j < n_tasks or j in owner:
                raise MatrixError(f"{where}: 'stages'[{s}] has bad or repeated task index {j!r}")
            owner[j] = s
    if len(owner) != n_tasks:
        missing = sorted(set(range(n_tasks)) - set(owner))
        raise MatrixError(f"{where}: 'stages' leaves task columns {missing} without a stage")
    return [owner[j] for j in range(n_tasks)]


def load_matrix(path: str | Path) -> tuple[list[list[Any]], list[int] | None, dict[str, Any]]:
    """Read a success-matrix JSON ``{"r": [[...]], "tasks"?: [...], "stages"?: [[...]]}`` of rates in [0, 1].

    Returns (rows, stage_of_task or None, the whole document). Raises ``MatrixError`` naming the file.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise MatrixError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise MatrixError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(doc, dict) or "r" not in doc:
        raise MatrixError(f"{path}: missing key 'r' (expected {{\"r\": [[...], ...]}})")
    rows = _as_rows(doc["r"], str(path))
    for i, row in enumerate(rows):  # a success-matrix file holds rates
        for j, value in enumerate(row):
            if isinstance(value, int | float) and not isinstance(value, bool) and not 0.0 <= value <= 1.0:
                raise MatrixError(f"{path}: r[{i}][{j}] = {value!r} is not a success rate in [0, 1]")
    stage_of_task = None
    if doc.get("stages") is not None:
        stage_of_task = stage_of_task_from_stages(doc["stages"], len(rows[0]), str(path))
    tasks = doc.get("tasks")
    if tasks is not None and (not isinstance(tasks, list) or len(tasks) != len(rows[0])):
        raise MatrixError(f"{path}: 'tasks' must list one name per column of 'r' ({len(rows[0])})")
    return rows, stage_of_task, doc


def metrics_of_file(path: str | Path) -> LifelongMetrics:
    """``compute_metrics`` of a success-matrix JSON file."""
    rows, stage_of_task, _ = load_matrix(path)
    return compute_metrics(rows, stage_of_task, where=str(path))


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and population std (ddof=0, as numpy) of the defined (non-NaN) values; NaN if none."""
    defined = [v for v in values if v is not None and not math.isnan(v)]
    if not defined:
        return math.nan, math.nan
    return float(np.mean(defined)), float(np.std(defined))
