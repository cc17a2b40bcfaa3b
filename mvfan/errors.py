"""The one exception family of mvfan.

Every error caused by user input (a data file, a config, a command-line value) is a
:class:`MvfanError`. Its message names the place (file, line, field) and says what was
expected, so the command line can print it without a traceback and exit with status 2.
"""

from __future__ import annotations

import os
from typing import Optional, Union

PathLike = Union[str, "os.PathLike[str]"]


class MvfanError(Exception):
    """Base class of every mvfan error caused by user input."""


class DataFormatError(MvfanError):
    """A dataset file is missing, malformed or holds values outside their valid range.

    Args:
        path: the file (or folder) at fault.
        message: what is wrong and what was expected.
        line: 1-based line number, where the fault is on a line.
        field: the field, column or key at fault.
    """

    def __init__(
        self,
        path: Optional[PathLike],
        message: str,
        *,
        line: Optional[int] = None,
        field: Optional[str] = None,
    ) -> None:
        self.path = None if path is None else os.fspath(path)
        self.line = line
        self.field = field
        self.detail = message
        where = self.path if self.path is not None else "<input>"
        if line is not None:
            where += f", line {line}"
        if field is not None:
            where += f", field {field!r}"
        super().__init__(f"{where}: {message}")


class ConfigError(MvfanError):
    """A configuration file or override is invalid (unknown key, wrong type, bad value)."""
