"""The house: the packages import without Qt below app, and the console script is wired."""

import subprocess
import sys


def test_core_packages_import_without_qt() -> None:
    code = (
        "import sys, calibration, instruments, instruments.interfaces, calibration.errors;"
        "bad = [m for m in sys.modules if m.startswith(('PySide6', 'pyqtgraph'))];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_cli_help_runs() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "app.cli", "--help"], capture_output=True, text=True
    )
    assert result.returncode == 0
    assert "fluxcal" in result.stdout
