"""Errors a user can act on.

Library code raises `QGFError` with one sentence that names the file, the episode or the field and
says what to do. The CLI turns it into a red line and a non-zero exit, never a traceback (unless
`--debug`).
"""


class QGFError(Exception):
    """A known, user-facing failure: the message is one clear sentence."""

    exit_code = 2


class SchemaMismatch(QGFError):
    """A file written by another schema version of qgf (or not by qgf at all)."""


class IncompatibleCritic(QGFError):
    """A critic trained against another policy or token form than the one in use."""
