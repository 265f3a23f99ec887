"""Default configurations shipped with fluxcal: scenarios, example bench and procedure files."""

from pathlib import Path

ROOT = Path(__file__).resolve().parent


def resource_path(*parts: str) -> Path:
    """Return the path of a shipped resource, e.g. ``resource_path("scenarios", "paper.toml")``."""
    path = ROOT.joinpath(*parts)
    if not path.exists():
        raise FileNotFoundError(f"fluxcal resource {'/'.join(parts)} is missing from {ROOT}")
    return path
