"""Errors the command line turns into exit code 2 with one clear line, and warnings it shows as one line."""

from __future__ import annotations

import contextlib
import warnings
from pathlib import Path
from typing import Iterator

__all__ = ["InputError", "InputWarning", "NumericalError", "collect_warnings"]

#: The folders of this project's packages; warnings issued from files inside them are collected.
_PACKAGE_DIRS = tuple(str(Path(__file__).resolve().parents[1] / name) for name in ("nonrigid", "ndp", "diffpcr"))


class InputError(ValueError):
    """Bad input or bad usage: names the offending file (or option) and the problem.

    The CLI prints ``error: <path>: <message>`` on one line and exits with code 2.
    """

    def __init__(self, path: object, message: str) -> None:
        self.path = str(path) if path is not None else ""
        self.message = message
        super().__init__(f"{self.path}: {message}" if self.path else message)


class InputWarning(UserWarning):
    """Something in the input was worked around (dropped NaN points, degenerate geometry, ...).

    The CLI prints ``warning: <message>`` on one line; ``report.json`` lists it under
    ``diagnostics.warnings`` and an ``eval`` row under ``warnings``.
    """


class NumericalError(RuntimeError):
    """A stage produced non-finite values (scores, a loss, warped points); ``stage`` names it.

    The pair stops there: ``run`` exits with code 1 and one line naming the stage, ``eval`` records a
    failed row (with ``stage``) and goes on.
    """

    def __init__(self, stage: str, message: str) -> None:
        self.stage = stage
        super().__init__(f"stage '{stage}': {message}")


@contextlib.contextmanager
def collect_warnings(into: list) -> Iterator[list]:
    """Append the message of every warning for the user raised inside the block to ``into``, then re-issue them.

    Collected: :class:`InputWarning` and the ``UserWarning`` s this project's packages issue
    (fallbacks, skipped previews), not those of torch or numpy (deprecation notes are not the
    user's business). Re-issuing keeps them visible to the caller's filters (``--quiet`` ignores them, the CLI prints
    them as one line each); collecting puts them in ``report.json``.
    """
    pending: list = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                yield into
            finally:
                pending = list(caught)
    finally:
        for item in pending:
            if issubclass(item.category, InputWarning) or (issubclass(item.category, UserWarning)
                                                           and _from_this_project(item.filename)):
                into.append(str(item.message))
            warnings.warn_explicit(item.message, item.category, item.filename, item.lineno)


def _from_this_project(filename: str) -> bool:
    return str(Path(filename).resolve()).startswith(_PACKAGE_DIRS)
