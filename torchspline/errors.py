"""The one error family of torchspline.

Every error raised on bad user input subclasses :class:`ValueError` (as kornia 0.9 does), so
``except ValueError`` catches all of them, and each message says what was expected and what came.
"""

from __future__ import annotations

__all__ = ["TorchsplineError", "ShapeError", "TimeRangeError", "InitialisationError", "IllConditionedError"]


class TorchsplineError(ValueError):
    """Base class of every error torchspline raises on bad input."""


class ShapeError(TorchsplineError):
    """A tensor has the wrong shape, dtype or size."""


class TimeRangeError(TorchsplineError):
    """A query time lies outside the time range a spline is valid on."""


class InitialisationError(TorchsplineError):
    """The data, or an argument, do not allow an initial calibration to be computed."""


class IllConditionedError(InitialisationError):
    """The motion does not determine the quantity asked for (too little excitation of some axis)."""
