"""Read a digitised cilium trace in any supported layout and return N-rod angles.

:func:`load_trace` looks at the file's shape and header and picks one of:

``long-csv``
    Header with ``time`` (seconds) or ``frame`` (with ``fps``), ``point`` (0 = base),
    ``x``, ``y``; other columns are ignored. Coordinates are y-up (the wall frame if
    the file says ``# wall_angle: 0``, as the shipped sample does).
``poon-4col``
    No header, four columns: point index, x, y, time; the first point of each time
    is the base (the layout of Poon et al. 2022's hand-traced *Acropora* cilia). The
    time column holds frame numbers if all its values are integers (then ``fps``
    applies), otherwise seconds. Coordinates are image pixels, y down.
``angle-table``
    ``time, phi_1 … phi_N`` in radians (see :func:`cilia_core.trace.read_angle_table`).
    If ``n_rods`` differs from N the shape is rebuilt from the angles and resampled.
``imagej-xy``
    A folder or ``.zip`` of ImageJ/Fiji "XY coordinates" exports of a segmented-line
    ROI, one file per frame (columns ``X``, ``Y``, maybe a leading index column, tab or
    comma separated, or headerless x/y). Frames are in natural filename order
    (``f2`` before ``f10``) and time = frame index / ``fps``. Image y points down.

Image y axes point down, so those coordinates are flipped (y → −y) first: everything
after that, including ``wall_angle``, is in a y-up frame, i.e. angles are
counterclockwise **as seen on screen**, as ImageJ's angle tool reports them. The wall
normal is the wall direction turned 90° counterclockwise; a ``wall_angle`` that puts
the cilium below the wall is turned by π (with a warning). Without ``wall_angle`` it
is estimated by :func:`cilia_core.polyline.estimate_wall_angle` (bisector of the
sector the cilium sweeps).

Lines starting with ``#`` are comments. Comment lines ``# units: um``,
``# wall_angle: <rad>``, ``# y_axis: up|down`` and ``# fps: <Hz>`` set the matching
option when the keyword is not given.

``trace.meta`` records what the app shows: ``format``, ``units``, ``pixel_size_um``,
``fps``, ``time_unit``, ``y_axis``, ``wall_angle`` (+ ``wall_angle_source``),
``length`` (median traced length, in ``units``), ``length_um``, ``rod_length_um``,
``length_policy``, ``frame_length``, ``frame_length_ratio``, ``frame_points``,
``off_length_frames``, ``base_spread`` and, for ImageJ, ``files``.
"""

from __future__ import annotations

import io
import math
import os
import re
import stat
import warnings as _warnings
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .chain import resample_chain
from .errors import CiliaInputError, CiliaWarning
from .period import FoldReport, PeriodEstimate, estimate_period, fold_beats
from .polyline import (
    LENGTH_TOLERANCE,
    clean_polyline,
    estimate_wall_angle,
    polyline_length,
    polylines_to_rods,
    rotation_to_wall,
    unwrap_angles,
)
from .trace import Trace, angle_table_from_frame, make_trace

__all__ = [
    "DEFAULT_N_RODS",
    "FoldReport",
    "PeriodEstimate",
    "estimate_period",
    "fold_beats",
    "load_trace",
]

#: Rods per frame when a polyline trace is loaded without ``n_rods``.
DEFAULT_N_RODS = 20
#: Coordinates beyond this are taken as a unit mistake (nm, or a corrupt file).
MAX_COORDINATE = 1e6
#: Fps assumed (with a warning) when frame numbers come without a frame rate.
DEFAULT_FPS = 1.0
#: Per-frame length warnings also sent through ``warnings.warn`` (the rest go to a summary).
MAX_RAISED_WARNINGS = 10
#: Caps checked before anything is allocated for them, so a hostile file costs at most
#: about 10x its size in memory and a few seconds (issue 12). Real traces are far below.
MAX_ROWS = 200_000
MAX_COLUMNS = 1_000
MAX_POINTS_PER_FRAME = 10_000
MAX_FRAMES = 50_000
#: Longest message a load error carries (the whole message, file name included).
MAX_MESSAGE = 300

_XY_SUFFIXES = {".txt", ".csv", ".tsv", ".xy", ".xls", ".dat", ""}
_DECIMAL_COMMA = re.compile(r"^[+-]?\d+,\d+(?:[eE][+-]?\d+)?$")
_DIRECTIVE = re.compile(r"^#\s*(units|wall_angle|y_axis|fps)\s*[:=]\s*(\S+)", re.IGNORECASE)


# --------------------------------------------------------------------------- text tables


@dataclass
class _Table:
    """A text table with the file line of every data row, ready for numeric columns."""

    source: str
    df: object  # pandas DataFrame of str
    lines: np.ndarray  # file line number (1-based) of each row
    header: bool
    directives: dict


def _natural_key(name: str) -> list:
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]


def _shorten(text: str, limit: int = MAX_MESSAGE) -> str:
    """A message cut to ``limit`` characters (a hostile file must not make a huge one)."""
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _names(items: list[str], limit: int = 8) -> str:
    """The first few column names, for messages."""
    shown = ", ".join(_shorten(str(c), 30) for c in items[:limit])
    return shown + (f", … ({len(items)} in all)" if len(items) > limit else "")


def _kind_of(mode: int) -> str:
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISFIFO(mode):
        return "a pipe (FIFO)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _read_bounded(path: Path, max_bytes: int, source: str) -> bytes:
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
            raise CiliaInputError(f"{source}: {_kind_of(st.st_mode)}, not a trace file; only "
                                  "regular files are read")
        if st.st_size > max_bytes:
            raise CiliaInputError(
                f"{source}: {st.st_size / 1e6:.1f} MB, over the limit of {max_bytes / 1e6:g} MB "
                "(max_bytes); is this really a trace?"
            )
        raw = fh.read(max_bytes + 1)
    if len(raw) > max_bytes:
        raise CiliaInputError(f"{source}: more than the limit of {max_bytes / 1e6:g} MB (max_bytes)")
    return raw


def _decode(raw: bytes, source: str) -> str:
    """Bytes → text, refusing binary files with a message that says what was given."""
    if not raw.strip():
        raise CiliaInputError(f"{source}: the file is empty")
    if raw.startswith((b"\xff\xfe\x00\x00", b"\x00\x00\xfe\xff")):  # UTF-32 with a BOM
        try:
            return raw.decode("utf-32")
        except UnicodeDecodeError:
            raise CiliaInputError(f"{source}: damaged UTF-32 text") from None
    if raw.startswith(b"PK\x03\x04") or raw.startswith(b"PK\x05\x06"):
        raise CiliaInputError(
            f"{source}: a damaged or truncated zip archive (its directory at the end is "
            "missing); upload the whole .zip again"
        )
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):  # "Unicode text" from Excel/Windows
        try:
            return raw.decode("utf-16")
        except UnicodeDecodeError:
            raise CiliaInputError(f"{source}: damaged UTF-16 text") from None
    head = raw[:65536]
    kinds = {
        b"\x89PNG": "a PNG image",
        b"II*\x00": "a TIFF image",
        b"MM\x00*": "a TIFF image",
        b"%PDF": "a PDF document",
        b"\xd0\xcf\x11\xe0": "an old Excel/Office file",
        b"\xff\xd8\xff": "a JPEG image",
    }
    for magic, kind in kinds.items():
        if head.startswith(magic):
            raise CiliaInputError(
                f"{source}: this is {kind}, not a text table; export the trace as CSV"
            )
    if b"\x00" in head:
        raise CiliaInputError(
            f"{source}: binary file (contains NUL bytes), not a text table; export it as CSV"
        )
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        ctrl = sum(1 for b in head if b < 32 and b not in (9, 10, 13))
        if ctrl > 0.01 * len(head):
            raise CiliaInputError(
                f"{source}: binary file (not text), not a text table; export it as CSV"
            ) from None
        return raw.decode("latin-1")  # e.g. an ImageJ export with "µm" in cp1252


def _split(line: str, sep: str | None) -> list[str]:
    fields = line.split() if sep is None else line.rstrip(sep + " \r").split(sep)
    return [f.strip().strip('"').strip("'").strip() for f in fields]


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _parse_table(text: str, source: str) -> _Table:
    """Split off comments, detect separator and header, check the field counts."""
    import pandas as pd

    rows: list[tuple[int, str]] = []
    directives: dict[str, str] = {}
    if text.count("\n") > MAX_ROWS or text.count("\r") > MAX_ROWS:  # before splitting anything
        raise CiliaInputError(
            f"{source}: more than {MAX_ROWS:,} lines; far more than a cilium trace holds"
        )
    for k, line in enumerate(io.StringIO(text, newline=None), start=1):
        if k > MAX_ROWS:
            raise CiliaInputError(
                f"{source}: more than {MAX_ROWS:,} lines; far more than a cilium trace holds"
            )
        if len(line) > 100 * MAX_COLUMNS:
            raise CiliaInputError(
                f"{source}, line {k}: {len(line):,} characters long; a trace line has at most "
                f"{MAX_COLUMNS:,} short fields"
            )
        line = line.rstrip("\n")
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            m = _DIRECTIVE.match(stripped)
            if m:
                directives[m.group(1).lower()] = m.group(2)
            continue
        rows.append((k, line))
    if not rows:
        raise CiliaInputError(f"{source}: the file is empty (no data rows, only comments)")

    first_line, first = rows[0]
    sample = " ".join(r[1] for r in rows[:20])
    if "\t" in first:
        sep: str | None = "\t"
    elif "," in first:
        sep = ","
    elif ";" in first:
        extra = (
            " and numbers use decimal commas"
            if re.search(r"\d,\d", sample)
            else ""
        )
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
    header_fields = _split(first, sep)
    header = any(f and not _is_number(f) for f in header_fields)
    width = len(header_fields)
    if header:
        seen: dict[str, int] = {}
        for j, f in enumerate(header_fields, start=1):
            key = f.strip().lower()
            if key in seen:
                raise CiliaInputError(
                    f"{source}, line {first_line}: column {_shorten(key, 40)!r} appears twice "
                    f"(columns {seen[key]} and {j}); rename or remove one"
                )
            seen[key] = j
    if width < 2:
        raise CiliaInputError(
            f"{source}, line {first_line}: found a single column ({first.strip()[:60]!r}); "
            "separate fields with commas or tabs"
        )
    probe = rows[1:21] if header else rows[:20]
    if probe and not any(any(_is_number(f) for f in _split(line, sep)) for _, line in probe):
        raise CiliaInputError(
            f"{source}: no numbers in its first rows; this is text (it starts "
            f"{first.strip()[:50]!r}), not a table of trace coordinates or angles"
        )
    for k, line in rows[1 if header else 0 :]:
        fields = _split(line, sep)
        if sep != ",":
            for f in fields:
                if _DECIMAL_COMMA.match(f):
                    raise CiliaInputError(
                        f"{source}, line {k}: {f!r} uses a decimal comma; "
                        "use a decimal point (e.g. 1.5)"
                    )
        if len(fields) != width:
            what = "the header" if header else f"line {first_line}"
            hint = (
                " (decimal commas, e.g. 1,5, split numbers in two in a comma-separated file)"
                if sep == "," and len(fields) > width
                else ""
            )
            raise CiliaInputError(
                f"{source}, line {k}: {len(fields)} fields but {what} has {width}{hint}"
            )
    body_rows = rows[1:] if header else rows
    if not body_rows:
        raise CiliaInputError(f"{source}: the file has a header but no data rows")
    lines = np.array([k for k, _ in body_rows])
    body = "\n".join(line for _, line in body_rows)
    del rows, body_rows
    common = dict(sep=r"\s+" if sep is None else sep, header=None, skipinitialspace=True, index_col=False)
    try:
        # All-numeric tables (nearly every trace) are parsed straight to floats: 8 bytes a
        # cell instead of a Python string each (a 9 MB table took 182 MB as strings).
        df = pd.read_csv(io.StringIO(body), dtype=np.float64, engine="c", na_filter=False, **common)
        if not np.isfinite(df.to_numpy()).all():
            raise ValueError("non-finite cells")  # re-read as text: the message quotes the cell
    except Exception:  # some cell is not a number: keep the text, for the message
        try:
            df = pd.read_csv(io.StringIO(body), dtype=str, keep_default_na=False, na_filter=False, **common)
        except Exception as exc:  # pandas raises many types; name the file
            raise CiliaInputError(f"{source}: cannot be read as a table ({_shorten(str(exc), 120)})") from None
    del body
    df = df.iloc[:, :width]
    names = (
        [f.strip().lower() for f in header_fields]
        if header
        else [str(i) for i in range(df.shape[1])]
    )
    df.columns = names[: df.shape[1]]
    return _Table(source, df, lines, header, directives)


def _numeric(table: _Table, col: str, label: str | None = None) -> np.ndarray:
    """A column as floats; the first empty, non-numeric or non-finite cell is an error."""
    import pandas as pd

    label = label or col
    column = table.df[col]
    if column.dtype == np.float64:  # parsed as numbers already, all finite
        return column.to_numpy(float)
    else:
        raw = column.astype(str).str.strip()
        values = pd.to_numeric(raw, errors="coerce").to_numpy(float)
    bad = ~np.isfinite(values)
    if bad.any():
        i = int(np.argmax(bad))
        text = raw.iloc[i]
        where = f"{table.source}, line {table.lines[i]}, column {label!r}"
        if text == "":
            raise CiliaInputError(f"{where}: empty value")
        if _DECIMAL_COMMA.match(text):
            raise CiliaInputError(f"{where}: {text!r} uses a decimal comma; use a decimal point")
        if _is_number(text):
            raise CiliaInputError(f"{where}: NaN or infinite value {text!r}")
        raise CiliaInputError(f"{where}: {text!r} is not a number")
    return values


def _check_coordinates(table: _Table, cols: dict[str, np.ndarray]) -> None:
    for label, v in cols.items():
        big = np.abs(v) > MAX_COORDINATE
        if big.any():
            i = int(np.argmax(big))
            raise CiliaInputError(
                f"{table.source}, line {table.lines[i]}: {label} = {v[i]:g} is far too large "
                f"for a cilium trace (|{label}| > {MAX_COORDINATE:g}); likely wrong units "
                "(nm or m?) or a corrupt file"
            )


def _integer_column(table: _Table, col: str, label: str) -> np.ndarray:
    v = _numeric(table, col, label)
    frac = np.abs(v - np.round(v)) > 1e-9
    if frac.any():
        i = int(np.argmax(frac))
        raise CiliaInputError(
            f"{table.source}, line {table.lines[i]}: {label} must be a whole number, "
            f"got {v[i]:g}"
        )
    return np.round(v).astype(np.int64)


# --------------------------------------------------------------------------- layouts


@dataclass
class _Frames:
    """Frames of one trace as polylines (file units, file axes), base first."""

    time: np.ndarray
    polylines: list[np.ndarray]
    fmt: str
    y_down: bool
    time_unit: str
    fps: float | None
    fps_source: str
    first_lines: list[str]  # where each frame starts, for messages
    files: list[str] | None = None


def _frame_time(
    frames: np.ndarray, fps: float | None, source: str, warn: list[str]
) -> tuple[np.ndarray, float, str, str]:
    if fps is None:
        warn.append(
            f"{source}: frame numbers but no fps given; times and the period are in frames "
            "(pass fps=…, or time_unit='ms'/'s' if the time column is in real units)"
        )
        return frames / DEFAULT_FPS, DEFAULT_FPS, "frame", "default"
    t = frames / fps
    if not np.all(np.isfinite(t)):
        raise CiliaInputError(f"{source}: frame numbers divided by fps {fps:g} overflow; check the fps")
    return t, fps, "s", "given"


def _timebase(
    raw: np.ndarray, *, time_unit: str | None, integer: bool, fps: float | None, source: str,
    warn: list[str],
) -> tuple[np.ndarray, float | None, str, str]:
    """Times in seconds (or frames) from a time column, as ``time_unit`` says it holds.

    Without ``time_unit``, whole numbers are frame numbers and anything else seconds.
    """
    if time_unit == "frames" or (time_unit is None and integer):
        return _frame_time(raw, fps, source, warn)
    scale = 1e-3 if time_unit == "ms" else 1.0
    return raw * scale, fps, "s", "given" if fps else "from time"


def _check_points(source: str, where: str, n: int) -> None:
    if n < 3:
        raise CiliaInputError(
            f"{source}, {where}: only {n} point(s); a frame needs at least 3 (base and two more)"
        )
    if n > MAX_POINTS_PER_FRAME:
        raise CiliaInputError(
            f"{source}, {where}: {n:,} points, over the limit of {MAX_POINTS_PER_FRAME:,} per frame"
        )


def _check_frame_count(source: str, n: int) -> None:
    if n > MAX_FRAMES:
        raise CiliaInputError(f"{source}: {n:,} frames, over the limit of {MAX_FRAMES:,}")


def _long_frames(
    table: _Table, fps: float | None, warn: list[str], time_unit: str | None = None
) -> _Frames:
    cols = list(table.df.columns)
    src = table.source
    x = _numeric(table, "x")
    y = _numeric(table, "y")
    _check_coordinates(table, {"x": x, "y": y})
    point = _integer_column(table, "point", "point")
    if "time" in cols:
        t, fps_used, time_unit, fps_source = _timebase(
            _numeric(table, "time"), time_unit=time_unit, integer=False, fps=fps, source=src,
            warn=warn)
    else:
        fr = _integer_column(table, "frame", "frame").astype(float)
        t, fps_used, time_unit, fps_source = _frame_time(fr, fps, src, warn)
    neg = point < 0
    if neg.any():
        i = int(np.argmax(neg))
        raise CiliaInputError(f"{src}, line {table.lines[i]}: point {point[i]} is negative")
    order = np.lexsort((point, t))
    times, starts = np.unique(t[order], return_index=True)
    _check_frame_count(src, len(times))
    bounds = [*starts, len(order)]
    polylines, first_lines = [], []
    for f, ti in enumerate(times):
        idx = order[bounds[f] : bounds[f + 1]]
        pts = point[idx]
        first = int(table.lines[idx].min())
        dup = np.flatnonzero(np.diff(pts) == 0)
        if dup.size:
            a, b = sorted((int(table.lines[idx[dup[0]]]), int(table.lines[idx[dup[0] + 1]])))
            raise CiliaInputError(
                f"{src}, line {b}: time {ti:g} has point {pts[dup[0]]} twice (also line {a}); "
                "duplicate time or frame?"
            )
        if pts[0] != 0:
            raise CiliaInputError(
                f"{src}, line {first}: time {ti:g} has no point 0 (the base); "
                f"its points start at {pts[0]}"
            )
        _check_points(src, f"time {ti:g} (line {first})", len(idx))
        polylines.append(np.column_stack([x[idx], y[idx]]))
        first_lines.append(f"line {first}")
    return _Frames(
        times, polylines, "long-csv", False, time_unit, fps_used, fps_source, first_lines
    )


def _poon_frames(
    table: _Table, fps: float | None, warn: list[str], time_unit: str | None = None
) -> _Frames:
    src = table.source
    x = _numeric(table, "1", "x (column 2)")
    y = _numeric(table, "2", "y (column 3)")
    _numeric(table, "0", "point (column 1)")
    t_raw = _numeric(table, "3", "time (column 4)")
    _check_coordinates(table, {"x": x, "y": y})
    # Frames are contiguous blocks of equal time, in file order.
    change = np.flatnonzero(np.diff(t_raw) != 0) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(t_raw)]])
    block_t = t_raw[starts]
    _check_frame_count(src, len(block_t))
    seen: dict[float, int] = {}
    for s, tv in zip(starts, block_t, strict=True):
        if tv in seen:
            raise CiliaInputError(
                f"{src}, line {table.lines[s]}: time {tv:g} appears again (first at line "
                f"{table.lines[seen[tv]]}); duplicate frame?"
            )
        seen[tv] = int(s)
    integer = bool(np.all(np.abs(t_raw - np.round(t_raw)) < 1e-9))
    t, fps_used, time_unit, fps_source = _timebase(
        block_t, time_unit=time_unit, integer=integer, fps=fps, source=src, warn=warn)
    order = np.argsort(t, kind="stable")
    polylines, first_lines = [], []
    for k in order:
        s, e = int(starts[k]), int(ends[k])
        _check_points(src, f"time {block_t[k]:g} (line {table.lines[s]})", e - s)
        polylines.append(np.column_stack([x[s:e], y[s:e]]))
        first_lines.append(f"line {table.lines[s]}")
    return _Frames(
        t[order], polylines, "poon-4col", True, time_unit, fps_used, fps_source, first_lines
    )


def _imagej_polyline(text: str, source: str) -> np.ndarray:
    table = _parse_table(text, source)
    cols = list(table.df.columns)
    if table.header:
        if "x" not in cols or "y" not in cols:
            raise CiliaInputError(
                f"{source}: no X and Y columns (found: {_names(cols)}); expected an "
                "ImageJ 'XY coordinates' export"
            )
        cx, cy = "x", "y"
    elif len(cols) == 2:
        cx, cy = "0", "1"
    elif len(cols) == 3:
        idx = _numeric(table, "0", "index")
        if not np.all(np.diff(idx) == 1):
            raise CiliaInputError(
                f"{source}: three unnamed columns and the first is not a running index; "
                "expected X, Y (or index, X, Y)"
            )
        cx, cy = "1", "2"
    else:
        raise CiliaInputError(
            f"{source}: {len(cols)} unnamed columns; an ImageJ XY file has X, Y "
            "(or index, X, Y)"
        )
    x, y = _numeric(table, cx, "X"), _numeric(table, cy, "Y")
    _check_coordinates(table, {"X": x, "Y": y})
    _check_points(source, f"line {table.lines[0]}", len(x))
    return np.column_stack([x, y])


def _xy_members(path: Path, max_bytes: int) -> list[tuple[str, bytes]]:
    """(display name, bytes) of the per-frame files in a folder or zip, natural order."""

    def wanted(name: str) -> bool:
        base = name.rsplit("/", 1)[-1]
        return (
            bool(base)
            and not base.startswith(".")
            and "__MACOSX" not in name
            and not base.lower().startswith("readme")
            and Path(base).suffix.lower() in _XY_SUFFIXES
        )

    out: list[tuple[str, bytes]] = []
    if path.is_dir():
        files = []
        for n, p in enumerate(path.iterdir()):
            if n > 2 * MAX_FRAMES:
                raise CiliaInputError(f"{path}: more than {2 * MAX_FRAMES:,} entries in the folder")
            if wanted(p.name) and p.is_file():
                files.append(p)
        files.sort(key=lambda p: _natural_key(p.name))
        _check_frame_count(str(path), len(files))
        budget = max_bytes
        for p in files:
            raw = _read_bounded(p, budget, str(p))  # also refuses FIFOs, devices
            budget -= len(raw)
            out.append((str(p), raw))
    else:
        try:
            with zipfile.ZipFile(path) as zf:
                names = zf.namelist()
                if "[Content_Types].xml" in names:
                    raise CiliaInputError(
                        f"{path}: this is an Excel/Office workbook, not a zip of ImageJ "
                        "XY files; export the sheet as CSV"
                    )
                infos = sorted(
                    (i for i in zf.infolist() if not i.is_dir() and wanted(i.filename)),
                    key=lambda i: _natural_key(i.filename),
                )
                _check_frame_count(str(path), len(infos))
                total = sum(i.file_size for i in infos)
                if total > max_bytes:
                    raise CiliaInputError(
                        f"{path}: unpacks to {total / 1e6:.1f} MB, over the limit of "
                        f"{max_bytes / 1e6:g} MB (max_bytes)"
                    )
                budget = max_bytes
                for i in infos:
                    name = f"{path}:{_shorten(i.filename, 80)}"
                    try:
                        # Read at most the remaining budget: the sizes in the directory
                        # can lie (a zip bomb), the decompressed stream cannot.
                        with zf.open(i) as fh:
                            raw = fh.read(budget + 1)
                    except (zlib.error, EOFError, zipfile.BadZipFile) as exc:
                        raise CiliaInputError(
                            f"{name}: damaged compressed data ({_shorten(str(exc), 60)})"
                        ) from None
                    except (NotImplementedError, RuntimeError) as exc:  # method, password
                        raise CiliaInputError(
                            f"{name}: cannot be unpacked ({_shorten(str(exc), 80)})"
                        ) from None
                    if len(raw) > budget:
                        raise CiliaInputError(
                            f"{path}: unpacks to more than the limit of {max_bytes / 1e6:g} MB "
                            "(max_bytes)"
                        )
                    budget -= len(raw)
                    out.append((name, raw))
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise CiliaInputError(f"{path}: damaged zip archive ({_shorten(str(exc), 80)})") from None
    if not out:
        raise CiliaInputError(
            f"{path}: no coordinate files (.txt, .csv, .xy, …) found; expected one ImageJ "
            "XY-coordinates export per frame"
        )
    return out


def _refuse_folder_of_traces(path: Path, members: list, name: str, raw: bytes) -> None:
    """A folder whose files are whole traces (not one ImageJ frame each) says so."""
    try:
        table = _parse_table(_decode(raw, name), name)
    except CiliaInputError:
        return
    cols = set(table.df.columns)
    kind = ("angle table" if "phi_1" in cols else
            "long-CSV trace" if {"point", "x", "y"} <= cols else
            "headerless point, x, y, time trace" if not table.header and len(cols) == 4 else None)
    if kind is None:
        return
    names = [n.rsplit("/", 1)[-1] for n, _ in members]
    shown = ", ".join(names[:3]) + (", …" if len(names) > 3 else "")
    raise CiliaInputError(
        f"{path}: a folder of {len(names)} files ({shown}), and {name.rsplit('/', 1)[-1]} is "
        f"a whole trace ({kind}), not one ImageJ XY frame; load one trace file, or fit them "
        f"all with: cilia batch {path}/*.csv --out DIR"
    )


def _imagej_frames(path: Path, fps: float | None, max_bytes: int, warn: list[str]) -> _Frames:
    members = _xy_members(path, max_bytes)
    polylines = []
    for name, raw in members:
        try:
            polylines.append(_imagej_polyline(_decode(raw, name), name))
        except CiliaInputError:
            _refuse_folder_of_traces(path, members, name, raw)
            raise
    if len(polylines) < 3:
        raise CiliaInputError(
            f"{path}: only {len(polylines)} frame file(s); a beat needs at least 3 frames"
        )
    frames = np.arange(len(polylines), dtype=float)
    if fps is None:
        warn.append(
            f"{path}: no fps given for ImageJ frames; assuming {DEFAULT_FPS:g} frame per "
            "second, so times and the period are in frames (pass fps=…)"
        )
        t, fps_used, unit, fps_source = frames / DEFAULT_FPS, DEFAULT_FPS, "frame", "default"
    else:
        t, fps_used, unit, fps_source = frames / fps, fps, "s", "given"
    names = [n for n, _ in members]
    return _Frames(
        t, polylines, "imagej-xy", True, unit, fps_used, fps_source,
        [n.rsplit("/", 1)[-1] for n in names], files=names,
    )


# --------------------------------------------------------------------------- polylines → trace


def _frames_to_trace(
    fr: _Frames,
    *,
    source: str,
    n_rods: int,
    pixel_size: float | None,
    units: str,
    wall_angle: float | None,
    wall_source: str,
    length_policy: str,
    period: float | None,
    warn: list[str],
) -> Trace:
    raw = []
    for k, p in enumerate(fr.polylines):
        q = clean_polyline(p)
        if len(q) < 2 or polyline_length(q) <= 0:
            raise CiliaInputError(
                f"{source}, frame {k} ({fr.first_lines[k]}): all points coincide; "
                "the trace has no length"
            )
        raw.append(q)
    bases = np.array([p[0] for p in raw])
    lengths_file = np.array([polyline_length(p) for p in raw])
    spread = float(np.max(np.hypot(*(bases - np.median(bases, axis=0)).T)))
    if spread > 0.25 * np.median(lengths_file):
        warn.append(
            f"{source}: the base (first point) moves by up to {spread:.3g} across frames, "
            f"{100 * spread / np.median(lengths_file):.0f}% of the cilium length; check that "
            "every frame is traced from the base"
        )
    flip = np.array([1.0, -1.0]) if fr.y_down else np.array([1.0, 1.0])
    scale = pixel_size if pixel_size is not None else 1.0
    polys = [(p - p[0]) * flip * scale for p in raw]
    if wall_angle is None:
        wall = estimate_wall_angle(polys)
        wall_source = "estimated"
    else:
        wall = float(wall_angle)
    rot = rotation_to_wall(wall)
    polys = [p @ rot.T for p in polys]
    heights = np.concatenate([p[1:, 1] for p in polys])
    if np.mean(heights) < 0:
        warn.append(
            f"{source}: wall_angle {wall:.3f} rad puts the cilium below the wall; using "
            f"{wall + np.pi:.3f} rad (the wall normal points to the cilium's side)"
        )
        wall += np.pi
        polys = [-p for p in polys]
    rods = polylines_to_rods(polys, n_rods, length_policy=length_policy)  # type: ignore[arg-type]
    segments = int(np.median([len(p) - 1 for p in polys]))
    if n_rods > segments:
        warn.append(
            f"{source}: N = {n_rods} rods is more than the {segments} traced segments per "
            "frame; hinges that fall inside a traced segment hardly bend, so their c and ψ⁰ "
            "are not determined by the data"
        )
    action = {
        "scale": "rescaled to the median length",
        "truncate": "cut at the tip or extended along its tip direction to the median length",
    }[length_policy]
    unit_label = {"um": "µm", "px": "px"}.get(units, units)
    for k in rods.off_frames:
        warn.append(
            f"{source}: frame {k} (t = {fr.time[k]:.6g} {fr.time_unit}, {fr.first_lines[k]}) "
            f"is traced {rods.ratio[k]:.2f}× the median length ({rods.lengths[k]:.4g} vs "
            f"{rods.length:.4g} {unit_label}, tolerance ±{LENGTH_TOLERANCE:.0%}); {action}"
        )
    length_um = rods.length if units == "um" else None
    fps_used = fr.fps if fr.fps is not None else float(1.0 / np.median(np.diff(fr.time)))
    meta = {
        "format": fr.fmt,
        "n_rods": n_rods,
        "units": units,
        "pixel_size_um": pixel_size,
        "fps": fps_used,
        "fps_source": fr.fps_source,
        "time_unit": fr.time_unit,
        "y_axis": "down (flipped to up)" if fr.y_down else "up",
        "wall_angle": float(np.angle(np.exp(1j * wall))),
        "wall_angle_source": wall_source,
        "length": rods.length,
        "length_um": length_um,
        "rod_length_um": None if length_um is None else length_um / n_rods,
        "length_policy": length_policy,
        "frame_length": rods.lengths.tolist(),
        "frame_length_ratio": rods.ratio.tolist(),
        "frame_points": [int(len(p)) for p in fr.polylines],
        "segments": segments,
        "off_length_frames": list(rods.off_frames),
        "base_spread": spread * scale,
    }
    if fr.files is not None:
        meta["files"] = fr.files
    return _finish(fr.time, rods.phi, source=source, period=period, meta=meta, warn=warn)


#: A one-beat trace whose end is further than this fraction of its range of motion from
#: its start does not close: it is part of a beat, and its "period" would be its span.
OPEN_BEAT_GAP = 0.5


def _flag_open_beat(trace: Trace, source: str, warn: list[str], meta: dict) -> None:
    """Warn when no repeat is found and the trace does not come back to its start.

    Without a repeat the period is taken as the span (one beat). That is right for a
    traced single beat, which ends where it started, but a truncated trace (18 frames
    of a 100-frame beat gave 7.2 ms for a 40 ms beat) would be folded as if it were a
    whole beat; ``meta["beat_closed"]`` records the verdict.
    """
    if trace.n_frames < 3:
        return
    # A few rods spread along the cilium are enough to find a repeat (and keep a table
    # of a thousand angle columns from costing minutes).
    cols = np.unique(np.linspace(0, trace.n_rods - 1, min(trace.n_rods, 12)).round().astype(int))
    try:
        est = estimate_period(trace.time, trace.phi[:, cols])
    except CiliaInputError:  # no beat at all: the fit says so, with the file's name
        return
    if est.method != "span":
        meta["beat_closed"] = True
        return
    phi = trace.phi
    motion = np.ptp(phi, axis=0)
    # The frame after the last, extrapolated, should land near the first.
    gap = np.abs(2 * phi[-1] - phi[-2] - phi[0])
    ratio = float(np.median(gap / np.maximum(motion, 1e-12)))
    closed = ratio <= OPEN_BEAT_GAP
    meta["beat_closed"] = closed
    if not closed:
        warn.append(
            f"{source}: no repeat found and the last frame is far from the first "
            f"({ratio:.0%} of the motion): this looks like part of a beat, so the period "
            f"({est.period:.3g} s, the trace's span) is unreliable; trace a whole beat or give the period"
        )


def _finish(
    time: np.ndarray,
    phi: np.ndarray,
    *,
    source: str,
    period: float | None,
    meta: dict,
    warn: list[str],
) -> Trace:
    trace = make_trace(time, phi, period=period, source=source, meta=meta, warnings=tuple(warn))
    if period is not None:
        estimate_period(trace.time, trace.phi, period=period)  # ≥ 3 frames per beat
    else:
        _flag_open_beat(trace, source, warn, meta)
        trace = make_trace(time, phi, period=period, source=source, meta=meta, warnings=tuple(warn))
    # Raise only once everything loaded: a failed load emits nothing half-done.
    for msg in warn[:MAX_RAISED_WARNINGS]:
        _warnings.warn(msg, CiliaWarning, stacklevel=3)
    if len(warn) > MAX_RAISED_WARNINGS:
        _warnings.warn(
            f"{source}: {len(warn) - MAX_RAISED_WARNINGS} more warnings (see trace.warnings)",
            CiliaWarning,
            stacklevel=3,
        )
    return trace


def _angle_trace(
    table: _Table,
    *,
    n_rods: int | None,
    period: float | None,
    ignored: list[str],
    warn: list[str],
    time_unit: str | None = None,
    fps: float | None = None,
) -> Trace:
    import pandas as pd

    src = table.source
    cols = list(table.df.columns)
    phi_cols = [c for c in cols if c.startswith("phi_") and c[4:].isdigit()]
    data = {c: _numeric(table, c) for c in ["time", *phi_cols] if c in cols}
    if "time" in data:
        t = data["time"]
        dup = np.flatnonzero(np.diff(t) == 0)
        if dup.size:
            i = int(dup[0])
            raise CiliaInputError(
                f"{src}, line {table.lines[i + 1]}: time {t[i]:g} repeats line "
                f"{table.lines[i]}; duplicate frame?"
            )
        back = np.flatnonzero(np.diff(t) < 0)
        if back.size:
            i = int(back[0])
            raise CiliaInputError(
                f"{src}, line {table.lines[i + 1]}: time goes back from {t[i]:g} to "
                f"{t[i + 1]:g}; rows must be in time order"
            )
    fps_source, unit = "from time", "s"
    if "time" in data and time_unit in ("ms", "frames"):
        data["time"], _, unit, fps_source = _timebase(
            data["time"], time_unit=time_unit, integer=True, fps=fps, source=src, warn=warn)
    df = pd.DataFrame(data)
    base = angle_table_from_frame(df, source=src, period=None)
    if np.abs(base.phi).max() > 4 * np.pi:
        raise CiliaInputError(
            f"{src}: angles reach {np.abs(base.phi).max():.3g}; they must be radians "
            "(degrees?)"
        )
    for name in ignored:
        warn.append(f"{src}: {name} is ignored for an angle table (angles are already in rad "
                    "from the wall normal)")
    n_file = base.n_rods
    phi = base.phi
    if n_rods is not None and n_rods != n_file:
        phi = resample_chain(phi, n_rods)
    phi = unwrap_angles(phi)
    n = phi.shape[1]
    meta = {
        "format": "angle-table",
        "n_rods": n,
        "n_rods_file": n_file,
        "units": "rod lengths",
        "pixel_size_um": None,
        "fps": float(1.0 / np.median(np.diff(base.time))),
        "fps_source": fps_source,
        "time_unit": unit,
        "y_axis": "up",
        "wall_angle": 0.0,
        "wall_angle_source": "file",
        "length": float(n_file),
        "length_um": None,
        "rod_length_um": None,
    }
    return _finish(base.time, phi, source=src, period=period, meta=meta, warn=warn)


# --------------------------------------------------------------------------- public entry


def _checked_number(name: str, value: object, *, positive: bool, origin: str = "") -> float:
    """``value`` as a finite float (and > 0 if ``positive``), or a message naming it.

    Options and the file's ``# fps:`` / ``# wall_angle:`` lines go through this same
    check, so a directive cannot smuggle in what the keyword would refuse.
    """
    what = "a positive number" if positive else "a finite number"
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        v = math.nan
    if not math.isfinite(v) or (positive and not v > 0):
        raise CiliaInputError(f"{origin}{name} must be {what}, got {_shorten(repr(value), 40)}")
    return v


def _check_options(n_rods, fps, pixel_size, wall_angle, length_policy, period, max_bytes) -> None:
    if n_rods is not None:
        ok = not isinstance(n_rods, bool) and isinstance(n_rods, int | np.integer | float)
        if not (ok and math.isfinite(n_rods) and int(n_rods) == n_rods and n_rods >= 1):
            raise CiliaInputError(f"n_rods must be a whole number ≥ 1, got {_shorten(repr(n_rods), 40)}")
    for name, v in (("fps", fps), ("pixel_size", pixel_size), ("period", period)):
        if v is not None:
            _checked_number(name, v, positive=True)
    if wall_angle is not None:
        _checked_number("wall_angle (radians)", wall_angle, positive=False)
    if length_policy not in ("scale", "truncate"):
        raise CiliaInputError(
            f"length_policy must be 'scale' or 'truncate', got {_shorten(repr(length_policy), 40)}"
        )
    if not (isinstance(max_bytes, int) and max_bytes > 0):
        raise CiliaInputError(f"max_bytes must be a positive whole number, got {max_bytes!r}")


def load_trace(
    path: str | Path,
    *,
    n_rods: int | None = None,
    fps: float | None = None,
    pixel_size: float | None = None,
    wall_angle: float | None = None,
    length_policy: Literal["scale", "truncate"] = "scale",
    period: float | None = None,
    max_bytes: int = 50_000_000,
    time_unit: Literal["s", "ms", "frames"] | None = None,
) -> Trace:
    """Load a trace in any supported layout (see the module docstring) as N rods.

    Polylines are resampled at equal arc length into ``n_rods`` rods (default
    :data:`DEFAULT_N_RODS`; an angle table keeps its own N). ``pixel_size`` is µm per
    pixel, ``fps`` frames per second, ``wall_angle`` the wall direction in radians;
    all three are recorded in ``trace.meta``. Frames traced more than 10% off the
    median length are warned about (``trace.warnings`` and :class:`CiliaWarning`) and
    handled by ``length_policy``. ``time_unit`` says what the time column holds ("s",
    "ms" or "frames", then divided by ``fps``); by default whole numbers are frame
    numbers and anything else seconds. Either a complete :class:`Trace` comes back or a
    :class:`CiliaInputError` naming the file, line and problem (at most
    :data:`MAX_MESSAGE` characters) is raised; nothing else escapes.
    """
    source = _shorten(str(path), 120)
    try:
        return _load_trace(
            path, n_rods=n_rods, fps=fps, pixel_size=pixel_size, wall_angle=wall_angle,
            length_policy=length_policy, period=period, max_bytes=max_bytes, time_unit=time_unit,
        )
    except CiliaInputError as exc:
        raise CiliaInputError(_shorten(str(exc))) from None
    except MemoryError:
        raise CiliaInputError(f"{source}: too large to read in the memory available") from None
    except RecursionError:
        raise CiliaInputError(f"{source}: too deeply nested to read") from None
    except Exception as exc:  # a case the checks above missed: still one clear error type
        raise CiliaInputError(
            _shorten(f"{source}: cannot be read as a trace ({type(exc).__name__}: {exc})")
        ) from exc


def _load_trace(
    path: str | Path,
    *,
    n_rods: int | None,
    fps: float | None,
    pixel_size: float | None,
    wall_angle: float | None,
    length_policy: Literal["scale", "truncate"],
    period: float | None,
    max_bytes: int,
    time_unit: Literal["s", "ms", "frames"] | None,
) -> Trace:
    _check_options(n_rods, fps, pixel_size, wall_angle, length_policy, period, max_bytes)
    if time_unit not in (None, "s", "ms", "frames"):
        raise CiliaInputError(f"time_unit must be 's', 'ms' or 'frames', got {time_unit!r}")
    n_rods = None if n_rods is None else int(n_rods)
    path = Path(path)
    source = str(path)
    warn: list[str] = []
    try:
        st = path.stat()  # follows symlinks: a link to /dev/zero is a device
    except FileNotFoundError:
        raise CiliaInputError(f"{source}: no such file or folder") from None
    except OSError as exc:
        raise CiliaInputError(f"{source}: cannot be opened ({exc.strerror})") from None
    if not (stat.S_ISDIR(st.st_mode) or stat.S_ISREG(st.st_mode)):
        raise CiliaInputError(
            f"{source}: {_kind_of(st.st_mode)}, not a trace file; only regular files are read"
        )
    if stat.S_ISDIR(st.st_mode) or zipfile.is_zipfile(path):
        if not stat.S_ISDIR(st.st_mode) and st.st_size > max_bytes:
            raise CiliaInputError(
                f"{source}: {st.st_size / 1e6:.1f} MB, over the limit of "
                f"{max_bytes / 1e6:g} MB (max_bytes)"
            )
        fr = _imagej_frames(path, fps, max_bytes, warn)
        units = "um" if pixel_size is not None else "px"
        return _frames_to_trace(
            fr, source=source, n_rods=n_rods or DEFAULT_N_RODS, pixel_size=pixel_size,
            units=units, wall_angle=wall_angle, wall_source="given",
            length_policy=length_policy, period=period, warn=warn,
        )
    table = _parse_table(_decode(_read_bounded(path, max_bytes, source), source), source)
    cols = list(table.df.columns)
    d = table.directives
    if wall_angle is None and "wall_angle" in d:
        wall_angle = _checked_number(
            "wall_angle", d["wall_angle"], positive=False, origin=f"{source}: the '# wall_angle:' line: "
        )
        wall_source = "file"
    else:
        wall_source = "given"
    if fps is None and "fps" in d:
        fps = _checked_number("fps", d["fps"], positive=True, origin=f"{source}: the '# fps:' line: ")
    file_units = d.get("units", "").lower().replace("µ", "u")
    if file_units in ("um", "micron", "microns", "micrometre", "micrometer"):
        if pixel_size is not None:
            warn.append(f"{source}: the file states µm coordinates; pixel_size is ignored")
            pixel_size = None
        units = "um"
    elif pixel_size is not None:
        units = "um"
    elif file_units in ("px", "pixel", "pixels"):
        units = "px"
    else:
        units = file_units or None  # decided per layout below
    opts = dict(
        source=source, pixel_size=pixel_size, wall_angle=wall_angle,
        wall_source=wall_source, length_policy=length_policy, period=period, warn=warn,
    )

    if table.header:
        if "phi_1" in cols:
            ignored = [
                name for name, v in (("pixel_size", pixel_size), ("wall_angle", wall_angle))
                if v is not None
            ]
            return _angle_trace(table, n_rods=n_rods, period=period, ignored=ignored, warn=warn,
                                time_unit=time_unit, fps=fps)
        if {"x", "y"} <= set(cols) and "point" in cols and ({"time", "frame"} & set(cols)):
            fr = _long_frames(table, fps, warn, time_unit)
            if d.get("y_axis", "").lower() == "down":
                fr.y_down = True
            return _frames_to_trace(
                fr, n_rods=n_rods or DEFAULT_N_RODS, units=units or "file units", **opts
            )
        if {"x", "y"} <= set(cols):
            missing = [c for c in ("point",) if c not in cols]
            if "time" not in cols and "frame" not in cols:
                raise CiliaInputError(
                    f"{source}: X/Y columns but no time, frame or point column: this looks "
                    "like one ImageJ XY-coordinates file (one frame); load the folder or "
                    ".zip holding one such file per frame"
                )
            raise CiliaInputError(f"{source}: missing column {missing[0]!r} (0 = base)")
        raise CiliaInputError(
            f"{source}: unknown columns ({_names(cols)}); expected time (or frame), "
            "point, x, y — or time, phi_1 … phi_N"
        )
    width = table.df.shape[1]
    if width == 4:
        fr = _poon_frames(table, fps, warn, time_unit)
        if d.get("y_axis", "").lower() == "up":
            fr.y_down = False
        return _frames_to_trace(fr, n_rods=n_rods or DEFAULT_N_RODS, units=units or "px", **opts)
    if width in (2, 3):
        raise CiliaInputError(
            f"{source}: {width} unnamed columns: this looks like one ImageJ XY-coordinates "
            "file (one frame); load the folder or .zip holding one such file per frame"
        )
    raise CiliaInputError(
        f"{source}: {width} unnamed columns; a headerless trace has 4 (point, x, y, time). "
        "Decimal commas in a comma-separated file would double the column count"
    )
