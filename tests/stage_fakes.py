"""A stand-in for `pipeline.stage_runner.launch_subprocess`: records each stage and exits at once."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from pipeline.stage_runner import Stage


class FinishedStage:
    """A stage process that has already exited with ``code``."""

    def __init__(self, code: int) -> None:
        self.code = code

    def poll(self) -> int | None:
        return self.code

    def terminate(self) -> None:
        pass

    def kill(self) -> None:
        pass

    def wait(self, timeout: float | None = None) -> int:
        return self.code


def recording_launcher(calls: list[list[str]], exit_code: Callable[[list[str]], int] = lambda argv: 0):
    """A launcher that appends each stage's argv to ``calls`` and exits with ``exit_code(argv)``."""

    def launch(stage: Stage, log_path: Path) -> FinishedStage:
        calls.append(stage.argv)
        return FinishedStage(exit_code(stage.argv))

    return launch
