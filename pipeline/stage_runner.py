"""Run a plan of `pipeline` stages as subprocesses, several at once where their dependencies allow.

Each stage is one `pipeline` subcommand in its own process (``python -m pipeline.cli ARGV``): its log
(stderr) goes to the run's, each line prefixed with the stage's name, its results (stdout) to the run's stdout,
and both to ``LOG_DIR/<stage>.log``. A stage starts
once every stage it runs ``after`` has finished, and at most ``parallel`` run at once; among the ready ones
the plan's order decides. With ``parallel = 1`` the stages run one after another in plan order.

A stage process dies with the run (``PR_SET_PDEATHSIG`` on Linux, set by ``pipeline.cli`` from
``DIE_WITH_PARENT_ENV``), so a killed run leaves nothing behind. When a stage fails, or the run is interrupted,
the others still running are stopped with SIGTERM (they unwind and stay resumable) and ``StageFailed`` (or the
interrupt) propagates.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Protocol

log = logging.getLogger(__name__)

#: Set in a stage process's environment to the run's pid: `pipeline.cli` then asks for SIGKILL when it dies.
DIE_WITH_PARENT_ENV = "MLR_IFA_DIE_WITH_PARENT"
_POLL_S = 0.2
_STOP_TIMEOUT_S = (
    60.0  # a stopped stage unwinds (pools stop their workers, writers close) before it is killed
)


class StageFailed(Exception):
    """A stage's command exited non-zero (it has printed why); `pipeline run` exits with the same code."""

    def __init__(self, stage: str, code: int) -> None:
        super().__init__(f"stage {stage} failed (exit {code}); fix the cause and re-run to resume")
        self.code = code


@dataclass(frozen=True)
class Stage:
    name: str
    argv: list[str]
    after: tuple[str, ...] = field(default=())  # stages of the plan that must finish first


class StageProcess(Protocol):
    def poll(self) -> int | None: ...
    def terminate(self) -> None: ...
    def kill(self) -> None: ...
    def wait(self, timeout: float | None = None) -> int: ...


#: Starts a stage and returns its process; the log path is where its output goes.
Launcher = Callable[[Stage, Path], StageProcess]


def log_name(stage: str) -> str:
    """The stage's log file name (``lifelong:mlr:seed0`` -> ``lifelong_mlr_seed0.log``)."""
    return stage.replace(":", "_") + ".log"


#: The program a stage's argv is given to.
PIPELINE_COMMAND = (sys.executable, "-m", "pipeline.cli")


def launch_subprocess(
    stage: Stage, log_path: Path, command: tuple[str, ...] = PIPELINE_COMMAND
) -> StageProcess:
    """``command ARGV`` (`pipeline` by default), its stderr copied line by line to this process's stderr
    (prefixed ``[stage]``), its stdout to this process's stdout, both to ``log_path``."""
    env = {**os.environ, DIE_WITH_PARENT_ENV: str(os.getpid()), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [*command, *stage.argv],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        text=True,
        bufsize=1,
    )
    assert proc.stdout is not None and proc.stderr is not None
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log_file = open(log_path, "a", encoding="utf-8")  # noqa: SIM115 (closed once both copiers are done)
    lock = threading.Lock()
    copiers = [
        threading.Thread(
            target=_copy_lines, args=(proc.stderr, sys.stderr, f"[{stage.name}] ", log_file, lock)
        ),
        threading.Thread(target=_copy_lines, args=(proc.stdout, sys.stdout, "", log_file, lock)),
    ]
    for copier in copiers:
        copier.daemon = True
        copier.start()
    return _CopiedProcess(proc, copiers, log_file)


class _CopiedProcess:
    """A Popen whose ``wait``/``poll`` report the exit only once its output has been copied."""

    def __init__(
        self, proc: subprocess.Popen[str], copiers: list[threading.Thread], log_file: IO[str]
    ) -> None:
        self._proc, self._copiers, self._log_file = proc, copiers, log_file

    def poll(self) -> int | None:
        code = self._proc.poll()
        if code is not None:
            self._finish()
        return code

    def terminate(self) -> None:
        self._proc.terminate()

    def kill(self) -> None:
        self._proc.kill()

    def wait(self, timeout: float | None = None) -> int:
        code = self._proc.wait(timeout)
        self._finish()
        return code

    def _finish(self) -> None:
        for copier in self._copiers:
            copier.join()
        self._log_file.close()


def _copy_lines(stream: IO[str], to: IO[str], prefix: str, log_file: IO[str], lock: threading.Lock) -> None:
    for line in stream:
        with lock:
            log_file.write(line)
            log_file.flush()
        to.write(prefix + line)
        to.flush()


def run_stages(
    stages: list[Stage],
    *,
    parallel: int,
    log_dir: Path,
    on_start: Callable[[Stage], None],
    on_done: Callable[[Stage, float, float], None],
    launch: Launcher = launch_subprocess,
) -> None:
    """Run ``stages`` (every one of them: skip finished ones before calling), at most ``parallel`` at once.
    ``on_start(stage)`` before a stage starts; ``on_done(stage, started, ended)`` (``time.time()``) when it
    exits 0, in the calling thread. A non-zero exit stops the other stages and raises ``StageFailed``."""
    planned = {s.name for s in stages}
    pending = list(stages)
    done: set[str] = set()
    running: dict[str, tuple[Stage, StageProcess, float]] = {}
    try:
        while pending or running:
            for stage in [s for s in pending if all(d in done or d not in planned for d in s.after)]:
                if len(running) >= parallel:
                    break
                on_start(stage)
                running[stage.name] = (stage, launch(stage, log_dir / log_name(stage.name)), time.time())
                pending.remove(stage)
            if not running:
                names = ", ".join(s.name for s in pending)
                raise RuntimeError(f"stages wait on stages that never run: {names}")  # a bug in the plan
            time.sleep(_POLL_S)
            for name, (stage, proc, started) in list(running.items()):
                code = proc.poll()
                if code is None:
                    continue
                del running[name]
                if code != 0:
                    raise StageFailed(name, code)
                done.add(name)
                on_done(stage, started, time.time())
    finally:
        _stop(running)


def _stop(running: dict[str, tuple[Stage, StageProcess, float]]) -> None:
    """SIGTERM every stage still running, wait for them to unwind, kill what is left."""
    for _, proc, _ in running.values():
        proc.terminate()
    for name, (_, proc, _) in running.items():
        try:
            proc.wait(_STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.info("stopped stage %s", name)
