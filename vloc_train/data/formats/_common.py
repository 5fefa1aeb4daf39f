"""Helpers shared by the dataset format readers.

Every reader has a lenient form (``parse_*``) that collects every problem as a
:class:`~vloc_runtime.formats.FormatError` and keeps going, which is what the validator
needs to report everything at once, and a strict form (``read_*``) that raises the first.
"""

from __future__ import annotations

import os

from vloc_runtime.formats import FormatError


def format_error(path: str | os.PathLike, message: str, line: int | None = None) -> FormatError:
    """A FormatError that also remembers its bare message (``detail``) for tabular reports."""
    error = FormatError(path, message, line)
    error.detail = message  # type: ignore[attr-defined]
    return error


def error_detail(error: FormatError) -> str:
    """The message of ``error`` without its ``path:line:`` prefix."""
    detail = getattr(error, "detail", None)
    if detail is not None:
        return detail
    prefix = f"{error.path}:{error.line}: " if error.line is not None else f"{error.path}: "
    text = str(error)
    return text[len(prefix) :] if text.startswith(prefix) else text


def raise_first(problems: list[FormatError]) -> None:
    if problems:
        raise problems[0]
