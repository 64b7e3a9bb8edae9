"""The catalog filter language: one expression grammar for ``umi catalog filter --where`` and
``umi shard --where``, over an episode's catalog row and its QC flags (``schemas/catalog_v1.md``,
"Filter expressions", is the user's reference).

Grammar (keywords lower case; ``,`` is ``and``, kept from the first ``--where`` syntax)::

    expr       := or
    or         := and ("or" and)*
    and        := unary (("and" | ",") unary)*
    unary      := "not" unary | "(" expr ")" | call | comparison
    comparison := COLUMN OP value ("|" value)*          OP: >= <= > < = == !=
                | COLUMN "in" "(" value ("," value)* ")"
                | COLUMN "has" value ("|" value)*       (list columns: qc_flags)
    call       := ("flag" | "no_flag") "(" [value] ["," "severity" "=" value] ")"
    value      := NUMBER | WORD | 'text' | "text"       (backslash escapes a quote)

``COLUMN`` is an ``episodes.parquet`` column. Numeric columns take every operator, text ones
``= == != in``; ``|`` lists alternatives (``=`` any of them, ``!=`` none of them). On ``qc_flags``
(ingest's flags) ``=``/``has`` hold when a flag is in the list (``*``: any flag) and ``!=`` when
none is. A
comparison with an unknown (null) value is false, so an episode lacking a measure is filtered out.

``flag(NAME, severity=S)`` holds when ``umi qc detect`` flagged the episode with detector ``NAME``
(any detector when omitted or ``'*'``), of severity ``S`` when given. ``no_flag(...)`` holds when
the episode was checked by that detector and got no such flag: an episode never checked fails it
(``not flag(...)`` lets it pass). Flag names are those of :mod:`schemas.qc` (old names mapped).

Parsing never evaluates the text as code; errors are :class:`FilterError` naming the column
(1-based character position) and what was expected.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa

from schemas import catalog
from schemas import qc as Q
from schemas.catalog import EPISODE_COLUMNS
from schemas.errors import UserError

__all__ = [
    "FilterError",
    "EpisodeFacts",
    "Expr",
    "parse",
    "quote",
    "all_of",
    "QcIndex",
    "load_qc",
]

NUMERIC_COLUMNS = frozenset(
    f.name for f in EPISODE_COLUMNS if pa.types.is_integer(f.type) or pa.types.is_floating(f.type)
)
LIST_COLUMNS = frozenset(f.name for f in EPISODE_COLUMNS if pa.types.is_list(f.type))
COLUMNS = frozenset(EPISODE_COLUMNS.names)
SEVERITIES = ("error", "warning")
KEYWORDS = frozenset({"and", "or", "not", "in", "has"})
FUNCTIONS = ("flag", "no_flag")


class FilterError(UserError, ValueError):
    """A filter expression that does not parse; the message names the source and the column."""


@dataclass(frozen=True)
class EpisodeFacts:
    """What a filter sees of one episode: its catalog row, the rows of ``qc_flags.parquet`` for it
    (each with ``detector`` and ``severity``), and the detectors ``umi qc detect`` ran on it
    (``None``: never checked)."""

    row: Mapping[str, Any]
    flags: tuple[Mapping[str, Any], ...] = ()
    detectors_run: frozenset[str] | None = None


# -- Tokens ---------------------------------------------------------------------------------------
_WORD = r"[A-Za-z0-9_.:+\-/*@]+"
_TOKEN = re.compile(
    rf"\s*(?:(?P<str>'(?:[^'\\]|\\.)*'|\"(?:[^\"\\]|\\.)*\")|(?P<op>>=|<=|!=|==|>|<|=)"
    rf"|(?P<punct>[(),|])|(?P<word>{_WORD}))"
)


@dataclass(frozen=True)
class _Tok:
    kind: str  # "str" | "op" | "punct" | "word" | "end"
    text: str  # a string's value (unquoted), else the text as written
    pos: int  # 0-based offset in the expression


def _tokens(text: str, source: str) -> list[_Tok]:
    out, pos = [], 0
    while pos < len(text):
        if text[pos:].strip() == "":
            break
        m = _TOKEN.match(text, pos)
        if m is None or m.lastgroup is None:
            start = len(text) - len(text[pos:].lstrip())
            if text[start] in "'\"":
                raise _error(source, text, start, "unterminated string")
            raise _error(source, text, start, f"unexpected character {text[start]!r}")
        kind = m.lastgroup
        value = m.group(kind)
        if kind == "str":
            value = re.sub(r"\\(.)", r"\1", value[1:-1])
        out.append(_Tok(kind, value, m.start(kind)))
        pos = m.end()
    out.append(_Tok("end", "", len(text)))
    return out


def _error(source: str, text: str, pos: int, message: str) -> FilterError:
    return FilterError(f"{source}: column {pos + 1}: {message} (in {text!r})")


def quote(value: str) -> str:
    """``value`` as a filter literal (what ``umi catalog filter``'s options translate to)."""
    if re.fullmatch(_WORD, value) and value not in KEYWORDS:
        return value
    return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"


def _show(value: object) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return quote(value) if isinstance(value, str) else repr(value)


# -- Expression tree ------------------------------------------------------------------------------
class Expr:
    """A parsed filter; ``str()`` gives it back in canonical form."""

    def holds(self, facts: EpisodeFacts) -> bool:
        raise NotImplementedError

    def why_not(self, facts: EpisodeFacts) -> str:
        """Why it does not hold (for the drop account): itself, with what was found."""
        return str(self)

    def conjuncts(self) -> tuple[Expr, ...]:
        return (self,)

    def reasons(self, facts: EpisodeFacts) -> list[str]:
        """Why ``facts`` fails this filter, one entry per failed top-level condition (empty when
        it passes)."""
        return [c.why_not(facts) for c in self.conjuncts() if not c.holds(facts)]


@dataclass(frozen=True)
class Compare(Expr):
    column: str
    op: str  # >= <= > < = != in has
    values: tuple[float | str, ...]
    shown: tuple[str, ...]  # the values as written

    def __str__(self) -> str:
        if self.op == "in":
            return f"{self.column} in ({', '.join(self.shown)})"
        if self.op == "has":
            return f"{self.column} has {'|'.join(self.shown)}"
        return f"{self.column}{self.op}{'|'.join(self.shown)}"

    def holds(self, facts: EpisodeFacts) -> bool:
        value = facts.row.get(self.column)
        if value is None:
            return False  # unknown never passes: the episode is reported as filtered
        if self.column in LIST_COLUMNS:
            have = set(Q.canonical_flags(list(value)) or [])
            found = any(v in have or (v == "*" and bool(have)) for v in self.values)
            return not found if self.op == "!=" else found
        if self.op in ("=", "in"):
            return value in self.values
        if self.op == "!=":
            return value not in self.values
        bound = self.values[0]
        return bool(_COMPARE[self.op](value, bound))

    def why_not(self, facts: EpisodeFacts) -> str:
        value = facts.row.get(self.column)
        return f"{self} (is {'unknown' if value is None else _show(value)})"


_COMPARE: dict[str, Callable[[Any, Any], bool]] = {
    ">=": lambda a, b: a >= b,
    "<=": lambda a, b: a <= b,
    ">": lambda a, b: a > b,
    "<": lambda a, b: a < b,
}


@dataclass(frozen=True)
class Flagged(Expr):
    """``flag(...)`` (``negate`` False) or ``no_flag(...)``."""

    detector: str | None  # None: any detector
    severity: str | None
    negate: bool

    def __str__(self) -> str:
        args = [quote(self.detector)] if self.detector else []
        if self.severity:
            args.append(f"severity={quote(self.severity)}")
        return f"{'no_flag' if self.negate else 'flag'}({', '.join(args)})"

    def _matching(self, facts: EpisodeFacts) -> list[Mapping[str, Any]]:
        return [
            f
            for f in facts.flags
            if (self.detector is None or Q.canonical_flag(str(f["detector"])) == self.detector)
            and (self.severity is None or f["severity"] == self.severity)
        ]

    def _checked(self, facts: EpisodeFacts) -> bool:
        run = facts.detectors_run
        return run is not None and (self.detector is None or self.detector in run)

    def holds(self, facts: EpisodeFacts) -> bool:
        if self.negate:
            return self._checked(facts) and not self._matching(facts)
        return bool(self._matching(facts))

    def why_not(self, facts: EpisodeFacts) -> str:
        if self.negate and not self._checked(facts):
            what = f"by {self.detector}" if self.detector else "by `umi qc detect`"
            return f"{self} (never checked {what})"
        if self.negate:
            found = sorted({f"{f['detector']} ({f['severity']})" for f in self._matching(facts)})
            return f"{self} (flagged: {', '.join(found)})"
        return f"{self} (no such flag)"


@dataclass(frozen=True)
class Not(Expr):
    inner: Expr

    def __str__(self) -> str:
        return f"not {_group(self.inner)}"

    def holds(self, facts: EpisodeFacts) -> bool:
        return not self.inner.holds(facts)


@dataclass(frozen=True)
class And(Expr):
    parts: tuple[Expr, ...]

    def __str__(self) -> str:
        return " and ".join(_group(p) for p in self.parts)

    def holds(self, facts: EpisodeFacts) -> bool:
        return all(p.holds(facts) for p in self.parts)

    def conjuncts(self) -> tuple[Expr, ...]:
        return tuple(c for p in self.parts for c in p.conjuncts())


@dataclass(frozen=True)
class Or(Expr):
    parts: tuple[Expr, ...]

    def __str__(self) -> str:
        return " or ".join(_group(p) for p in self.parts)

    def holds(self, facts: EpisodeFacts) -> bool:
        return any(p.holds(facts) for p in self.parts)


@dataclass(frozen=True)
class Everything(Expr):
    """The empty filter."""

    def __str__(self) -> str:
        return ""

    def holds(self, facts: EpisodeFacts) -> bool:
        return True

    def conjuncts(self) -> tuple[Expr, ...]:
        return ()


def _group(e: Expr) -> str:
    return f"({e})" if isinstance(e, And | Or) else str(e)


def all_of(exprs: Iterable[Expr]) -> Expr:
    """Every one of ``exprs`` (the empty filter when there are none)."""
    parts = tuple(c for e in exprs for c in e.conjuncts())
    if not parts:
        return Everything()
    return parts[0] if len(parts) == 1 else And(parts)


# -- Parser ---------------------------------------------------------------------------------------
@dataclass
class _Parser:
    text: str
    source: str
    toks: list[_Tok] = field(default_factory=list)
    i: int = 0

    @property
    def tok(self) -> _Tok:
        return self.toks[self.i]

    def fail(self, message: str, tok: _Tok | None = None) -> FilterError:
        t = tok or self.tok
        found = "the end" if t.kind == "end" else repr(t.text)
        return _error(self.source, self.text, t.pos, f"{message}, found {found}")

    def is_(self, kind: str, text: str | None = None) -> bool:
        t = self.tok
        return t.kind == kind and (text is None or t.text == text)

    def take(self, kind: str, text: str | None = None, what: str = "") -> _Tok:
        if not self.is_(kind, text):
            raise self.fail(f"expected {what or repr(text)}")
        tok = self.tok
        self.i += 1
        return tok

    def parse(self) -> Expr:
        e = self.or_()
        if not self.is_("end"):
            raise self.fail("expected 'and', 'or', ',' or the end")
        return e

    def or_(self) -> Expr:
        parts = [self.and_()]
        while self.is_("word", "or"):
            self.i += 1
            parts.append(self.and_())
        return parts[0] if len(parts) == 1 else Or(tuple(parts))

    def and_(self) -> Expr:
        parts = [self.unary()]
        while self.is_("word", "and") or self.is_("punct", ","):
            self.i += 1
            parts.append(self.unary())
        return parts[0] if len(parts) == 1 else And(tuple(parts))

    def unary(self) -> Expr:
        if self.is_("word", "not"):
            self.i += 1
            return Not(self.unary())
        if self.is_("punct", "("):
            self.i += 1
            e = self.or_()
            self.take("punct", ")", "')'")
            return e
        name = self.take("word", what="a column, flag(...), no_flag(...), 'not' or '('")
        if name.text in KEYWORDS:
            raise self.fail("expected a column, not a keyword", name)
        if self.is_("punct", "("):
            return self.call(name)
        return self.comparison(name)

    def value(self, column: str | None) -> tuple[float | str, str]:
        tok = self.tok
        if tok.kind not in ("word", "str") or (tok.kind == "word" and tok.text in KEYWORDS):
            raise self.fail("expected a value")
        self.i += 1
        shown = tok.text if tok.kind == "word" else quote(tok.text)
        if column in NUMERIC_COLUMNS:
            try:
                return float(tok.text), shown
            except ValueError:
                raise _error(
                    self.source, self.text, tok.pos, f"{column} needs a number, got {tok.text!r}"
                ) from None
        text = tok.text
        if column in LIST_COLUMNS or column is None:
            text = Q.canonical_flag(text)
        return text, shown

    def comparison(self, col: _Tok) -> Expr:
        column = col.text
        if column not in COLUMNS:
            raise _error(
                self.source,
                self.text,
                col.pos,
                f"unknown column {column!r}; known: {', '.join(sorted(COLUMNS))}",
            )
        op_tok = self.tok
        if self.is_("word", "in"):
            self.i += 1
            self.take("punct", "(", "'('")
            vals = [self.value(column)]
            while self.is_("punct", ","):
                self.i += 1
                vals.append(self.value(column))
            self.take("punct", ")", "')' or ','")
            return Compare(column, "in", tuple(v for v, _ in vals), tuple(s for _, s in vals))
        if self.is_("word", "has"):
            if column not in LIST_COLUMNS:
                raise self.fail(f"'has' is for list columns ({', '.join(sorted(LIST_COLUMNS))})")
            op = "has"
            self.i += 1
        else:
            op = self.take("op", what="an operator (>= <= > < = != in has)").text
            op = "=" if op == "==" else op
        vals = [self.value(column)]
        while self.is_("punct", "|"):
            self.i += 1
            vals.append(self.value(column))
        if column not in NUMERIC_COLUMNS and op in _COMPARE:
            raise _error(
                self.source, self.text, op_tok.pos, f"{column} is text; use = != or in, not {op}"
            )
        if op in _COMPARE and len(vals) > 1:
            raise _error(self.source, self.text, op_tok.pos, f"{op} takes one value")
        return Compare(column, op, tuple(v for v, _ in vals), tuple(s for _, s in vals))

    def call(self, name: _Tok) -> Expr:
        if name.text not in FUNCTIONS:
            raise _error(
                self.source,
                self.text,
                name.pos,
                f"unknown function {name.text!r}; known: {', '.join(FUNCTIONS)}",
            )
        self.take("punct", "(")
        detector: str | None = None
        severity: str | None = None
        first = True
        while not self.is_("punct", ")"):
            if not first:
                self.take("punct", ",", "',' or ')'")
            tok = self.tok
            if tok.kind == "word" and self.toks[self.i + 1].text == "=":
                if tok.text != "severity":
                    raise self.fail(f"{name.text}() takes only severity=...")
                self.i += 2
                s_tok = self.tok
                severity = str(self.value(None)[0])
                if severity not in SEVERITIES:
                    raise _error(
                        self.source,
                        self.text,
                        s_tok.pos,
                        f"severity must be one of {', '.join(SEVERITIES)}, got {severity!r}",
                    )
            elif first:
                d = str(self.value(None)[0])
                if d != "*" and d not in Q.FLAG_NAMES:
                    raise _error(
                        self.source,
                        self.text,
                        tok.pos,
                        f"unknown QC flag {d!r}; known: {', '.join(Q.FLAG_NAMES)}",
                    )
                detector = None if d == "*" else d
            else:
                raise self.fail("expected severity=...")
            first = False
        self.take("punct", ")")
        return Flagged(detector, severity, name.text == "no_flag")


def parse(text: str | None, source: str = "--where") -> Expr:
    """Parse filter ``text`` (module docstring); ``source`` names it in errors. Empty text is the
    filter that keeps everything."""
    if text is None or not text.strip():
        return Everything()
    return _Parser(text, source, _tokens(text, source)).parse()


@dataclass(frozen=True)
class QcIndex:
    """The QC flags and checked detectors of every episode of one catalog folder."""

    flags: Mapping[str, tuple[Mapping[str, Any], ...]]
    detectors_run: Mapping[str, frozenset[str]]

    def facts(self, row: Mapping[str, Any]) -> EpisodeFacts:
        eid = str(row.get("episode_id"))
        return EpisodeFacts(row, self.flags.get(eid, ()), self.detectors_run.get(eid))


def load_qc(folder: Path) -> QcIndex:
    """What ``umi qc detect`` stored in ``folder`` (``qc_flags.parquet``, ``qc_episodes.parquet``;
    nothing when it never ran there)."""
    flags: dict[str, list[Mapping[str, Any]]] = {}
    for r in catalog.read_rows(folder / catalog.QC_FLAGS_FILE):
        flags.setdefault(str(r["episode_id"]), []).append(r)
    run = {
        str(r["episode_id"]): frozenset(Q.canonical_flag(d) for d in r["detectors"] or ())
        for r in catalog.read_rows(folder / catalog.QC_EPISODES_FILE)
    }
    return QcIndex({k: tuple(v) for k, v in flags.items()}, run)
