"""Errors of the validation tool; all subclass `KinestreamError` so the CLI prints them cleanly."""

from schemas.errors import KinestreamError


class ValidateError(KinestreamError):
    """Validation cannot proceed (missing rigid body, no overlap, no still window, ...)."""


class MotiveFormatError(ValidateError):
    """A Motive CSV export is malformed; the message names the file and line."""


class AlignmentError(ValidateError):
    """The two time bases cannot be aligned (no overlap, flat signals)."""
