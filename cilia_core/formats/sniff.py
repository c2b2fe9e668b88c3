"""Bytes of a regular file → text → the shape of its table, in one pass over the lines.

The sniffer decides what the file is (binary, zip, encoding), where its data rows are,
their separator and header, and checks every row's field count; the body is then parsed
once, straight from the bytes, by :func:`.table.parse_body`. No line is kept as a Python
string: a row is a pair of offsets into the file's bytes.
"""

from __future__ import annotations

import codecs
import os
import re
import stat
from array import array
from pathlib import Path

import numpy as np

from ..errors import CiliaInputError
from ._shared import DECIMAL_COMMA, MAX_COLUMNS, MAX_ROWS, is_number, shorten
from .table import Table, parse_body

_DIRECTIVE = re.compile(r"^#\s*(units|wall_angle|y_axis|fps)\s*[:=]\s*(\S+)", re.IGNORECASE)
#: Longest line, in characters (a trace line has at most MAX_COLUMNS short fields).
MAX_LINE = 100 * MAX_COLUMNS


def kind_of(mode: int) -> str:
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISFIFO(mode):
        return "a pipe (FIFO)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def read_bounded(path: Path, max_bytes: int, source: str) -> bytes:
    """The bytes of a *regular* file, at most ``max_bytes`` of them.

    Opened non-blocking and checked with ``fstat`` on the open descriptor, so a FIFO
    with no writer, ``/dev/zero`` or a symlink to either is refused instead of hanging
    or filling memory (their ``st_size`` is 0), and a file that grows while it is read
    stops at the limit.
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise CiliaInputError(f"{source}: cannot be opened ({exc.strerror})") from None
    with os.fdopen(fd, "rb", buffering=0) as fh:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise CiliaInputError(f"{source}: {kind_of(st.st_mode)}, not a trace file; only "
                                  "regular files are read")
        if st.st_size > max_bytes:
            raise CiliaInputError(
                f"{source}: {st.st_size / 1e6:.1f} MB, over the limit of {max_bytes / 1e6:g} MB "
                "(max_bytes); is this really a trace?"
            )
        # Ask for what fstat reports (+1 to see growth), not for max_bytes: a 50 MB buffer
        # per read would be the largest allocation of a small load.
        raw = fh.read(st.st_size + 1)
        if len(raw) > st.st_size:  # it grew while being read: read on, up to the limit
            raw += fh.read(max_bytes + 1 - len(raw))
    if len(raw) > max_bytes:
        raise CiliaInputError(f"{source}: more than the limit of {max_bytes / 1e6:g} MB (max_bytes)")
    return raw


_MAGIC = {
    b"\x89PNG": "a PNG image",
    b"II*\x00": "a TIFF image",
    b"MM\x00*": "a TIFF image",
    b"%PDF": "a PDF document",
    b"\xd0\xcf\x11\xe0": "an old Excel/Office file",
    b"\xff\xd8\xff": "a JPEG image",
}


def _is_utf8(raw: bytes) -> bool:
    """Whether ``raw`` is valid UTF-8, checked in 1 MB pieces (no copy of the whole text)."""
    dec = codecs.getincrementaldecoder("utf-8")()
    view = memoryview(raw)
    try:
        for i in range(0, len(raw), 1 << 20):
            dec.decode(view[i : i + (1 << 20)], final=False)
        dec.decode(b"", final=True)
    except UnicodeDecodeError:
        return False
    return True


def decode(raw: bytes, source: str) -> bytes:
    """Bytes → UTF-8 bytes without BOM, refusing binary files with a message that says what was given."""
    if not raw or raw.isspace():  # what raw.strip() == b"" says, without copying the file
        raise CiliaInputError(f"{source}: the file is empty")
    if raw.startswith((b"\xff\xfe\x00\x00", b"\x00\x00\xfe\xff")):  # UTF-32 with a BOM
        try:
            return raw.decode("utf-32").encode("utf-8")
        except UnicodeDecodeError:
            raise CiliaInputError(f"{source}: damaged UTF-32 text") from None
    if raw.startswith(b"PK\x03\x04") or raw.startswith(b"PK\x05\x06"):
        raise CiliaInputError(
            f"{source}: a damaged or truncated zip archive (its directory at the end is "
            "missing); upload the whole .zip again"
        )
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):  # "Unicode text" from Excel/Windows
        try:
            return raw.decode("utf-16").encode("utf-8")
        except UnicodeDecodeError:
            raise CiliaInputError(f"{source}: damaged UTF-16 text") from None
    head = raw[:65536]
    for magic, kind in _MAGIC.items():
        if head.startswith(magic):
            raise CiliaInputError(
                f"{source}: this is {kind}, not a text table; export the trace as CSV"
            )
    if b"\x00" in head:
        raise CiliaInputError(
            f"{source}: binary file (contains NUL bytes), not a text table; export it as CSV"
        )
    if _is_utf8(raw):
        return raw[3:] if raw.startswith(codecs.BOM_UTF8) else raw
    ctrl = sum(1 for b in head if b < 32 and b not in (9, 10, 13))
    if ctrl > 0.01 * len(head):
        raise CiliaInputError(f"{source}: binary file (not text), not a text table; export it as CSV")
    return raw.decode("latin-1").encode("utf-8")  # e.g. an ImageJ export with "µm" in cp1252


def split_fields(line: str, sep: str | None) -> list[str]:
    """A row's fields, stripped of blanks and quotes (trailing separators dropped)."""
    fields = line.split() if sep is None else line.rstrip(sep + " \r").split(sep)
    return [f.strip().strip('"').strip("'").strip() for f in fields]


def _too_many_lines(source: str) -> CiliaInputError:
    return CiliaInputError(f"{source}: more than {MAX_ROWS:,} lines; far more than a cilium trace holds")


def _scan_lines(data: bytes, source: str) -> tuple[array, array, array, dict[str, str]]:
    """Offsets and line numbers of the data rows, and the ``# key: value`` directives."""
    starts, ends, numbers = array("q"), array("q"), array("q")
    directives: dict[str, str] = {}
    pos, k, n = 0, 0, len(data)
    ascii_only = data.isascii()  # one scan, no copy: then a line's length in bytes is in characters
    while pos < n:
        e = data.find(b"\n", pos)
        nxt = e + 1 if e >= 0 else n
        e = e if e >= 0 else n
        k += 1
        if k > MAX_ROWS:
            raise _too_many_lines(source)
        if nxt - pos > MAX_LINE:  # bytes ≥ characters: count characters only for the long ones
            chars = nxt - pos if ascii_only else len(data[pos:nxt].decode("utf-8"))
            if chars > MAX_LINE:
                raise CiliaInputError(
                    f"{source}, line {k}: {chars:,} characters long; a trace line has at most "
                    f"{MAX_COLUMNS:,} short fields"
                )
        if pos < e:
            b0 = data[pos]
            if not (33 <= b0 <= 126 and b0 != 35):  # blank, comment or odd first character
                stripped = data[pos:e].decode("utf-8").strip()
                if not stripped:
                    pos = nxt
                    continue
                if stripped.startswith("#"):
                    m = _DIRECTIVE.match(stripped)
                    if m:
                        directives[m.group(1).lower()] = m.group(2)
                    pos = nxt
                    continue
            starts.append(pos)
            ends.append(e)
            numbers.append(k)
        pos = nxt
    return starts, ends, numbers, directives


def _check_row(line_b: bytes, sep: str | None, k: int, width: int, header: bool, first_line: int,
               source: str) -> None:
    """One data row: no decimal commas (unless comma-separated), as many fields as the first row."""
    if sep is not None and line_b.isascii():
        sepb = sep.encode()
        count = line_b.rstrip(sepb + b" \r").count(sepb) + 1
        fields = split_fields(line_b.decode(), sep) if sep != "," and b"," in line_b else None
    else:
        fields = split_fields(line_b.decode("utf-8"), sep)
        count = len(fields)
    if fields is not None and sep != ",":
        for f in fields:
            if DECIMAL_COMMA.match(f):
                raise CiliaInputError(
                    f"{source}, line {k}: {f!r} uses a decimal comma; use a decimal point (e.g. 1.5)"
                )
    if count != width:
        what = "the header" if header else f"line {first_line}"
        hint = (
            " (decimal commas, e.g. 1,5, split numbers in two in a comma-separated file)"
            if sep == "," and count > width
            else ""
        )
        raise CiliaInputError(f"{source}, line {k}: {count} fields but {what} has {width}{hint}")


def sniff_table(data: bytes, source: str) -> Table:
    """Split off comments, detect separator and header, check the field counts, parse once."""
    if data.count(b"\n") > MAX_ROWS or data.count(b"\r") > MAX_ROWS:  # before splitting anything
        raise _too_many_lines(source)
    if b"\r" in data:  # universal newlines, as text mode reads them
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    starts, ends, numbers, directives = _scan_lines(data, source)
    if not numbers:
        raise CiliaInputError(f"{source}: the file is empty (no data rows, only comments)")

    def row(i: int) -> str:
        return data[starts[i] : ends[i]].decode("utf-8")

    first_line, first = numbers[0], row(0)
    if "\t" in first:
        sep: str | None = "\t"
    elif "," in first:
        sep = ","
    elif ";" in first:
        sample = " ".join(row(i) for i in range(min(20, len(numbers))))
        extra = " and numbers use decimal commas" if re.search(r"\d,\d", sample) else ""
        raise CiliaInputError(
            f"{source}, line {first_line}: fields are separated by semicolons{extra} "
            "(a spreadsheet in a European locale?); save it as comma-separated with "
            "decimal points"
        )
    else:
        sep = None  # runs of spaces
    n_fields = len(first.split()) if sep is None else first.count(sep) + 1
    if n_fields > MAX_COLUMNS:
        raise CiliaInputError(
            f"{source}, line {first_line}: {n_fields:,} columns, over the limit of "
            f"{MAX_COLUMNS:,}; is this really a trace?"
        )
    header_fields = split_fields(first, sep)
    header = any(f and not is_number(f) for f in header_fields)
    width = len(header_fields)
    if header:
        seen: dict[str, int] = {}
        for j, f in enumerate(header_fields, start=1):
            key = f.strip().lower()
            if key in seen:
                raise CiliaInputError(
                    f"{source}, line {first_line}: column {shorten(key, 40)!r} appears twice "
                    f"(columns {seen[key]} and {j}); rename or remove one"
                )
            seen[key] = j
    if width < 2:
        raise CiliaInputError(
            f"{source}, line {first_line}: found a single column ({first.strip()[:60]!r}); "
            "separate fields with commas or tabs"
        )
    probe = range(1, min(21, len(numbers))) if header else range(min(20, len(numbers)))
    if len(probe) and not any(any(is_number(f) for f in split_fields(row(i), sep)) for i in probe):
        raise CiliaInputError(
            f"{source}: no numbers in its first rows; this is text (it starts "
            f"{first.strip()[:50]!r}), not a table of trace coordinates or angles"
        )
    body0 = 1 if header else 0
    for i in range(body0, len(numbers)):
        _check_row(data[starts[i] : ends[i]], sep, numbers[i], width, header, first_line, source)
    if body0 >= len(numbers):
        raise CiliaInputError(f"{source}: the file has a header but no data rows")
    cols = [f.strip().lower() for f in header_fields] if header else [str(i) for i in range(width)]
    lines = np.frombuffer(numbers, np.int64)[body0:].copy()
    return parse_body(data, starts[body0:], ends[body0:], source=source, columns=cols, lines=lines,
                      header=header, directives=directives, sep=sep)
