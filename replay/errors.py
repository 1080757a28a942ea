"""The replay's own error: what the user is told in one line when a log cannot be replayed."""

from __future__ import annotations


class ReplayError(ValueError):
    """The log cannot be replayed as asked (one line: what is missing or wrong, and where)."""
