"""One command at a time per output: a second `pipeline` command on an output in use is refused at once.

A command that writes an output directory (``command_output``: `run`'s ``--out``, `demos`/`pretrain`/
`lifelong`/`report`'s ``--out``, `encode`'s ``--store``, `eval`'s output, `store repair`'s store) holds an
exclusive ``fcntl.flock`` on ``PARENT/.NAME.lock`` beside it while it runs, with its pid, command line and
start time written in the file. The kernel releases a flock when its holder dies, SIGKILL included, so a killed
command never leaves its output locked: the file it leaves is taken over by the next command. The lock's file
descriptor is not inherited (Python opens files close-on-exec), so stage and worker processes do not keep it.

A command is refused when its output, or a directory above it, is held by a process that is not one of its
own ancestors: `pipeline run` holds ``OUT`` and its stage processes (its children) write below it, while a
second `pipeline run --out OUT`, or a stand-alone `pipeline encode --store OUT/latents.zarr`, is refused with
the holder's pid, command and start time. Nothing is left behind by a command that ends: the lock file is
removed, and so are the parent directories it had to create, if still empty.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from featurestore.errors import InputError, file_in_the_way, naming


class OutputInUse(InputError):
    """The output is locked by another running command; the message names it."""


def lock_file(output: Path) -> Path:
    """Where ``output``'s lock lives: beside it (a new store or run directory is created by its command)."""
    return output.parent / f".{output.name}.lock"


def command_output(args: Any) -> Path | None:
    """The local output directory the parsed command line ``args`` writes, or None for a command that writes
    none (or files named one by one, or a store at a URL). Resolving a config raises its ``InputError`` here,
    as the command itself would, before anything is locked."""
    output = _output(args)
    return None if output is None or "://" in output else Path(output)


def _output(args: Any) -> str | None:
    own = getattr(args, "_output", None)  # a command module's own ``output(args)`` (`run`, `store`)
    if own is not None:
        return own(args)
    command = getattr(args, "command", None)
    if command not in ("demos", "pretrain", "encode", "lifelong", "eval", "report"):
        return None
    from pipeline.configs import STAGE_COMMANDS

    config = STAGE_COMMANDS[command].from_args(args)
    if command == "encode":
        return config.store
    if command == "eval":
        return _eval_output(config)
    return config.out


def _eval_output(config: Any) -> str:
    """`pipeline eval`'s output: ``--out``, else RUN/eval or CKPT_DIR/eval_<ckpt name> (``eval.plan``)."""
    if config.out is not None:
        return config.out
    if config.run is not None:
        return str(Path(config.run) / "eval")
    checkpoint = Path(config.checkpoint)
    return str(checkpoint.parent / f"eval_{checkpoint.stem}")


@contextlib.contextmanager
def output_lock(output: Path) -> Iterator[None]:
    """Hold ``output``'s lock for the block; ``OutputInUse`` naming the holder when it, or a directory above
    it, is held by another command than this process's ancestors. An output where a regular file is in the
    way is not locked: its command refuses it, naming the file."""
    output = Path(os.path.abspath(output))
    if file_in_the_way(output) is not None:
        yield
        return
    ancestors = _ancestor_pids()
    for path in (*reversed(output.parents[:-1]), output):  # the top directory first: the run, then a stage
        holder = _holder(lock_file(path))
        if holder is not None and holder.get("pid") not in ancestors:
            raise OutputInUse(_refusal(path, holder))
    doing = f"creating its lock file {lock_file(output)}"
    with naming(output, doing):
        created = _make_parents(output.parent)
    fd = None
    try:
        with naming(output, doing):
            fd = _acquire(output)  # None: held by an ancestor, which guards this output already
        yield
    finally:
        if fd is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(lock_file(output))
            os.close(fd)
        _remove_empty(created)


def _acquire(output: Path) -> int | None:
    """An fd holding ``output``'s flock, with this process's details written in it; None when a live ancestor
    holds it; ``OutputInUse`` when another process took it after the check. A file unlinked by a holder that
    ended between our open and our flock is not ours: open it again."""
    path = lock_file(output)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read(fd)
            os.close(fd)
            if holder.get("pid") in _ancestor_pids():
                return None
            raise OutputInUse(_refusal(output, holder)) from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            _write(fd)
            return fd
        os.close(fd)


def _holder(path: Path) -> dict[str, Any] | None:
    """The details of the process holding ``path``'s lock, or None when no live process holds it."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read(fd)
        fcntl.flock(fd, fcntl.LOCK_UN)  # free: left by a command that was killed
        return None
    finally:
        os.close(fd)


def _write(fd: int) -> None:
    details = {"pid": os.getpid(), "argv": sys.argv, "started": time.time()}
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(details).encode(), 0)


def _read(fd: int) -> dict[str, Any]:
    try:
        return json.loads(os.pread(fd, 1 << 16, 0).decode() or "{}")
    except ValueError:  # being written by a holder that has just taken the lock
        return {}


def _refusal(output: Path, holder: dict[str, Any]) -> str:
    pid = holder.get("pid")
    if pid is None:
        who = "another command (it has just started; its details are not written yet)"
    else:
        started = datetime.datetime.fromtimestamp(holder.get("started", 0), datetime.UTC)
        command = " ".join(holder.get("argv") or ["?"])
        who = f"pid {pid} ({command}, started {started:%Y-%m-%d %H:%M:%S} UTC)"
    stop = f" or stop it (kill {pid})" if pid is not None else ""
    return (
        f"{output}: in use by {who}; wait for it to end{stop}, or choose another output path "
        f"(lock {lock_file(output)})"
    )


def _ancestor_pids() -> set[int]:
    """This process and its ancestors (a `pipeline run` is its stages' parent)."""
    pids, pid = {os.getpid()}, os.getppid()
    while pid > 1 and pid not in pids:
        pids.add(pid)
        pid = _parent_of(pid)
    return pids


def _parent_of(pid: int) -> int:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return 0
    return int(stat.rsplit(")", 1)[1].split()[1])  # the field after the state, past the command's name


def _make_parents(directory: Path) -> list[Path]:
    """Create ``directory`` and its missing parents; returns those created, deepest first."""
    missing = [p for p in (directory, *directory.parents) if not p.exists()]
    directory.mkdir(parents=True, exist_ok=True)
    return missing


def _remove_empty(created: list[Path]) -> None:
    """Remove the directories ``_make_parents`` created, deepest first, up to the first that is not empty."""
    for path in created:
        try:
            path.rmdir()
        except OSError:  # not empty (the command wrote there), or gone
            return
