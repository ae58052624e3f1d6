"""Shared fixtures. ``tiny_demo_dir``: one small real LIBERO demo file, generated once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread() -> None:
    """Tests use one torch thread: on this 2-core VM two threads were up to 16x slower at small batch sizes,
    and sim tests run renderer threads beside torch."""
    import torch

    torch.set_num_threads(1)


# The slowest modules (several minutes each) are collected first: with --no-loadscope-reorder (pyproject.toml)
# pytest-xdist's loadfile scheduling hands out modules in collection order. Its default order, most tests per
# module first, started these one- and two-test modules last, and one of them ran alone at the end of the suite.
SLOWEST_MODULES = ("test_run_e2e.py", "test_run_e2e_goal.py")


# Fixtures that start MuJoCo: a test using one (directly or through another fixture) is a `sim` test, so that
# `-m "not sim"` never starts the simulator, whether or not its module is marked.
SIM_FIXTURES = ("tiny_demo_dir",)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    items.sort(key=lambda item: item.path.name not in SLOWEST_MODULES)  # stable: each module keeps its order
    for item in items:
        if any(name in getattr(item, "fixturenames", ()) for name in SIM_FIXTURES):
            item.add_marker(pytest.mark.sim)


TINY_SUITE = "libero_object"
TINY_TASK = 0
TINY_DEMOS = 2


@pytest.fixture(scope="session")
def tiny_demo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A data dir holding ``libero_object/<task 0 name>_demo.hdf5`` with 2 scripted-expert demos (128x128
    cameras, LIBERO's layout), made by ``pipeline.demos.generate`` in this process (~1 min)."""
    from pipeline.demos.generate import DemoGenConfig, generate_demos

    out = tmp_path_factory.mktemp("tiny_demos")
    summary = generate_demos(
        DemoGenConfig(
            suite=TINY_SUITE, tasks=(TINY_TASK,), out=str(out), per_task=TINY_DEMOS, workers=1, seed=0
        )
    )
    status = next(iter(summary["tasks"].values()))["status"]
    assert status == "done", f"tiny demo generation failed: {summary}"
    return out


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained ``tiny``-preset policy saved as a checkpoint (torch seed 0): an encoder for small stores."""
    import torch

    from train.checkpoint import save_checkpoint
    from train.config import PRESETS
    from train.policy import Policy

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, Policy(PRESETS["tiny"]), PRESETS["tiny"], {"seed": 0})
    return path
