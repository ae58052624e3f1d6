"""The `pipeline` console command: discovers subcommands in `pipeline.commands`.

Exit codes: 0 done, 1 failure, 2 bad input (``InputError``, printed without a traceback), 128 + N when stopped by
signal N: 143 for SIGTERM, 130 for SIGINT (``featurestore.processes``: the command's worker processes are
stopped first and its outputs are left to resume from). A failed file operation (an ``OSError`` naming its
path: no space left, no permission, a file where a directory is needed) is printed as one line, ``error: PATH:
REASON; what to do``, without a traceback, and gives 1 (writers re-raise them naming the store, checkpoint or
output file, not a chunk or temporary file: ``featurestore.errors.naming``).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import logging
import os
import pkgutil
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from featurestore.errors import InputError, file_in_the_way
from featurestore.processes import die_with_parent, exit_code, interrupts, signal_name, stop_children
from pipeline import commands
from pipeline.output_lock import command_output, output_lock
from pipeline.stage_runner import DIE_WITH_PARENT_ENV


def _command_modules() -> dict[str, object]:
    found = {}
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        found[info.name.replace("_", "-")] = module
    return found


def summary(doc: str | None) -> str:
    """A module docstring's first sentence, however many lines it spans (the subcommand's one-line help)."""
    paragraph = " ".join((doc or "").strip().split("\n\n")[0].split())
    end = paragraph.find(". ")
    return paragraph if end < 0 else paragraph[: end + 1]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pipeline",
        description="Lifelong imitation learning with Multimodal Latent Replay (MLR) and "
        "Incremental Feature Adjustment (IFA) on LIBERO.",
    )
    parser.add_argument("-V", "--version", action="version", version=f"%(prog)s {_version()}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    # -v also after the subcommand; SUPPRESS keeps a subparser from resetting a -v given before it.
    verbose = argparse.ArgumentParser(add_help=False)
    verbose.add_argument(
        "-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug logging"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module in _command_modules().items():
        p = sub.add_parser(
            name, help=summary(module.__doc__), description=(module.__doc__ or "").strip(), parents=[verbose]
        )
        module.add_arguments(p)
        p.set_defaults(_main=module.main, _output=getattr(module, "output", None))
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mlr-ifa")
    except PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown (not installed)"


def main(argv: Sequence[str] | None = None) -> int:
    if parent := os.environ.pop(DIE_WITH_PARENT_ENV, None):  # a stage of `pipeline run`: die with the run
        die_with_parent(int(parent))
    args = build_parser().parse_args(argv)
    if not sys.stderr.isatty():  # transformers' "Loading weights" bars would fill a log file (read at import)
        os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    return run_command(args._main, args)


def run_command(command: Callable[[Any], int | None], args: Any) -> int:
    """Run ``command(args)`` and return its exit code: an ``InputError`` gives 2 (an output another command is
    writing is one: ``pipeline.output_lock``); SIGTERM/SIGINT stop every worker process of the command (for
    `pipeline run`, every stage process) and give 143/130."""
    try:
        with interrupts():
            output = command_output(args)  # held while the command runs: a second one is refused
            with output_lock(output) if output is not None else contextlib.nullcontext():
                return int(command(args) or 0)
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        if err.filename is None and err.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise  # not a file operation a user can act on (a full disk is one, named or not): a bug to report
        print(f"error: {os_error_line(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as err:
        stop_children()  # what the command's own clean-up left (its pools stop their workers themselves)
        print(
            f"interrupted by {signal_name(err)}: worker processes stopped; re-run the same command to resume",
            file=sys.stderr,
        )
        return exit_code(err)


#: What to do about a failed file operation, by errno (the errors a user can fix in the file system).
_HINTS = {
    errno.ENOSPC: "free disk space or choose another location, then re-run the same command",
    errno.EDQUOT: "free space or choose another location, then re-run the same command",
    errno.EACCES: "check the directory's permissions or choose another output path",
    errno.EPERM: "check the directory's permissions or choose another output path",
    errno.EROFS: "choose another output path",
}


def os_error_line(err: OSError) -> str:
    """``PATH: REASON; what to do``: what the CLI prints for a failed file operation. A path blocked by a
    regular file (``mkdir`` onto a file gives EEXIST, a file as a parent ENOTDIR) names that file."""
    name = err.filename2 if err.errno == errno.ENOTDIR and err.filename2 is not None else err.filename
    path = None if name is None else os.fsdecode(name) if isinstance(name, bytes | os.PathLike) else str(name)
    reason = err.strerror or str(err)
    if err.errno in (errno.EEXIST, errno.ENOTDIR) and path is not None:
        blocker = file_in_the_way(Path(path))
        if blocker is not None:
            return (
                f"{blocker}: a regular file is where a directory is needed ({reason}): remove it or choose "
                "another path"
            )
    hint = _HINTS.get(err.errno)
    return ("" if path is None else f"{path}: ") + reason + (f"; {hint}" if hint else "")


if __name__ == "__main__":
    sys.exit(main())
