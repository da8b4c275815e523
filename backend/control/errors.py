"""The control package's exceptions: one base, each message names the wrong value and what is right."""

from __future__ import annotations


class ControlError(Exception):
    """Base of every error raised by ``backend.control``."""


class ControlConfigError(ControlError, ValueError):
    """A gain, limit or model file that cannot be used."""


class ControlInputError(ControlError, ValueError):
    """A step input of the wrong shape or meaning (a mode that does not exist, time going backwards, ...)."""
