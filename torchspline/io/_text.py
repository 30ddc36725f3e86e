"""Reading text input files: gzip detection, UTF-8 checks, and numeric tables that remember their lines.

Every reader of :mod:`torchspline.io` goes through :func:`read_text`, so every input may be gzip-compressed
(recognised by its magic bytes, whatever its name) and every failure names the file and the line.

Tables are parsed by ``numpy.loadtxt`` (the fast path, about 0.07 s for 180,000 rows of 8 columns) and,
only when that fails, again row by row in Python, to say exactly which line and column is wrong.
"""

from __future__ import annotations

import gzip
import os
import zlib
from collections.abc import Sequence
from decimal import ROUND_HALF_EVEN, Context, Decimal, InvalidOperation
from typing import Literal

import numpy as np

from .errors import InputFileError

__all__ = ["Column", "Rows", "Table", "display_name", "read_text", "split_rows", "parse_table", "decimal_seconds_to_ns"]

PathLike = str | os.PathLike[str]
Kind = Literal["int", "float", "decimal"]
Column = tuple[str, Kind]
"""A column's name (used in messages) and kind: ``"int"`` (int64), ``"float"`` (float64, finite) or
``"decimal"`` (kept as text, for exact conversion)."""

_GZIP_MAGIC = b"\x1f\x8b"
_INT64 = np.iinfo(np.int64)
# Width of the text fields numpy reads "decimal" columns into; a longer field goes to the slow path.
_DECIMAL_WIDTH = 64
# Enough digits that scaling seconds to nanoseconds never rounds an int64-sized value.
_DECIMAL_CONTEXT = Context(prec=60)


def display_name(path: PathLike) -> str:
    """The file as messages name it: the path as the caller gave it."""
    return os.fsdecode(path)


def read_text(path: PathLike) -> str:
    """The text of a plain or gzip-compressed UTF-8 file.

    Args:
        path: the file; it is gzip-decompressed when it starts with the gzip magic bytes ``1f 8b``.

    Returns:
        The decoded text, without a UTF-8 byte-order mark.

    Raises:
        InputFileError: a missing or unreadable file, an empty file, a corrupt gzip stream, a NUL byte
            (a binary file) or bytes that are not UTF-8, the last two with their line.
    """
    name = display_name(path)
    try:
        with open(path, "rb") as file:
            data = file.read()
    except FileNotFoundError:
        raise InputFileError(name, "no such file") from None
    except IsADirectoryError:
        raise InputFileError(name, "is a directory, not a file") from None
    except OSError as error:
        raise InputFileError(name, f"cannot be read: {error.strerror or error}") from None
    if not data:
        raise InputFileError(name, "is empty")
    if data.startswith(_GZIP_MAGIC):
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as error:
            raise InputFileError(name, f"is not a valid gzip file: {error}") from None
        if not data:
            raise InputFileError(name, "is empty (an empty gzip stream)")
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):  # before the NUL test, which UTF-16 text fails too
        raise InputFileError(name, "is UTF-16 text (it starts with a UTF-16 byte-order mark); expected UTF-8 or ASCII: save it as UTF-8")
    nul = data.find(b"\0")
    if nul >= 0:
        raise InputFileError(name, "is a binary file, not text: it contains a NUL byte", line=data.count(b"\n", 0, nul) + 1)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        line = data.count(b"\n", 0, error.start) + 1
        raise InputFileError(name, f"is not UTF-8 text: byte 0x{data[error.start]:02x} cannot be decoded", line=line) from None
    return text.removeprefix("\ufeff")


class Rows:
    """The data rows of a text file: every line but blank ones and comments (first non-blank ``#``).

    Attributes:
        name: the file, for messages.
        text: the rows, ``R`` strings.
        lines: the 1-based line of each row, int64 ``(R,)``.
    """

    def __init__(self, name: str, text: list[str], lines: np.ndarray) -> None:
        self.name = name
        self.text = text
        self.lines = lines

    def error(self, row: int, reason: str) -> InputFileError:
        """An :class:`InputFileError` on the line of ``row`` (0-based)."""
        return InputFileError(self.name, reason, line=int(self.lines[row]))


def _is_skipped(line: str) -> bool:
    stripped = line.lstrip()
    return not stripped or stripped[0] == "#"


def split_rows(text: str, name: str) -> Rows:
    """The data rows of ``text``; an :class:`InputFileError` if there are none."""
    # Lines as editors and read_text's messages count them: str.splitlines would also split at form
    # feeds and Unicode separators.
    if "\r" in text and "\n" not in text:  # classic Mac OS line ends
        text = text.replace("\r", "\n")
    lines = text.split("\n")
    if lines[-1] == "":
        lines.pop()
    if "\r" in text:
        lines = [line.removesuffix("\r") for line in lines]
    # Data lines nearly always start with a digit: only the others need the full test.
    skipped = [i for i, line in enumerate(lines) if not line[:1].isdigit() and _is_skipped(line)]
    if len(skipped) == len(lines):
        raise InputFileError(name, "has no data rows, only blank lines or comments starting with '#'")
    if not skipped:
        return Rows(name, lines, np.arange(1, len(lines) + 1))
    rows: list[str] = []
    start = 0
    for index in skipped:
        rows.extend(lines[start:index])
        start = index + 1
    rows.extend(lines[start:])
    return Rows(name, rows, np.delete(np.arange(1, len(lines) + 1), skipped))


class Table:
    """Parsed columns of a :class:`Rows`.

    Attributes:
        rows: the rows parsed, for their lines.
        columns: the column names in file order.
        values: each column, int64, float64 (finite) or text (``"decimal"`` columns), ``(R,)``.
    """

    def __init__(self, rows: Rows, columns: Sequence[str], values: dict[str, np.ndarray]) -> None:
        self.rows = rows
        self.columns = tuple(columns)
        self.values = values

    def __getitem__(self, column: str) -> np.ndarray:
        return self.values[column]

    def __len__(self) -> int:
        return len(self.rows.text)

    def column_number(self, column: str) -> int:
        """The 1-based position of ``column`` in the file."""
        return self.columns.index(column) + 1

    def error(self, row: int, reason: str) -> InputFileError:
        """An :class:`InputFileError` on the line of ``row`` (0-based)."""
        return self.rows.error(row, reason)

    def check_increasing(self, column: str, *, strict: bool, unit: str = "ns") -> None:
        """Raise an :class:`InputFileError` on the first row whose value in ``column`` is not greater than
        (``strict``) or not less than (otherwise) the one before."""
        t = self.values[column]
        # Comparison, not np.diff: a difference of int64 timestamps can overflow.
        wrong = t[1:] <= t[:-1] if strict else t[1:] < t[:-1]
        bad = np.flatnonzero(wrong)
        if bad.size:
            row = int(bad[0]) + 1
            order = "strictly increasing" if strict else "non-decreasing"
            raise self.error(
                row,
                f"timestamps must be {order}, got {t[row]} {unit} after {t[row - 1]} {unit} on line {self.rows.lines[row - 1]}",
            )


def _describe(columns: Sequence[Column], extra_columns: bool) -> str:
    names = ", ".join(name for name, _ in columns)
    return f"{'at least ' if extra_columns else ''}{len(columns)} numeric columns ({names})"


def _parse_field(field: str, kind: Kind) -> int | float | str:
    """One field as its kind; ValueError when it is not one."""
    text = field.strip()
    # Python's int() and float() take underscores and non-ASCII digits, numpy does not: neither does this.
    if not text or "_" in text or not text.isascii():
        raise ValueError(text)
    if kind == "int":
        value = int(text)
        if not _INT64.min <= value <= _INT64.max:
            raise ValueError(text)
        return value
    if kind == "float":
        return float(text)
    Decimal(text)  # only to raise InvalidOperation on what is not a decimal number
    return text


def _parse_slowly(rows: Rows, columns: Sequence[Column], delimiter: str | None, extra_columns: bool) -> list[list]:
    """Parse row by row; raise on the first bad row, naming its line and column."""
    expected = _describe(columns, extra_columns)
    count = len(columns)
    parsed: list[list] = [[] for _ in columns]
    kinds = {"int": "an integer (int64)", "float": "a number", "decimal": "a decimal number"}
    for row, line in enumerate(rows.text):
        fields = line.split(delimiter)
        if delimiter is not None and len(fields) > count and not fields[-1].strip():
            fields.pop()  # one trailing delimiter, as spreadsheets write: no column after it
        if len(fields) < count or (len(fields) > count and not extra_columns):
            raise rows.error(row, f"expected {expected}, got {len(fields)}")
        for index, ((name, kind), field) in enumerate(zip(columns, fields)):
            try:
                value = _parse_field(field, kind)
            except (ValueError, InvalidOperation):
                # A first row whose first field has no digit is most likely a header without its '#'.
                header = row == 0 and not any(c.isdigit() for c in fields[0])
                hint = " (a header line must start with '#')" if header else ""
                raise rows.error(row, f"column {index + 1} ({name}) must be {kinds[kind]}, got {field.strip()!r}{hint}") from None
            parsed[index].append(value)
    return parsed


def parse_table(rows: Rows, columns: Sequence[Column], *, delimiter: str | None, extra_columns: bool = False) -> Table:
    """Parse the rows as the given columns.

    Args:
        rows: from :func:`split_rows`.
        columns: the leading columns of every row.
        delimiter: ``","``, or None for runs of whitespace.
        extra_columns: allow (and ignore) columns after the given ones.

    Returns:
        The table; float columns are finite.

    Raises:
        InputFileError: a row with too few (or, without ``extra_columns``, too many) columns, a field that
            is not of its column's kind, or a non-finite number, on its line.
    """
    dtype = np.dtype([(name, {"int": np.int64, "float": np.float64, "decimal": f"U{_DECIMAL_WIDTH}"}[kind]) for name, kind in columns])
    names = [name for name, _ in columns]
    try:
        array = np.loadtxt(
            rows.text,
            dtype=dtype,
            delimiter=delimiter,
            comments=None,
            usecols=range(len(columns)) if extra_columns else None,
            ndmin=1,
        )
        values = {name: np.ascontiguousarray(array[name]) for name in names}
        for name, kind in columns:
            if kind == "decimal" and np.char.str_len(values[name]).max() >= _DECIMAL_WIDTH:
                raise ValueError("a decimal field may have been truncated")
    except ValueError:
        parsed = _parse_slowly(rows, columns, delimiter, extra_columns)
        values = {
            name: np.array(column, dtype=object if kind == "decimal" else dtype[name]) for (name, kind), column in zip(columns, parsed)
        }
    table = Table(rows, names, values)
    floats = [name for name, kind in columns if kind == "float"]
    if floats:
        finite = np.isfinite(np.stack([values[name] for name in floats], axis=-1))
        if not finite.all():
            row = int(np.flatnonzero(~finite.all(axis=-1))[0])
            name = floats[int(np.flatnonzero(~finite[row])[0])]
            raise table.error(row, f"column {table.column_number(name)} ({name}) must be finite, got {values[name][row]}")
    return table


def decimal_seconds_to_ns(text: str) -> int:
    """Exact integer nanoseconds of a decimal number of seconds, rounded half to even below 1 ns.

    Raises:
        ValueError: ``text`` is not a finite decimal number or its nanoseconds leave int64.

    Example:
        >>> decimal_seconds_to_ns("1403715274.30214")
        1403715274302140000
    """
    text = str(text)
    stripped = text.strip()
    if "_" in stripped or not stripped.isascii():
        raise ValueError(f"not a decimal number: {text!r}")
    try:
        seconds = Decimal(stripped)
    except InvalidOperation:
        raise ValueError(f"not a decimal number: {text!r}") from None
    if not seconds.is_finite():
        raise ValueError(f"not a finite number: {text!r}")
    if seconds and seconds.adjusted() > 30:  # 1e31 s and beyond: the scaling itself would overflow (1e999999 did)
        raise ValueError(f"{text!r} s is outside the int64 range of nanoseconds")
    ns = int(seconds.scaleb(9, _DECIMAL_CONTEXT).to_integral_value(ROUND_HALF_EVEN, _DECIMAL_CONTEXT))
    if not _INT64.min <= ns <= _INT64.max:
        raise ValueError(f"{text!r} s is outside the int64 range of nanoseconds")
    return ns
