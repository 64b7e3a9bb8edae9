"""Reading a raw-session CSV: the shared machinery behind the readers of :mod:`schemas.raw_logs`.

Splits a file into header and data lines, finds columns by name, parses them (a vectorised fast
path for clean files, a per-value slow path that reports every bad value) and collects the
Problems of one file sorted by line.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.problems import Problem

_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1


def _empty(dtype: type, *shape: int) -> np.ndarray:
    return np.zeros((0, *shape), dtype=dtype)


class _Report:
    """Collects problems of one file; row problems come out sorted by line."""

    def __init__(self, file: str):
        self.file = file
        self._items: list[tuple[int, int, Problem]] = []

    def add(self, line: int | None, column: str, message: str) -> None:
        where = f"line {line}" if line else ""
        key = line or 0
        self._items.append((key, len(self._items), Problem(self.file, where, column, message)))

    def problems(self) -> list[Problem]:
        return [p for _, _, p in sorted(self._items, key=lambda item: item[:2])]


@dataclass
class _Raw:
    """A CSV file split into its header and data lines."""

    header: list[str] | None
    header_line: int
    lines: list[str]
    linenos: np.ndarray  # int64, aligned with lines


def _split_file(path: Path, report: _Report) -> _Raw:
    try:
        data = path.read_bytes()
    except OSError as exc:
        report.add(None, "", f"cannot read file: {exc.strerror or exc}")
        return _Raw(None, 0, [], _empty(np.int64))
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        report.add(line, "", "not valid UTF-8 (undecodable bytes replaced)")
        text = data.decode("utf-8", errors="replace")
    text = text.removeprefix("\ufeff").replace("\r\n", "\n")
    header: list[str] | None = None
    header_line = 0
    lines: list[str] = []
    linenos: list[int] = []
    for i, ln in enumerate(text.split("\n"), 1):
        s = ln.strip()
        if not s or s[0] == "#":
            continue
        if header is None:
            header, header_line = [h.strip() for h in s.split(",")], i
        else:
            lines.append(ln)
            linenos.append(i)
    if header is None:
        report.add(None, "", "file has no header row (empty, or only comments)")
    return _Raw(header, header_line, lines, np.asarray(linenos, dtype=np.int64))


def _check_header(raw: _Raw, required: Sequence[str], report: _Report) -> dict[str, int] | None:
    """Column name -> index, or None (and a Problem) when a required column is absent."""
    if raw.header is None:
        return None
    names = raw.header
    ok = True
    dups = sorted({n for n in names if names.count(n) > 1})
    if dups:
        report.add(raw.header_line, ",".join(dups), f"header names column(s) twice: {dups}")
        ok = False
    missing = [c for c in required if c not in names]
    if missing:
        hint = " (the file seems to have no header row)" if names[0].lstrip("+-").isdigit() else ""
        report.add(
            raw.header_line,
            ",".join(missing),
            f"header is missing column(s) {', '.join(missing)}: expected {','.join(required)}, "
            f"got {','.join(names)}{hint}",
        )
        ok = False
    return {n: names.index(n) for n in names} if ok else None


# Column kinds: how a field is parsed, and what the message says it should have been.
_INT, _FLOAT, _STR = "int", "float", "str"
_EXPECTED = {_INT: "an integer", _FLOAT: "a number", _STR: "a value"}


def _convert(strs: Sequence[str], kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse one column: (values, bad mask). A vectorised try first, per value only on failure."""
    n = len(strs)
    bad = np.zeros(n, dtype=bool)
    if kind == _STR:
        return np.array([s.strip() for s in strs], dtype=str).reshape(n), bad
    conv, dtype = (int, np.int64) if kind == _INT else (float, np.float64)
    try:
        return np.fromiter(map(conv, strs), dtype, count=n), bad
    except (ValueError, OverflowError):
        pass
    out = np.zeros(n, dtype=dtype)
    for i, s in enumerate(strs):
        try:
            v = conv(s)
        except ValueError:
            bad[i] = True
            continue
        if kind == _INT and not _INT64_MIN <= v <= _INT64_MAX:
            bad[i] = True
            continue
        out[i] = v
    return out, bad


def _parse_rows(
    raw: _Raw,
    index: dict[str, int],
    kinds: dict[str, str],
    report: _Report,
    expected: dict[str, str] | None = None,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Parse the named columns of every data line: (column values, kept positions in raw.lines).

    Lines with the wrong number of fields or an unparsable value are dropped and reported.
    ``expected`` overrides the "should have been" wording per column (e.g. flags: "0 or 1").
    """
    expected = expected or {}
    names = list(kinds)
    n = len(raw.lines)
    ncols = len(raw.header or ())
    if n == 0:
        empty = {c: _convert([], kinds[c])[0] for c in names}
        return empty, _empty(np.int64)
    commas = np.fromiter((ln.count(",") for ln in raw.lines), np.int64, count=n)
    if (commas == ncols - 1).all() and _STR not in kinds.values():
        # Fast path for clean files: numpy's C parser. Any bad value sends us to the slow path,
        # which finds and reports every bad value.
        dtype = [(c, np.int64 if kinds[c] == _INT else np.float64) for c in names]
        try:
            arr = np.loadtxt(
                raw.lines,
                delimiter=",",
                comments=None,
                dtype=dtype,
                usecols=[index[c] for c in names],
                ndmin=1,
            )
        except (ValueError, OverflowError):
            pass
        else:
            return {c: np.ascontiguousarray(arr[c]) for c in names}, np.arange(n, dtype=np.int64)

    rows = [ln.split(",") for ln in raw.lines]
    good = np.flatnonzero(commas == ncols - 1)
    for i in np.flatnonzero(commas != ncols - 1):
        report.add(
            int(raw.linenos[i]),
            "",
            f"expected {ncols} comma-separated values (as the header at line {raw.header_line}), "
            f"got {commas[i] + 1}",
        )
    columns = list(zip(*(rows[i] for i in good), strict=True)) if len(good) else []
    values: dict[str, np.ndarray] = {}
    bad_any = np.zeros(len(good), dtype=bool)
    for c in names:
        strs = columns[index[c]] if columns else ()
        vals, bad = _convert(strs, kinds[c])
        for j in np.flatnonzero(bad):
            s = strs[j].strip()
            got = repr(s) if s else "an empty value"
            report.add(
                int(raw.linenos[good[j]]),
                c,
                f"expected {expected.get(c, _EXPECTED[kinds[c]])}, got {got}",
            )
        values[c] = vals
        bad_any |= bad
    keep = ~bad_any
    return {c: v[keep] for c, v in values.items()}, good[keep]


def _time_order_counts(t: np.ndarray) -> tuple[int, int]:
    d = np.diff(t)
    return int(np.count_nonzero(d == 0)), int(np.count_nonzero(d < 0))


def _check_flags(
    values: dict[str, np.ndarray], lines: np.ndarray, columns: Sequence[str], report: _Report
) -> np.ndarray:
    """bool mask of rows whose 0/1 columns hold 0 or 1; the others reported."""
    ok = np.ones(len(lines), dtype=bool)
    for c in columns:
        v = values[c]
        bad = (v != 0) & (v != 1)
        for i in np.flatnonzero(bad):
            report.add(int(lines[i]), c, f"expected 0 or 1, got {v[i]}")
        ok &= ~bad
    return ok
