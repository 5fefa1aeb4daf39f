"""Exceptions the runtime library raises for input it refuses; the command-line tools print them as one line.

Library code raises these (or :class:`vloc_runtime.formats.FormatError` for a file that breaks
its format); ``CommandError`` stays in the command layer.
"""

from __future__ import annotations


class InputError(ValueError):
    """Inputs that disagree or cannot be served: sizes, lengths, missing poses, a wrong option value."""


class MissingDependencyError(ImportError):
    """An optional package a chosen feature needs is not installed; the message names the pip extra."""
