"""Worker processes that never outlive the command that started them.

- ``interrupts()``: while active (the ``pipeline`` CLI wraps every command in it), SIGTERM raises
  ``Terminated``, a ``KeyboardInterrupt`` like SIGINT's, in the main thread, so every ``with`` and ``finally``
  unwinds: pools stop their workers, writers close what they hold, and the outputs stay resumable. A second
  SIGTERM/SIGINT during that clean-up kills the remaining children and exits at once.
- ``process_pool(workers, initializer)``: a spawn-context ``ProcessPoolExecutor`` whose workers ignore SIGINT
  (the parent decides when they stop), die with their parent (Linux ``PR_SET_PDEATHSIG``: even a SIGKILLed
  parent leaves no orphan) and are terminated, not waited for, when the block exits with an exception.
- ``stop_children()``: terminate, then kill, every live process descended from this one: the CLI's last net
  after an interrupt (a dask ``LocalCluster``'s worker processes included).
- ``exit_code(err)``: 128 + the signal number: 143 for SIGTERM, 130 for SIGINT.

Lives in the bottom layer because every layer that runs workers (``eval``, ``pipeline``) uses it.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import ctypes
import logging
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from typing import Any

log = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1
_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Terminated(KeyboardInterrupt):
    """SIGTERM (or another termination signal) arrived: unwind as for Ctrl-C."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"terminated by {signal.Signals(signum).name}")
        self.signum = int(signum)


def exit_code(err: BaseException) -> int:
    """The exit status of a command stopped by ``err``: 128 + signal number (SIGINT for a plain Ctrl-C)."""
    return 128 + int(getattr(err, "signum", signal.SIGINT))


@contextlib.contextmanager
def interrupts() -> Iterator[None]:
    """SIGTERM raises ``Terminated``, SIGINT ``KeyboardInterrupt``; the second of either during the clean-up
    kills the children and exits with 128 + its number. Previous handlers are restored on exit. Outside the
    main thread (where handlers cannot be set) this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in _SIGNALS}

    def again(signum: int, frame: Any) -> None:
        stop_children(timeout=0.0)
        os._exit(128 + signum)

    def first(signum: int, frame: Any) -> None:
        for s in _SIGNALS:
            signal.signal(s, again)
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise Terminated(signum)

    for s in _SIGNALS:
        signal.signal(s, first)
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def signal_name(err: BaseException) -> str:
    """SIGTERM, SIGINT, ...: the signal that stopped a command (``exit_code``'s)."""
    return signal.Signals(exit_code(err) - 128).name


def stop_children(timeout: float = 5.0) -> list[int]:
    """Terminate every live descendant of this process, kill those still alive after ``timeout`` seconds, and
    reap them; returns their pids. multiprocessing's resource tracker is left alone: it ignores SIGTERM, and
    exits (cleaning up what the workers left) as soon as this process does."""
    try:
        import psutil
    except ImportError:  # a dependency of distributed, so normally present
        return _stop_mp_children(timeout)
    try:
        procs = [p for p in psutil.Process().children(recursive=True) if not _is_resource_tracker(p)]
    except psutil.Error:
        return []
    for p in procs:
        with contextlib.suppress(psutil.Error):
            p.terminate()
    _, alive = psutil.wait_procs(procs, timeout=timeout)
    for p in alive:
        with contextlib.suppress(psutil.Error):
            p.kill()
    psutil.wait_procs(alive, timeout=5.0)
    return [p.pid for p in procs]


def _is_resource_tracker(proc: Any) -> bool:
    try:
        return "multiprocessing.resource_tracker" in " ".join(proc.cmdline())
    except Exception:  # gone, or not ours to inspect
        return False


def _stop_mp_children(timeout: float) -> list[int]:
    procs = multiprocessing.active_children()
    for p in procs:
        p.terminate()
    for p in procs:
        p.join(timeout)
        if p.is_alive():
            p.kill()
            p.join(5.0)
    return [p.pid for p in procs if p.pid is not None]


def die_with_parent(parent_pid: int | None = None) -> None:
    """In a child process: get SIGKILL when the parent (the thread of it that started this process) dies,
    on Linux; with ``parent_pid``, exit now if the parent is already gone (this process was re-parented)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)


def _init_child(parent_pid: int, initializer: Callable[..., Any] | None, initargs: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent stops us
    die_with_parent(parent_pid)
    if initializer is not None:
        initializer(*initargs)


@contextlib.contextmanager
def process_pool(
    workers: int, initializer: Callable[..., Any] | None = None, initargs: tuple = ()
) -> Iterator[cf.ProcessPoolExecutor]:
    """A spawn-context process pool of ``workers``; see the module docstring. Submit from the thread that
    entered the block (the parent-death signal follows the thread that started each worker)."""
    pool = cf.ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_child,
        initargs=(os.getpid(), initializer, tuple(initargs)),
    )
    try:
        yield pool
    except BaseException:
        stop_pool(pool)
        raise
    pool.shutdown(wait=True)


def stop_pool(pool: cf.ProcessPoolExecutor, timeout: float = 5.0) -> None:
    """Cancel the pending futures and terminate (then kill) the running workers: do not wait for them."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        p.join(timeout)
        if p.is_alive():
            p.kill()
            p.join(timeout)
    if procs:
        log.info("stopped %d worker process(es)", len(procs))
