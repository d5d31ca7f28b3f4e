"""One exception family for every user-facing failure.

The CLI turns a :class:`ReeffieldError` into one red ``error:`` line and a non-zero exit; anything
else is a bug and keeps its traceback.
"""

from __future__ import annotations

from enum import Enum


class ErrorKind(str, Enum):
    INPUT = "input"  # the video, a time window, a CLI option
    MODEL = "model"  # a model file that is missing, broken or breaks the contract
    OUTPUT = "output"  # an output path that cannot be written, or exists without --force
    INTERNAL = "internal"  # a failed invariant that the user can report


class ReeffieldError(Exception):
    """A failure the user can act on: ``message`` says what is wrong, ``hint`` what to do."""

    def __init__(self, message: str, hint: str = "", kind: ErrorKind = ErrorKind.INPUT):
        super().__init__(message)
        self.message = message
        self.hint = hint
        self.kind = kind

    def __str__(self) -> str:
        return f"{self.message} — {self.hint}" if self.hint else self.message


class InputError(ReeffieldError):
    def __init__(self, message: str, hint: str = ""):
        super().__init__(message, hint, ErrorKind.INPUT)


class ModelError(ReeffieldError):
    def __init__(self, message: str, hint: str = ""):
        super().__init__(message, hint, ErrorKind.MODEL)


class OutputError(ReeffieldError):
    def __init__(self, message: str, hint: str = ""):
        super().__init__(message, hint, ErrorKind.OUTPUT)
