"""The simulated twin's exceptions: one base class, one subclass per kind of failure."""

from __future__ import annotations


class TwinError(Exception):
    """Base of every error the simulated twin raises."""


class ScenarioError(TwinError, ValueError):
    """A scenario file, name or override that cannot be used; the message names the key, the wrong
    value and what is allowed."""


class IKError(TwinError, RuntimeError):
    """Inverse kinematics did not reach the requested probe pose; the message gives the residual."""


class BmodeUnavailableError(TwinError, ImportError):
    """The B-mode simulator module (``drivers.twin.ultrasound``) is not installed or failed to import."""
