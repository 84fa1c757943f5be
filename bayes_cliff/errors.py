"""User-facing errors: one line naming the file, row and column."""

from __future__ import annotations

from dataclasses import dataclass


class BayesCliffError(Exception):
    """Base class for errors caused by the user's input or settings (never a bug).

    The CLI prints ``str(err)`` on one line and exits with status 2.
    """


@dataclass
class InputError(BayesCliffError):
    """Bad content in an input file.

    ``row`` is 1-based and counts physical lines of the file (a header is line 1);
    ``column`` is a column name or 1-based index.
    """

    path: str
    message: str
    row: int | None = None
    column: str | int | None = None

    def __str__(self) -> str:
        where = str(self.path)
        if self.row is not None:
            where += f", row {self.row}"
        if self.column is not None:
            where += f", column {self.column}"
        return f"{where}: {self.message}"


class SettingsError(BayesCliffError):
    """An invalid option or combination of options (horizon <= 0, unknown format, ...)."""


class DataWarning(UserWarning):
    """Something in the input was repaired or dropped (counted in the message), not fatal."""
