"""Process set-up for the simulator, done once before robosuite or MuJoCo is imported."""

from __future__ import annotations

import functools
import logging
import os
import sys

log = logging.getLogger(__name__)

#: Headless rendering: MuJoCo through EGL, and PyOpenGL on the same platform; llvmpipe (Mesa's CPU rasteriser,
#: what EGL gives without a GPU) rasterising in the calling thread, since its worker threads cost more than they
#: save with one env process per core (same frames; bench/results/eval.md); a GPU's driver ignores it. An
#: explicit environment wins.
HEADLESS_GL = {"MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl", "LP_NUM_THREADS": "0"}


@functools.cache
def prepare_simulator() -> None:
    """Default the GL environment to headless EGL and apply robosuite's numpy-2 fixes (``sim.compat``).

    robosuite reads ``MUJOCO_GL`` when it is first imported, so a process must call this before anything
    imports robosuite; a process that already has without a ``MUJOCO_GL`` is told so."""
    missing = [key for key in HEADLESS_GL if key not in os.environ]
    if "robosuite" in sys.modules and "MUJOCO_GL" in missing:
        raise RuntimeError(
            "robosuite was imported before sim.runtime.prepare_simulator() and without MUJOCO_GL set; "
            "call prepare_simulator() first, or set MUJOCO_GL (egl for headless rendering)"
        )
    for key in missing:
        os.environ[key] = HEADLESS_GL[key]
    from sim.compat import apply_numpy2_compat

    apply_numpy2_compat()
    log.debug("simulator prepared: %s", {key: os.environ[key] for key in HEADLESS_GL})
