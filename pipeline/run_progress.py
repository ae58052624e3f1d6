"""`pipeline run`'s record of its finished stages, ``OUT/progress.json``, in a versioned format, and its upgrade.

Version 2 (``PROGRESS_VERSION``) is ``{"schema_version": 2, "stages": {NAME: RECORD}}``, each record the stage's
command, its config tree (``config``), its wall time and its start and end stamps. Version 1, without a
``schema_version``, was the mapping of stages itself, and a stage finished before the config tree existed was
recorded by its argv instead of its tree. A run reads only the current version; ``pipeline migrate OUT``
upgrades an older one (``migrate_progress``), resolving each argv to the tree it describes now, as the stage's
command would (a stage whose argv no longer resolves is dropped from the record: the next run runs it again).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from featurestore.errors import InputError, version_refusal
from featurestore.persist import to_dict, write_json_atomic
from pipeline.run_layout import RunLayout

PROGRESS_VERSION = 2


def read_progress(out: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """The finished stages ``OUT/progress.json`` records, by name (none without the file); a file of another
    version is refused, an older one naming ``pipeline migrate OUT``."""
    path = RunLayout(Path(out)).progress
    if not path.is_file():
        return {}
    record = json.loads(path.read_text())
    if why := version_refusal(str(path), out, "format version", _version(record), PROGRESS_VERSION):
        raise InputError(why)
    return record["stages"]


def write_progress(out: str | os.PathLike, stages: dict[str, dict[str, Any]]) -> None:
    """Record ``stages`` (name -> record) as ``OUT/progress.json``, atomically, in the current version."""
    write_json_atomic(RunLayout(Path(out)).progress, {"schema_version": PROGRESS_VERSION, "stages": stages})


def migrate_progress(out: str | os.PathLike) -> bool:
    """Upgrade ``OUT/progress.json`` in place to ``PROGRESS_VERSION``; False where it is current already."""
    path = RunLayout(Path(out)).progress
    record = json.loads(path.read_text())
    version = _version(record)
    if version == PROGRESS_VERSION:
        return False
    if not isinstance(version, int) or version > PROGRESS_VERSION:
        raise InputError(version_refusal(str(path), out, "format version", version, PROGRESS_VERSION))
    write_progress(out, _stages_v1_to_v2(record))
    return True


def _version(record: dict[str, Any]) -> Any:
    """The record's format version as written (version 1 wrote none)."""
    return record.get("schema_version", 1)


def _stages_v1_to_v2(stages: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Version 1's stages with each argv record given the config tree its argv resolves to; one that no longer
    resolves is left out (its stage runs again)."""
    from pipeline.cli import build_parser
    from pipeline.configs import STAGE_COMMANDS

    parser = build_parser()  # once for every stage (~40 ms each build)
    upgraded = {}
    for name, done in stages.items():
        if "config" in done:
            upgraded[name] = done
            continue
        argv = done.get("argv") or []
        if not argv or argv[0] not in STAGE_COMMANDS:
            continue
        try:
            tree = STAGE_COMMANDS[argv[0]].from_args(parser.parse_args(argv))
        except (InputError, SystemExit):
            continue
        kept = {key: value for key, value in done.items() if key != "argv"}
        upgraded[name] = {**kept, "command": argv[0], "config": to_dict(tree)}
    return upgraded
