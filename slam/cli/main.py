"""The `pse-slam` command (entry point `slam.cli.main:app`): the app with every command group registered."""
from slam.cli import run, simulate, tools, bench, train, batch  # isort: skip (help lists them in this order)  # noqa: F401  (each registers its commands)
from slam.cli.app import app

__all__ = ["app"]
