"""The installed fluxcal version, recorded in sessions, calibrations and reports."""

from importlib.metadata import PackageNotFoundError, version

FALLBACK_VERSION = "0.1.0"


def software_version() -> str:
    """Return the installed fluxcal version (the source tree's when not installed)."""
    try:
        return version("fluxcal")
    except PackageNotFoundError:
        return FALLBACK_VERSION
