"""What a failed job tells its client: a stable code and a short message with no internal detail.

Exception text of libraries and file paths stay in the worker's log (with the job id); the job record,
which any client of the job reads, gets the engine's ScanError code with its message stripped of paths
and of the parser's own words, or ``internal_error`` with a fixed message.
"""

from __future__ import annotations

import re

# An absolute POSIX or Windows path, or a ~/ one, anywhere in a message.
_PATH = re.compile(r"(?<![\w.])(?:[A-Za-z]:[\\/]|~/|/)[^\s'\"`,;:()\[\]{}<>]*")
MAX_MESSAGE = 300


def scrub(message: str) -> str:
    """``message`` with paths replaced by ``<path>``, on one line, at most MAX_MESSAGE characters."""
    text = " ".join(_PATH.sub("<path>", str(message)).split())
    return text if len(text) <= MAX_MESSAGE else text[:MAX_MESSAGE - 3] + "..."


def public_error(exc: BaseException) -> tuple[str, str]:
    """(code, message) for a job's ``error``."""
    from model.errors import ScanError

    if isinstance(exc, ScanError):
        message = exc.message
        if exc.code == "unparsable":  # "cannot parse the PLY file: <the parser's exception>"
            message = message.split(": ", 1)[0]
        return exc.code, scrub(message)
    return "internal_error", "internal error while running the job (the worker's log has the details)"
