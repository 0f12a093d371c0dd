"""Errors of the application layer (the command line and the servers), apart from the core's domain errors."""

from __future__ import annotations


class CommandError(Exception):
    """A failure the user can act on: printed as one line on stderr, exit status 2 (no traceback)."""
