"""Errors the command line turns into exit code 2 with one clear line."""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad input or bad usage: names the offending file (or option) and the problem.

    The CLI prints ``error: <path>: <message>`` on one line and exits with code 2.
    """

    def __init__(self, path: object, message: str) -> None:
        self.path = str(path) if path is not None else ""
        self.message = message
        super().__init__(f"{self.path}: {message}" if self.path else message)
