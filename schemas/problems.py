"""How every validator in the project reports bad input: all problems at once, each located."""

from __future__ import annotations

from dataclasses import dataclass

from schemas.errors import UserError


@dataclass(frozen=True)
class Problem:
    """One thing wrong with one input.

    ``where`` is a line number (``"line 12"``), a JSON path (``"$.trackers[1].role"``) or a frame
    (``"frame 301"``); ``field`` is the column or key concerned, or ``""``.
    """

    file: str
    where: str
    field: str
    message: str

    def __str__(self) -> str:
        loc = ", ".join(
            part for part in (self.where, f"field '{self.field}'" if self.field else "") if part
        )
        return f"{self.file}: {loc}: {self.message}" if loc else f"{self.file}: {self.message}"


class ValidationError(UserError, ValueError):
    """Raised with every :class:`Problem` found, so a user fixes them in one pass."""

    def __init__(self, problems: list[Problem]):
        self.problems = list(problems)
        head = f"{len(self.problems)} problem(s):"
        super().__init__("\n".join([head, *(f"  - {p}" for p in self.problems)]))
