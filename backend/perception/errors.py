"""Why perception refused: one small exception hierarchy.

Every refusal is a :class:`PerceptionError`; its message names the value that was wrong and what would
be right, so the console can show it as the reason a surface is missing. ``code`` is a short stable
identifier of the subclass for logs and messages.
"""

from __future__ import annotations


class PerceptionError(ValueError):
    """Base of every perception refusal. ``code`` names the kind ("too_few_points", ...)."""

    code = "perception"


class InvalidInput(PerceptionError):
    """An argument of the wrong shape, type or range, an unknown model, option or camera id."""

    code = "invalid_input"


class NonFiniteInput(PerceptionError):
    """NaN or infinity in the input, or coordinates too large to be metres near a robot (``max_abs_m``)."""

    code = "non_finite_input"


class TooFewPoints(PerceptionError):
    """Not enough points survive masking, the patch selection or the robust weighting to fit the model."""

    code = "too_few_points"


class DegenerateGeometry(PerceptionError):
    """The points do not determine the model: collinear or clustered, seen edge-on, or not a smooth surface."""

    code = "degenerate_geometry"
