"""Persistence helpers: atomic writes, content hashes, dataclass <-> JSON."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import re
import shutil
import tempfile
import types
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``final``; rename it onto ``final`` only if the block succeeds.

    Works for a file or a directory written at the yielded path. On error the temporary is removed,
    so ``final`` is either absent, its old self, or complete. An ``OSError`` about the temporary (disk full,
    no permission to create it, ...) is re-raised naming ``final`` (``featurestore.errors.naming``). Once
    ``final`` is in place, temporaries of earlier writes of it that a SIGKILL left behind are removed too (one
    writer per output: ``pipeline.output_lock``).
    """
    from featurestore.errors import naming

    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)  # fails naming the part of the path in the way
    with naming(final, "creating a temporary file beside it"):
        fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=f"{suffix}.tmp", dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    tmp.unlink()
    try:
        with naming(final, "writing it", only=lambda err: _about(err, tmp)):
            yield tmp
            if final.is_dir() and not final.is_symlink():
                shutil.rmtree(final)
            os.replace(tmp, final)
        _remove_stale_temporaries(final, suffix)
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp.exists():
            tmp.unlink()


def _remove_stale_temporaries(final: Path, suffix: str) -> None:
    """Remove ``atomic_path``'s temporaries of ``final`` (``.NAME.<8 random characters>SUFFIX.tmp``, as
    ``tempfile.mkstemp`` names them) that a killed write left beside it."""
    pattern = re.compile(rf"\.{re.escape(final.name)}\.[a-z0-9_]{{8}}{re.escape(suffix)}\.tmp")
    for entry in os.scandir(final.parent):
        if pattern.fullmatch(entry.name):
            stale = Path(entry.path)
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(stale, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    stale.unlink()


def _about(err: OSError, tmp: Path) -> bool:
    """``err`` concerns the temporary ``tmp`` (or a file inside it), or names no file (a failed write: zarr,
    pyarrow and torch's writers raise ENOSPC without one)."""
    names = [n for n in (err.filename, err.filename2) if n is not None]
    return not names or any(str(n) == str(tmp) or str(n).startswith(f"{tmp}{os.sep}") for n in names)


def write_lines_atomic(path: str | os.PathLike, lines: list[str]) -> None:
    """Write ``lines`` (a markdown report, say) to ``path`` atomically, newline-joined."""
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines))


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


#: Field metadata key: a predicate of the dataclass that holds the field; where it is false, ``to_dict`` leaves the
#: field out (``from_dict`` gives it its default). One lifelong algorithm's settings are recorded only in its own
#: runs this way, so adding an algorithm changes no other run's recorded config, nor what is compared with it.
RECORDED_IF = "recorded_if"


def to_dict(config: Any) -> dict[str, Any]:
    """A dataclass (nested allowed) as a plain JSON-able dict, without the fields ``RECORDED_IF`` leaves out."""
    data = dataclasses.asdict(config)
    _drop_unrecorded(config, data)
    return jsonable(data)


def _drop_unrecorded(config: Any, data: dict[str, Any]) -> None:
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if RECORDED_IF in field.metadata and not field.metadata[RECORDED_IF](config):
            del data[field.name]
        elif dataclasses.is_dataclass(value):
            _drop_unrecorded(value, data[field.name])


def jsonable(obj: Any) -> Any:
    """``obj`` with numpy values, paths and dataclasses turned into plain JSON types (``TypeError`` otherwise)."""
    return json.loads(json.dumps(obj, default=_json_default))


def from_dict(cls: type[T], data: dict[str, Any], where: str = "config") -> T:
    """Build dataclass ``cls`` from ``data``, recursing into nested dataclasses.

    Unknown keys raise ``InputError`` naming ``where`` and the key, so a typo in a config never passes silently.
    """
    from featurestore.errors import InputError

    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise InputError(f"{where}: unknown key(s) {sorted(unknown)} for {cls.__name__}")
    kwargs = {}
    for field in dataclasses.fields(cls):
        if field.name not in data:
            continue
        value = data[field.name]
        target = _dataclass_in(hints[field.name])
        if target is not None and isinstance(value, dict):
            value = from_dict(target, value, where=f"{where}.{field.name}")
        elif isinstance(value, list) and typing.get_origin(hints[field.name]) is tuple:
            value = tuple(value)
        kwargs[field.name] = value
    return cls(**kwargs)


def _dataclass_in(hint: Any) -> type | None:
    if dataclasses.is_dataclass(hint):
        return hint
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            if dataclasses.is_dataclass(arg):
                return arg
    return None


def save_figure_png(fig: Any, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG atomically (tight layout unless it has a layout engine), then close it."""
    import matplotlib.pyplot as plt

    if fig.get_layout_engine() is None:
        fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight")  # keeps legends placed outside the axes
    plt.close(fig)
    return Path(path)
