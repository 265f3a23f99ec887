"""The shipped procedure files parse, and default.toml states exactly the built-in defaults."""

from app.procedure.config import Procedure, load_procedure
from resources import resource_path


def test_default_toml_is_the_builtin_default() -> None:
    assert load_procedure(resource_path("procedures", "default.toml")) == Procedure()


def test_quick_procedure_runs_every_step() -> None:
    quick = load_procedure(resource_path("procedures", "quick.toml"))
    assert quick.enabled_steps() == ["connect", "reference", "sweep", "noise", "azimuth"]
