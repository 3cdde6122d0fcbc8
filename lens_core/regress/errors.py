"""The one error type of the regressor package: a file, field or input and what is wrong with it."""

from __future__ import annotations

from pathlib import Path


class RegressError(ValueError):
    """Bad input to the pose regressor (a checkpoint, weights file, scene or image); names it and the problem."""

    def __init__(self, where: str | Path, problem: str) -> None:
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")
