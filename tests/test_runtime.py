"""sim.runtime: the GL environment defaults, and llvmpipe's frames not depending on its thread count."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str, **env: str) -> str:
    clean = {
        k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "LP_NUM_THREADS")
    }
    clean["PYTHONPATH"] = os.pathsep.join([str(ROOT), clean.get("PYTHONPATH", "")])
    out = subprocess.run(
        [sys.executable, "-c", code], env={**clean, **env}, check=True, capture_output=True, text=True
    )
    return out.stdout.strip().splitlines()[-1]


def test_prepare_simulator_defaults_rasteriser_threads_and_keeps_an_explicit_value():
    code = "import os; from sim.runtime import prepare_simulator; prepare_simulator(); print(os.environ['LP_NUM_THREADS'])"
    assert _run(code) == "0"
    assert _run(code, LP_NUM_THREADS="3") == "3"


FRAMES = """
import hashlib, numpy as np
from sim.envs import EnvConfig, make_env
env = make_env("libero_object", 0, EnvConfig())
env.reset(0)
digest = hashlib.sha256()
rng = np.random.default_rng(0)
for _ in range(5):
    obs, _ = env.step(np.r_[rng.uniform(-0.5, 0.5, 6), -1.0])
    digest.update(obs["agentview_rgb"].tobytes() + obs["eye_in_hand_rgb"].tobytes())
print(digest.hexdigest())
"""


@pytest.mark.sim
def test_frames_do_not_depend_on_llvmpipe_threads():
    assert _run(FRAMES, LP_NUM_THREADS="0") == _run(FRAMES, LP_NUM_THREADS="2")
