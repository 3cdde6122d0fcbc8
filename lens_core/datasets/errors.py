"""Errors raised by scene readers: each names the file, the line when there is one, and the problem."""

from __future__ import annotations

from pathlib import Path


class SceneError(ValueError):
    """Base class for scene reading and validation errors."""


class SceneFormatError(SceneError):
    """A scene file is malformed. The message reads `FILE:LINE: PROBLEM` (or `FILE: PROBLEM`)."""

    def __init__(self, path: str | Path, problem: str, line: int | None = None) -> None:
        self.path = str(path)
        self.line = line
        self.problem = problem
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {problem}")


class UnknownSceneFormatError(SceneError):
    """No reader recognises the path."""
