"""What the ``python -m sparsecraft.<command>`` entry points share: the ``key=value`` commands' help and
logging set-up, the one error line every command prints before it exits with status 2, and the run of a
command's work that ends in either that line or a summary line."""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable

from sparsecraft.errors import SparseCraftError, error_line

ERROR_STATUS = 2


def key_value_arguments(argv: list[str] | None, doc: str) -> list[str] | None:
    """The tokens of a ``key=value`` command (``sys.argv[1:]`` when ``argv`` is None), with INFO logging
    set up; None, after printing ``doc``, when they ask for help (``-h`` / ``--help``)."""
    argv = sys.argv[1:] if argv is None else argv
    if any(token in ("-h", "--help") for token in argv):
        print(doc)
        return None
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return argv


def command_error(command: str, error: object) -> int:
    """Print ``command``'s :func:`~sparsecraft.errors.error_line` for ``error`` on stderr; returns the exit
    status, 2."""
    print(error_line(error, command), file=sys.stderr)
    return ERROR_STATUS


def run_command(command: str, work: Callable[[], str]) -> int:
    """Run ``work`` and print the summary line it returns on stdout (exit status 0); when it raises a
    :class:`~sparsecraft.errors.SparseCraftError`, print ``command``'s error line instead (status 2)."""
    try:
        summary = work()
    except SparseCraftError as error:
        return command_error(command, error)
    print(summary)
    return 0


def run_key_value_command(
    command: str, doc: str, work: Callable[[list[str]], str], argv: list[str] | None = None
) -> int:
    """A ``key=value`` command: ``doc`` on ``-h`` / ``--help`` (status 0), else :func:`run_command` of
    ``work`` on the tokens (``sys.argv[1:]`` when ``argv`` is None)."""
    tokens = key_value_arguments(argv, doc)
    if tokens is None:
        return 0
    return run_command(command, lambda: work(tokens))
