"""The versioned artefacts at or below a path, found by what they hold, and their upgrade (`pipeline migrate`).

Four kinds carry a schema version, each with its own upgrade: a lifelong run directory (it holds ``run.json``;
``train.lifelong.migrate``), a feature store (a zarr group whose root attributes have a ``schema_version``;
``pipeline.store_migrate``), a policy checkpoint (``X.pt`` / ``X.safetensors`` in the ``mlr-ifa-policy``
format, its two forms one artefact; ``train.checkpoint_migrate``) and a `pipeline run` output (it holds
``progress.json``; ``pipeline.run_progress``). Below a directory, every one of them is found without walking
into a run directory or a store (a run's stage checkpoints are its own), and walking on into a `pipeline run`
output (its stages' artefacts are below it); run directories come last, since upgrading one can read its
pretrained checkpoint.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from featurestore.errors import InputError
from pipeline.run_layout import PROGRESS_FILE, RunLayout

RUN_DIR, STORE, CHECKPOINT = "lifelong run directory", "feature store", "policy checkpoint"
RUN_OUTPUT = "`pipeline run` output"
#: File suffixes of a policy checkpoint's two forms.
CHECKPOINT_SUFFIXES = (".pt", ".safetensors")


@dataclass(frozen=True)
class Artefact:
    """A versioned artefact: its kind and where it is (a checkpoint by either of its files)."""

    kind: str
    path: Path

    def migrate(self) -> str:
        """Upgrade it in place; what was done, in a few words."""
        if self.kind == RUN_DIR:
            from train.lifelong.migrate import migrate_run_dir

            changed = migrate_run_dir(self.path)
            return f"upgraded ({len(changed)} files)" if changed else "already current"
        if self.kind == STORE:
            from pipeline.store_migrate import migrate_encoded_store

            upgrade = migrate_encoded_store(self.path)
            return f"upgraded ({upgrade.describe()})" if upgrade else "already current"
        if self.kind == RUN_OUTPUT:
            from pipeline.run_progress import migrate_progress

            return f"upgraded ({PROGRESS_FILE})" if migrate_progress(self.path) else "already current"
        from train.checkpoint_migrate import migrate_checkpoint

        written = migrate_checkpoint(self.path)
        return f"upgraded ({len(written)} files)" if written else "already current"


def artefact_at(path: Path) -> Artefact | None:
    """The artefact ``path`` is (a run directory, a store, either file of a checkpoint), else None."""
    if path.is_dir():
        if (path / "run.json").is_file():
            return Artefact(RUN_DIR, path)
        if RunLayout(path).progress.is_file():
            return Artefact(RUN_OUTPUT, path)
        return Artefact(STORE, path) if _is_store(path) else None
    if path.suffix in CHECKPOINT_SUFFIXES and path.is_file() and _is_checkpoint(path):
        return Artefact(CHECKPOINT, path)
    return None


def artefacts_below(root: str | os.PathLike) -> list[Artefact]:
    """``root`` when it is an artefact (and a `pipeline run` output's artefacts with it), else every artefact
    below it, in sorted order, run directories last; ``InputError`` when there is none."""
    root = Path(root)
    if not root.exists():
        raise InputError(f"{root}: no such file or directory")
    own = artefact_at(root)
    found = [] if own is None else [own]
    if root.is_dir() and (own is None or own.kind == RUN_OUTPUT):
        found += _walk(root)
    found.sort(key=lambda artefact: artefact.kind == RUN_DIR)
    if not found:
        raise InputError(
            f"{root}: no {RUN_DIR} (run.json), {STORE} (zarr), {CHECKPOINT} (.pt / .safetensors) or "
            f"{RUN_OUTPUT} ({PROGRESS_FILE}) in it or below it"
        )
    return found


def _walk(root: Path) -> Iterator[Artefact]:
    for parent, dirs, files in os.walk(root):
        dirs.sort()
        kept = []
        for name in dirs:
            artefact = artefact_at(Path(parent) / name)
            if artefact is not None:
                yield artefact
            if artefact is None or artefact.kind == RUN_OUTPUT:
                kept.append(name)
        dirs[:] = [d for d in kept if not (Path(parent) / d / "zarr.json").is_file()]  # another zarr group
        stems = sorted({Path(f).stem for f in files if Path(f).suffix in CHECKPOINT_SUFFIXES})
        for stem in stems:
            first = next(
                Path(parent) / f"{stem}{s}" for s in CHECKPOINT_SUFFIXES[::-1] if f"{stem}{s}" in files
            )
            if _is_checkpoint(first):
                yield Artefact(CHECKPOINT, first)


def _is_store(path: Path) -> bool:
    """A zarr group whose root attributes carry a ``schema_version`` (every feature store's do)."""
    try:
        meta = json.loads((path / "zarr.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return meta.get("node_type") == "group" and "schema_version" in meta.get("attributes", {})


def _is_checkpoint(path: Path) -> bool:
    """A file in the policy-checkpoint format (of any version)."""
    from train.checkpoint import read_any_version

    try:
        read_any_version(path)
    except InputError:
        return False
    return True
