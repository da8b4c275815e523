"""The console's exceptions."""

from __future__ import annotations


class ConsoleError(Exception):
    """Base of every error raised by the operator console."""


class ConsoleConfigError(ConsoleError, ValueError):
    """An option or file the console cannot start with; the message names the value and what is allowed."""
