"""Set-up that every worker of a dask cluster runs, those that join or are restarted later included.

``Client.run`` reaches only the workers alive at the call: a worker that a nanny restarts after a crash (or one
that joins a hand-started cluster later) would run without it. A worker plugin is run by each worker as it
starts, so it is registered instead.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from distributed import Client
from distributed.diagnostics.plugin import WorkerPlugin


class _RunAtStart(WorkerPlugin):
    """Calls ``fn()`` in each worker as it starts (a module-level function: it is pickled by reference)."""

    def __init__(self, fn: Callable[[], Any]) -> None:
        self.fn = fn

    def setup(self, worker: Any) -> None:
        self.fn()


def run_on_every_worker(client: Client, fn: Callable[[], Any]) -> None:
    """Run ``fn()`` on every worker of ``client``'s cluster, now and on each worker that starts later."""
    client.register_plugin(_RunAtStart(fn), name=f"run-at-start-{fn.__module__}.{fn.__qualname__}")
