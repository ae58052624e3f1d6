"""A lifelong run directory as the trainer wrote it in format 2 before it recorded what trains, made from a
current one, for the tests of `pipeline migrate`: ``schema_version`` 2, and no ``trainable``, ``parameters`` or
``input_store`` in run.json, nor ``trainable`` and ``parameters`` in the stage summaries (json and checkpoint
header); ``algo`` gives the run the name its algorithm had then (``sequential`` for today's
``sequential_frozen``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from train.weights import load_weights, save_weights


def summary_v2(summary: dict[str, Any]) -> dict[str, Any]:
    return {**{k: v for k, v in summary.items() if k not in ("trainable", "parameters")}, "schema_version": 2}


def rewrite_as_v2(run: Path, algo: str | None = None) -> None:
    """Rewrite the run directory ``run`` in format 2 without the records of what trains, in place."""
    meta = json.loads((run / "run.json").read_text())
    meta = {k: v for k, v in meta.items() if k not in ("trainable", "parameters", "input_store")}
    renamed = {"algo": algo} if algo else {}
    meta = {**meta, **renamed, "config": {**meta["config"], **renamed}, "schema_version": 2}
    _write_json(run / "run.json", meta)
    for path in sorted((run / "stages").glob("stage_*.json")):
        _write_json(path, summary_v2(json.loads(path.read_text())))
    for path in sorted((run / "stages").glob("stage_*.safetensors")):
        tensors, header = load_weights(path)
        header = {
            **header,
            "config": {**header["config"], **renamed},
            "summary": summary_v2(header["summary"]),
        }
        save_weights(path, tensors, header, readable_copy=False)


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
