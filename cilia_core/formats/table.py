"""A sniffed table's body parsed once, straight from the file's bytes, into float columns.

Every trace is a table of numbers, so the body is read as float64 (8 bytes a cell; a
9 MB table held as Python strings took 182 MB). Only when some cell is not a finite
number is it read again, in chunks, to find the first such cell of each column; its
text, for the message, is cut out of the file's bytes.
"""

from __future__ import annotations

import csv
import io
import re
import warnings
from array import array
from dataclasses import dataclass, field

import numpy as np

from ..errors import CiliaInputError
from ._shared import DECIMAL_COMMA, MAX_COORDINATE, is_number, shorten

#: Tables of plain decimals up to this many cells (about 10 MB of text) are parsed without
#: pandas (:func:`_plain`); larger ones, and any other table, by pandas.
PLAIN_TABLE_CELLS = 1_000_000
#: Cells per chunk when a table with a bad cell is read again to find it.
CHUNK_CELLS = 100_000
#: Plain decimals ([+-] digits [. digits]) with at most 15 digits convert exactly alike in
#: numpy, Python and pandas; these are the characters of a table of them.
_PLAIN_CHARS = b"0123456789+-. \t,"
#: A plain decimal with more than 15 digits (at most one point among them).
_LONG_NUMBER = re.compile(r"(?:\d\.?){16}")


@dataclass
class Table:
    """A text table as float columns, with the file line of every data row."""

    source: str
    columns: list[str]
    values: np.ndarray  # (rows, columns) float64; NaN where a cell is not a number
    bad: dict[int, int]  # column → first row whose cell is not a finite number
    lines: np.ndarray  # file line number (1-based) of each row
    header: bool
    directives: dict
    sep: str | None = None
    text: bytes = b""  # the file's text, kept only to quote a bad cell
    row_starts: array = field(default_factory=lambda: array("q"))
    row_ends: array = field(default_factory=lambda: array("q"))

    @property
    def width(self) -> int:
        return len(self.columns)

    def release(self) -> None:
        """Drop the float block and the text once a reader has taken what it needs."""
        self.values = np.empty((0, self.width))
        self.text, self.row_starts, self.row_ends = b"", array("q"), array("q")

    def cell_text(self, i: int, j: int) -> str:
        """Row ``i``, column ``j`` as pandas reads it (blanks and double quotes removed)."""
        line = self.text[self.row_starts[i] : self.row_ends[i]].decode("utf-8")
        if self.sep is None:
            fields = line.split()
        else:  # quoted fields as pandas reads them ("1,5" is one field)
            try:
                fields = next(csv.reader([line], delimiter=self.sep, skipinitialspace=True), [])
            except csv.Error:  # e.g. a NUL byte: plain splitting still shows the cell
                fields = line.split(self.sep)
        return fields[j].strip() if j < len(fields) else ""


def _body(data: bytes, starts: array, ends: array) -> bytes:
    """The data rows joined by newlines: one slice when they are contiguous, as usual."""
    n = len(starts)
    contiguous = all(starts[i + 1] == ends[i] + 1 for i in range(n - 1))
    if contiguous:
        return data[starts[0] : ends[-1]]
    view, buf = memoryview(data), bytearray()
    for s, e in zip(starts, ends, strict=True):
        buf += view[s:e]
        buf += b"\n"
    return bytes(buf[:-1])


def _row_pattern(width: int, sep: str | None) -> re.Pattern[str]:
    """The whole body as ``width`` plain decimals a row, split as :func:`_plain` documents."""
    num = r"[+-]?+(?:\d++(?:\.\d*+)?+|\.\d++)"  # a plain decimal (possessive: no backtracking)
    if sep is None:
        row = rf"[ \t]*+{num}(?:[ \t]++{num}){{{width - 1}}}[ \t]*+"
    else:
        s = re.escape(sep)
        ws = "[" + "".join(c for c in " \t" if c != sep).replace("\t", r"\t") + "]*+"
        tail = "[" + re.escape(sep + " ") + "]*+"
        row = rf"{ws}{num}{ws}(?:{s}{ws}{num}{ws}){{{width - 1}}}{tail}"
    return re.compile(rf"{row}(?:\n{row})*+")


def _plain(body: bytes, n_rows: int, width: int, sep: str | None) -> np.ndarray | None:
    """The body as floats when every row is ``width`` plain decimals of at most 15 digits.

    Such cells convert to the same float64 in numpy, Python and pandas (correctly rounded),
    so pandas, whose import is a third of a second of a cold ``cilia fit`` (issue 15), is
    not needed. A row is what ``line.rstrip(sep + " ").split(sep)`` (``line.split()``
    without a separator) cuts into ``width`` fields, each a plain decimal between blanks;
    anything else (another character, an empty or extra field, a CR) returns None.
    """
    if sep not in (None, ",", "\t", " ") or n_rows < 1 or width < 1:
        return None
    if body.translate(None, _PLAIN_CHARS + b"\n") or body.count(b"\n") != n_rows - 1:
        return None
    text = body.decode("ascii")
    if _row_pattern(width, sep).fullmatch(text) is None or _LONG_NUMBER.search(text):
        return None
    if sep is not None and sep != " ":
        text = text.replace(sep, " ")
    values = np.fromstring(text, sep=" ")  # text mode: each number parsed as Python's float()
    if values.size != n_rows * width:  # the pattern admits no other count; never trust it blindly
        return None
    return values.reshape(n_rows, width)


def _read_csv(body: bytes, sep: str | None, **kwargs):
    import pandas as pd

    common = dict(sep=r"\s+" if sep is None else sep, header=None, skipinitialspace=True, index_col=False,
                  engine="c", na_filter=False)
    return pd.read_csv(io.BytesIO(body), **common, **kwargs)


def _fast(body: bytes, sep: str | None) -> np.ndarray | None:
    """The body as one float64 array when every cell is a finite number, else None."""
    try:
        values = _read_csv(body, sep, dtype=np.float64).to_numpy()
    except Exception:  # some cell is not a number (pandas raises many types)
        return None
    return values if np.isfinite(values).all() else None


def _located(body: bytes, sep: str | None, n_rows: int, width: int, source: str
             ) -> tuple[np.ndarray, dict[int, int]]:
    """Floats (NaN where a cell is not a number) and the first bad row of each column, in chunks."""
    import pandas as pd

    values = np.full((n_rows, width), np.nan)
    bad: dict[int, int] = {}
    r0, n_cols = 0, width
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for chunk in _read_csv(body, sep, keep_default_na=False, chunksize=max(1, CHUNK_CELLS // width)):
                m = len(chunk)
                n_cols = min(n_cols, chunk.shape[1])  # fewer when quotes hide separators
                for j in range(min(chunk.shape[1], width)):
                    col = chunk.iloc[:, j]
                    if col.dtype.kind in "fiu":
                        v = col.to_numpy(float)
                    else:  # text (or True/False): as the cell reads
                        v = pd.to_numeric(col.astype(str).str.strip(), errors="coerce").to_numpy(float)
                    values[r0 : r0 + m, j] = v
                    if j not in bad:
                        nonfinite = ~np.isfinite(v)
                        if nonfinite.any():
                            bad[j] = r0 + int(np.argmax(nonfinite))
                r0 += m
    except Exception as exc:  # pandas raises many types; name the file
        raise CiliaInputError(f"{source}: cannot be read as a table ({shorten(str(exc), 120)})") from None
    return values[:, :n_cols], {j: i for j, i in bad.items() if j < n_cols}


def parse_body(
    data: bytes, starts: array, ends: array, *, source: str, columns: list[str], lines: np.ndarray,
    header: bool, directives: dict, sep: str | None,
) -> Table:
    """Parse the checked data rows (offsets into ``data``) once into a :class:`Table`."""
    width = len(columns)
    n_rows = len(starts)
    body = _body(data, starts, ends)
    values = _plain(body, n_rows, width, sep) if n_rows * width <= PLAIN_TABLE_CELLS else None
    bad: dict[int, int] = {}
    if values is None:
        values = _fast(body, sep)
    if values is None:
        values, bad = _located(body, sep, n_rows, width, source)
    del body
    values = values[:, :width]
    columns = columns[: values.shape[1]]
    if not bad:  # nothing to quote: the text can go now
        data, starts, ends = b"", array("q"), array("q")
    return Table(source, columns, values, bad, lines, header, directives, sep, data, starts, ends)


def numeric(table: Table, col: str, label: str | None = None) -> np.ndarray:
    """A column as floats; the first empty, non-numeric or non-finite cell is an error."""
    label = label or col
    j = table.columns.index(col)
    if j in table.bad:
        i = table.bad[j]
        text = table.cell_text(i, j)
        where = f"{table.source}, line {table.lines[i]}, column {label!r}"
        if text == "":
            raise CiliaInputError(f"{where}: empty value")
        if DECIMAL_COMMA.match(text):
            raise CiliaInputError(f"{where}: {text!r} uses a decimal comma; use a decimal point")
        if is_number(text):
            raise CiliaInputError(f"{where}: NaN or infinite value {text!r}")
        raise CiliaInputError(f"{where}: {text!r} is not a number")
    return table.values[:, j]


def check_coordinates(table: Table, cols: dict[str, np.ndarray]) -> None:
    for label, v in cols.items():
        big = np.abs(v) > MAX_COORDINATE
        if big.any():
            i = int(np.argmax(big))
            raise CiliaInputError(
                f"{table.source}, line {table.lines[i]}: {label} = {v[i]:g} is far too large "
                f"for a cilium trace (|{label}| > {MAX_COORDINATE:g}); likely wrong units "
                "(nm or m?) or a corrupt file"
            )


def integer_column(table: Table, col: str, label: str) -> np.ndarray:
    v = numeric(table, col, label)
    frac = np.abs(v - np.round(v)) > 1e-9
    if frac.any():
        i = int(np.argmax(frac))
        raise CiliaInputError(
            f"{table.source}, line {table.lines[i]}: {label} must be a whole number, "
            f"got {v[i]:g}"
        )
    return np.round(v).astype(np.int64)
