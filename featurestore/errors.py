"""Errors raised for bad input, and OSErrors re-raised naming the path a user gave; the CLI prints both as one
line without a traceback (``pipeline.cli.run_command``)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path


class InputError(ValueError):
    """Bad input: the message names the file, key or option at fault."""


def require(ok: bool, option: str, rule: str, value: object) -> None:
    """``InputError("OPTION must be RULE, got VALUE")`` unless ``ok``: the range checks of the typed configs,
    which name the command-line option a user sets (``--episodes``), so the CLI can print them as they are."""
    if not ok:
        raise InputError(f"{option} must be {rule}, got {value!r}")


def version_refusal(label: str, path: object, kind: str, version: object, current: int) -> str | None:
    """Why an artefact whose recorded ``kind`` (e.g. "schema version") is ``version`` cannot be read by code that
    reads ``current``, the message starting with ``label``: an older one is upgraded by `pipeline migrate PATH`,
    a newer one was made by newer code; None when it is ``current``. One wording for stores, checkpoints and
    run directories."""
    if version == current:
        return None
    if not isinstance(version, int):
        return f"{label}: {kind} {version!r} is not one this code knows"
    if version < current:
        return (
            f"{label}: {kind} {version}, this code reads version {current}; upgrade it in place with "
            f"`pipeline migrate {path}`"
        )
    return (
        f"{label}: {kind} {version}, newer than this code's {current}: made by a newer version of this code; "
        "use that version"
    )


def file_in_the_way(path: Path) -> Path | None:
    """``path`` or the first of its parents that exists, if that is not a directory (nothing can be made there)."""
    for p in (path, *path.parents):
        if p.exists():
            return None if p.is_dir() else p
    return None


@contextlib.contextmanager
def naming(
    path: object, doing: str | None = None, only: Callable[[OSError], bool] | None = None
) -> Iterator[None]:
    """Re-raise an ``OSError`` of the block (same kind: ``OSError(errno, ...)`` picks the subclass) naming
    ``path`` instead of the file the system call failed on: the store, checkpoint or output file a user named,
    not a chunk or a temporary file inside or beside it; ``doing`` (``"writing episode 3 ..."``) is added to the
    reason. The CLI prints it as ``error: PATH: REASON; what to do`` (exit 1). An error without an errno, one
    already naming ``path`` (a nested write) or one ``only`` rejects propagates unchanged."""
    try:
        yield
    except OSError as err:
        if err.errno is None or err.filename == str(path) or (only is not None and not only(err)):
            raise
        reason = err.strerror or str(err)
        raise OSError(err.errno, f"{reason} ({doing})" if doing else reason, str(path)) from err


class StoreError(InputError):
    """The store at a URL is missing, malformed, or incompatible with the request."""


class FingerprintMismatch(StoreError):
    """Latents from another encoder would be mixed into the store."""


class StoreDamaged(StoreError):
    """Stored data or metadata is not what the store wrote (a chunk that does not decode, a missing shard, data
    that differs from its checksum, an edited attribute); the message names the store and the array."""
