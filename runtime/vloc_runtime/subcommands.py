"""A git-style command dispatcher shared by ``vloc-runtime``, ``vloc-data`` and ``vloc-metrics``.

Each subcommand is a module with ``add_arguments(parser)`` and ``run(args)``. Modules are
imported only when their subcommand runs, so ``--help`` stays fast and one optional
pipeline can never break the others.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable
from typing import Any

from vloc_runtime.errors import InputError, MissingDependencyError
from vloc_runtime.formats import FormatError


class CommandError(RuntimeError):
    """A failure the user can fix; printed as one line with exit code 2, never as a traceback."""


USER_ERRORS: tuple[type[BaseException], ...] = (CommandError, FormatError, InputError, MissingDependencyError, FileNotFoundError)


def dispatch(
    prog: str,
    description: str,
    commands: dict[str, tuple[str, str]],
    argv: list[str] | None = None,
    on_result: Callable[[Any], int] | None = None,
    extra_errors: tuple[type[BaseException], ...] = (),
) -> int:
    """Parse ``argv``, run the chosen subcommand, turn user errors into a one-line message.

    ``commands`` maps a name to (module path, one-line help). ``on_result`` turns the
    subcommand's return value into an exit code (default: the value itself, None = 0).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog=prog, description=description)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in commands.items():
        subparsers.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] not in commands:
        if argv and not argv[0].startswith("-"):
            parser.error(f"unknown command {argv[0]!r}; choose from {', '.join(commands)}")
        parser.parse_args(argv)
        parser.print_help()
        return 0 if argv else 2
    name = argv[0]
    module = importlib.import_module(commands[name][0])
    sub = argparse.ArgumentParser(prog=f"{prog} {name}", description=commands[name][1])
    module.add_arguments(sub)
    args = sub.parse_args(argv[1:])
    try:
        result = module.run(args)
        return on_result(result) if on_result is not None else int(result or 0)
    except USER_ERRORS + extra_errors as error:
        print(f"{prog} {name}: error: {error}", file=sys.stderr)
        return 2
