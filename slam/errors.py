"""The exception root of pse-slam. Library code raises these; only the CLI turns them into exit codes."""
from __future__ import annotations

from pathlib import Path


class SlamError(Exception):
    """Root of every error pse-slam raises on purpose."""


class ConfigError(SlamError):
    """A configuration file or value is invalid."""


class DataError(SlamError):
    """An input file or dataset is missing or malformed. The message names the file and the problem."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}" if path is not None else problem)


class BadScanError(DataError):
    """One scan is unusable (truncated, empty, non-finite). A long run skips it and counts it."""


class GraphError(SlamError):
    """The pose graph was given a bad factor or pose, or cannot be solved. The message names the
    factor (e.g. "loop 40->12") or says what was wrong and what to do."""


class DependencyError(SlamError):
    """An optional dependency is missing; the message says what to install."""


class OutputError(SlamError):
    """A results file could not be written (disk full, permissions). What was written before stays."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        super().__init__(f"{path}: {problem}")
