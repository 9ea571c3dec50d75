"""The study package's refusal: an HTTP status, the study protocol's error code, a sentence.

Its own module so that every part of `app/study/` (definition, opening, assignments, exports)
raises the same type without importing another part.
"""

from __future__ import annotations


class StudyError(Exception):
    """A refusal with an HTTP status and the protocol's error code."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
