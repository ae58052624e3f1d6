"""One module per `pipeline` subcommand.

Each module's docstring's first line is its help text; it defines
``add_arguments(parser: argparse.ArgumentParser) -> None`` and ``main(args: argparse.Namespace) -> int``.
Modules must stay cheap to import (heavy imports go inside ``main``) so that ``pipeline --help`` is fast.
A module whose name starts with ``_`` is not a command.
"""
