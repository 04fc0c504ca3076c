"""Typed errors for bad input.

Every error a user can cause by handing bayes_cf a bad file, column, key or argument is a subclass of
:class:`BayesCFError`. Its message is one line that names where the problem is (file, column or key, row)
and what it is; the command line prints exactly that line and exits with status 2.
"""

from __future__ import annotations

__all__ = ["BayesCFError", "DataError", "NumericalError", "SpecError"]


class BayesCFError(Exception):
    """Base class of errors caused by bad input (exit status 2 on the command line)."""


class DataError(BayesCFError, ValueError):
    """A data file or table is unusable.

    Parameters
    ----------
    origin : str
        The file (or table name) the data came from.
    problem : str
        What is wrong, in words.
    column : str, optional
        The column concerned.
    row : int, optional
        The line of the file (1-based, the header being line 1) or row of the table concerned.
    """

    def __init__(self, origin: str, problem: str, column: str | None = None, row: int | None = None):
        self.origin, self.problem, self.column, self.row = str(origin), problem, column, row
        where = [self.origin]
        if column is not None:
            where.append(f"column '{column}'")
        if row is not None:
            where.append(f"row {row}")
        super().__init__(f"{', '.join(where)}: {problem}")


class SpecError(BayesCFError, ValueError):
    """A model, inference or grid spec is unusable (unknown key, wrong type, missing field)."""

    def __init__(self, origin: str, problem: str, key: str | None = None):
        self.origin, self.problem, self.key = str(origin), problem, key
        where = self.origin if key is None else f"{self.origin}, key '{key}'"
        super().__init__(f"{where}: {problem}")


class NumericalError(RuntimeError):
    """A covariance matrix stayed non-positive-definite after the bounded jitter escalation.

    Not a user-input error (the command line exits 1 for it): the message names the batch element
    (segment or rollout) and the smallest eigenvalue found.
    """
