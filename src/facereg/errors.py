"""Exceptions for problems with the user's input.

A :class:`FaceRegError` means "fix your input": the CLI prints its one-line message and exits with
its :attr:`FaceRegError.exit_code` (2; 3 for :class:`UntrustedResultError`, a run that finished but whose
result cannot be trusted and was therefore not written). Programming errors (wrong shape or dtype passed by code) stay ``ValueError``/``TypeError``.
"""

from __future__ import annotations

from pathlib import Path


class FaceRegError(Exception):
    """Problem with the user's input; the message says what is wrong and what to do."""

    #: Exit status of the CLI for this error.
    exit_code: int = 2

    def __init__(self, message: str, *, path: Path | str | None = None):
        super().__init__(message)
        self.path = Path(path) if path is not None else None

    @property
    def message(self) -> str:
        return self.args[0]

    def __str__(self) -> str:
        return f"{self.path}: {self.args[0]}" if self.path else self.args[0]


class InputFileError(FaceRegError):
    """Missing, unreadable, corrupt or unsupported file."""


class UnitsError(FaceRegError):
    """The unit of an input cannot be detected, or contradicts the one given."""


class MeshQualityError(FaceRegError):
    """NaN or infinite coordinates, empty, degenerate or huge mesh, missing texture."""


class LandmarkFitError(FaceRegError):
    """Landmarks missing, too few, of another scheme, or off the mesh."""


class DatasetError(FaceRegError):
    """A dataset folder is missing files or is inconsistent."""


class UntrustedResultError(FaceRegError):
    """The computation ran but its result is implausible (e.g. no face found); nothing was written.

    The CLI exits with status 3 and the message says what to do (a hint, the correction tool).
    """

    exit_code = 3
