"""Work-arounds for robosuite 1.4 under numpy 2, applied by ``sim.runtime.prepare_simulator()``.

robosuite 1.4's ``transform_utils`` calls ``np.array(x, dtype=..., copy=False)``. Under numpy 2 ``copy=False``
means "never copy" and raises ``ValueError`` whenever a copy is needed (a float64 matrix cast to float32, a list
turned into an array). The affected functions are wrapped so that their input already has the exact dtype and
type they ask for; then ``copy=False`` needs no copy and the original code runs unchanged.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

_PATCHED_ATTR = "_mlr_ifa_numpy2_compat"


def _mark(fn: Callable[..., Any]) -> Callable[..., Any]:
    setattr(fn, _PATCHED_ATTR, True)
    return fn


def _wrap_mat2euler(orig: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(orig)
    def mat2euler(rmat: Any, axes: str = "sxyz") -> np.ndarray:
        return orig(np.asarray(rmat, dtype=np.float32), axes)

    return _mark(mat2euler)


def _wrap_rotation_matrix(orig: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(orig)
    def rotation_matrix(angle: float, direction: Any, point: Any = None) -> np.ndarray:
        if point is not None:
            point = np.asarray(point, dtype=np.float32)
        return orig(angle, direction, point)

    return _mark(rotation_matrix)


def _wrap_unit_vector(orig: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(orig)
    def unit_vector(data: Any, axis: int | None = None, out: np.ndarray | None = None) -> Any:
        if out is not None and out is not data:
            data = np.asarray(data)
        return orig(data, axis=axis, out=out)

    return _mark(unit_vector)


_WRAPPERS = {
    "mat2euler": _wrap_mat2euler,
    "rotation_matrix": _wrap_rotation_matrix,
    "unit_vector": _wrap_unit_vector,
}


def apply_numpy2_compat() -> list[str]:
    """Patch robosuite's ``transform_utils`` in place (idempotent); return the names patched this call."""
    if int(np.__version__.split(".")[0]) < 2:
        return []
    import robosuite.utils.transform_utils as T

    patched = []
    for name, wrap in _WRAPPERS.items():
        fn = getattr(T, name)
        if getattr(fn, _PATCHED_ATTR, False):
            continue
        setattr(T, name, wrap(fn))
        patched.append(name)
    if patched:
        log.debug("numpy-2 compat: patched robosuite.utils.transform_utils.%s", ", ".join(patched))
    return patched
