"""The import rule of docs/ARCHITECTURE.md: each package imports only the packages below it, and the
simulation layer has no import-time side effects."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: Bottom to top: a package may import those before it in this list, never those after.
LAYERS = ("featurestore", "train", "sim", "eval", "pipeline")


def _imported_packages(path: Path) -> set[str]:
    """Project packages ``path`` imports anywhere (module level or inside functions)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
        elif isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
    return found & set(LAYERS)


def test_no_package_imports_a_layer_above_it():
    upward = []
    for rank, package in enumerate(LAYERS):
        allowed = set(LAYERS[: rank + 1])
        for path in sorted((ROOT / package).rglob("*.py")):
            for imported in sorted(_imported_packages(path) - allowed):
                upward.append(f"{path.relative_to(ROOT)} imports {imported}")
    assert upward == []


def test_importing_the_simulation_layer_starts_nothing():
    code = (
        "import os, sys\n"
        "import sim.compat, sim.envs, sim.experts, sim.experts.actor, sim.render_lod, sim.runtime\n"
        "assert 'robosuite' not in sys.modules and 'mujoco' not in sys.modules, 'simulator imported'\n"
        "assert 'MUJOCO_GL' not in os.environ and 'PYOPENGL_PLATFORM' not in os.environ, 'environment changed'\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
