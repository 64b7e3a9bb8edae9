"""Reading typed fields out of a parsed JSON object, every error naming the file and the field.

The records' ``from_json`` methods (``schemas.stats``, ``schemas.shard_manifest``) read through a
:class:`Fields`; a wrong or missing value raises the record's own error class with a message
``"{file}: field 'a.b[2].c': expected ..."``, so a user knows what to fix where.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from os import PathLike
from pathlib import Path
from typing import NoReturn

__all__ = ["Fields", "read_json_object"]

_MISSING = object()


def read_json_object(path: str | PathLike[str], error: type[Exception], what: str) -> object:
    """The parsed JSON of ``path``; ``error`` (naming the file, line) when unreadable or not JSON."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{p}: no {what}") from None
    except OSError as exc:
        raise error(f"{p}: cannot read {what}: {exc}") from None
    except UnicodeDecodeError as exc:  # damaged, or not a text file at all
        raise error(f"{p}: not UTF-8 text (byte {exc.start}), so no {what} JSON") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{p}: line {exc.lineno}: not valid JSON: {exc.msg}") from None


class Fields:
    """One JSON object at ``where`` (a dotted path, ``""`` at the top) of ``file``."""

    def __init__(
        self, doc: object, file: str | PathLike[str], error: type[Exception], where: str = ""
    ) -> None:
        self.file, self.error, self.where = str(file), error, where
        if not isinstance(doc, Mapping):
            self.fail("", f"expected a JSON object, got {type(doc).__name__}")
        self.doc: Mapping[str, object] = doc

    def path(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str, message: str) -> NoReturn:
        field = self.path(key) if key else self.where
        loc = f"field '{field}': " if field else ""
        raise self.error(f"{self.file}: {loc}{message}")

    def has(self, key: str) -> bool:
        return key in self.doc

    def get(self, key: str, default: object = _MISSING) -> object:
        if key not in self.doc:
            if default is _MISSING:
                self.fail(key, "missing")
            return default
        return self.doc[key]

    def text(self, key: str, default: object = _MISSING) -> str:
        v = self.get(key, default)
        if not isinstance(v, str):
            self.fail(key, f"expected a string, got {v!r}")
        return v

    def opt_text(self, key: str) -> str | None:
        v = self.get(key, None)
        if v is not None and not isinstance(v, str):
            self.fail(key, f"expected a string or null, got {v!r}")
        return v

    def integer(self, key: str, default: object = _MISSING, minimum: int | None = 0) -> int:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(key, f"expected an integer, got {v!r}")
        if minimum is not None and v < minimum:
            self.fail(key, f"expected an integer >= {minimum}, got {v}")
        return v

    def flag(self, key: str) -> bool:
        v = self.get(key)
        if not isinstance(v, bool):
            self.fail(key, f"expected true or false, got {v!r}")
        return v

    def number(self, key: str) -> float:
        v = self.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self.fail(key, f"expected a finite number, got {v!r}")
        return v

    def numbers(
        self, key: str, n: int | None = None, default: object = _MISSING
    ) -> tuple[float, ...]:
        """A list of finite numbers (``n`` of them when given), kept as written (ints stay ints)."""
        v = self.get(key, default)
        if v is None and default is None:
            return ()
        size = f"{n} " if n is not None else ""
        if not isinstance(v, list) or (n is not None and len(v) != n):
            self.fail(key, f"expected a list of {size}finite numbers")
        out: list[float] = []
        for x in v:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                self.fail(key, f"expected a list of {size}finite numbers, got {x!r} in it")
            out.append(x)
        return tuple(out)

    def texts(self, key: str, default: object = _MISSING) -> tuple[str, ...]:
        v = self.get(key, default)
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            self.fail(key, "expected a list of strings")
        return tuple(v)

    def counts(self, key: str, default: object = _MISSING) -> dict[str, int]:
        """An object of name -> integer >= 0 (e.g. frames dropped by reason)."""
        v = self.get(key, default)
        if not isinstance(v, Mapping) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in v.values()
        ):
            self.fail(key, "expected an object of name -> integer >= 0")
        return dict(v)

    def obj(self, key: str) -> Fields:
        return Fields(self.get(key), self.file, self.error, self.path(key))

    def objs(self, key: str, default: object = _MISSING) -> list[Fields]:
        v = self.get(key, default)
        if not isinstance(v, list):
            self.fail(key, "expected a list")
        return [Fields(x, self.file, self.error, f"{self.path(key)}[{i}]") for i, x in enumerate(v)]
