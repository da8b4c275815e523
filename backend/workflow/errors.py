"""The workflow package's exceptions."""

from __future__ import annotations


class WorkflowError(Exception):
    """Base of every error raised by the imaging workflow."""


class Refused(WorkflowError):
    """A command that does not fit the current state or has invalid arguments.

    The message says what was wrong and what would be accepted; the command changed nothing.
    """


class PresetError(WorkflowError):
    """A view preset that cannot be saved or loaded (bad name, missing or malformed file)."""
