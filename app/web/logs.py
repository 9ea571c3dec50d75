"""Secrets out of the server's logs.

Participants' bearer tokens (`?token=` on the play socket) and the recruiting platforms' ids
(Prolific's `PROLIFIC_PID`, `STUDY_ID`, `SESSION_ID`, MTurk's `workerId`, `assignmentId`,
`hitId`) ride in URLs, and uvicorn writes URLs with their query strings to its access log
(`uvicorn.access`) and, for WebSocket handshakes, to `uvicorn.error`. `RedactSecrets`, a logging
filter that `install_log_redaction()` puts on both loggers (`create_app` calls it), replaces the
values of those parameters with `[redacted]` before any handler formats the record.
"""

from __future__ import annotations

import logging
import re

REDACTED_PARAMETERS = (
    "token",
    "PROLIFIC_PID",
    "STUDY_ID",
    "SESSION_ID",
    "workerId",
    "assignmentId",
    "hitId",
)
REDACTED = "[redacted]"
LOGGERS = ("uvicorn.access", "uvicorn.error")

_SECRET_PARAMETER = re.compile(
    r"(?P<name>(?:^|[?&;])(?:"
    + "|".join(re.escape(name) for name in REDACTED_PARAMETERS)
    + r")=)[^&;#\s\"]*",
    re.IGNORECASE,
)


def redact(text: str) -> str:
    """`text` with the values of the secret query parameters replaced."""
    return _SECRET_PARAMETER.sub(lambda match: match.group("name") + REDACTED, text)


class RedactSecrets(logging.Filter):
    """Redacts the secret query parameters in a record's message and its string arguments."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact(arg) if isinstance(arg, str) else arg for arg in record.args)
        elif isinstance(record.args, dict):
            record.args = {
                key: redact(value) if isinstance(value, str) else value
                for key, value in record.args.items()
            }
        return True


def install_log_redaction() -> None:
    """Put one `RedactSecrets` on uvicorn's access and error loggers (idempotent)."""
    for name in LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(existing, RedactSecrets) for existing in logger.filters):
            logger.addFilter(RedactSecrets())
