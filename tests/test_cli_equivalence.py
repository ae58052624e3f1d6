"""The same command line resolves to the same config tree as before the CLI was generated from the schema:
every command line of ``tests.resolved_trees`` against the trees recorded then (`pipeline run`'s planned stages
included)."""

import json
from pathlib import Path

import pytest
from resolved_trees import COMMAND_LINES, fixed_machine, resolved

BEFORE = json.loads((Path(__file__).parent / "data" / "resolved_trees_before.json").read_text())


@pytest.mark.parametrize("argv", COMMAND_LINES, ids=" ".join)
def test_a_command_line_resolves_to_the_tree_it_resolved_to_before(argv) -> None:
    fixed_machine()
    assert resolved(argv) == BEFORE[" ".join(argv)]
