"""Errors of the calibration core: each names the cause and what to do about it."""


class CalibrationError(ValueError):
    """Base of every error the calibration core raises for bad input."""


class ShapeError(CalibrationError):
    """An array has the wrong shape or too few entries."""


class NonFiniteError(CalibrationError):
    """NaN or inf found in measured data."""


class IllConditionedError(CalibrationError):
    """The system is singular or too badly conditioned to give a trustworthy matrix."""


class GeometryError(CalibrationError):
    """The applied fields do not span three dimensions (too few, parallel or coplanar)."""


class SignalTooSmallError(CalibrationError):
    """The applied or measured signal does not rise above the noise."""


class SchemaError(CalibrationError):
    """A serialised result has the wrong schema string, or missing or unknown keys."""
