"""The ``imagej-xy`` layout: a folder or zip of ImageJ "XY coordinates" exports, one per frame."""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import CiliaInputError
from ._shared import (
    DEFAULT_FPS,
    MAX_FRAMES,
    MAX_IMAGEJ_FRAMES,
    Frames,
    check_frame_count,
    check_points,
    names,
    natural_key,
    shorten,
)
from .sniff import decode, read_bounded, sniff_table
from .table import check_coordinates, numeric

_XY_SUFFIXES = {".txt", ".csv", ".tsv", ".xy", ".xls", ".dat", ""}


def _polyline(data: bytes, source: str) -> np.ndarray:
    """One frame's X, Y columns (with or without a header or a leading index column)."""
    table = sniff_table(data, source)
    cols = table.columns
    if table.header:
        if "x" not in cols or "y" not in cols:
            raise CiliaInputError(
                f"{source}: no X and Y columns (found: {names(cols)}); expected an "
                "ImageJ 'XY coordinates' export"
            )
        cx, cy = "x", "y"
    elif len(cols) == 2:
        cx, cy = "0", "1"
    elif len(cols) == 3:
        idx = numeric(table, "0", "index")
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
    x, y = numeric(table, cx, "X"), numeric(table, cy, "Y")
    check_coordinates(table, {"X": x, "Y": y})
    check_points(source, f"line {table.lines[0]}", len(x))
    return np.column_stack([x, y])


def _wanted(name: str) -> bool:
    base = name.rsplit("/", 1)[-1]
    return (
        bool(base)
        and not base.startswith(".")
        and "__MACOSX" not in name
        and not base.lower().startswith("readme")
        and Path(base).suffix.lower() in _XY_SUFFIXES
    )


def _folder_members(path: Path, max_bytes: int) -> list[tuple[str, bytes]]:
    files = []
    for n, p in enumerate(path.iterdir()):
        if n > 2 * MAX_FRAMES:
            raise CiliaInputError(f"{path}: more than {2 * MAX_FRAMES:,} entries in the folder")
        if _wanted(p.name) and p.is_file():
            files.append(p)
    files.sort(key=lambda p: natural_key(p.name))
    check_frame_count(str(path), len(files), MAX_IMAGEJ_FRAMES)
    out, budget = [], max_bytes
    for p in files:
        raw = read_bounded(p, budget, str(p))  # also refuses FIFOs, devices
        budget -= len(raw)
        out.append((str(p), raw))
    return out


def _zip_members(path: Path, max_bytes: int) -> list[tuple[str, bytes]]:
    out: list[tuple[str, bytes]] = []
    try:
        with zipfile.ZipFile(path) as zf:
            if "[Content_Types].xml" in zf.namelist():
                raise CiliaInputError(
                    f"{path}: this is an Excel/Office workbook, not a zip of ImageJ "
                    "XY files; export the sheet as CSV"
                )
            infos = sorted(
                (i for i in zf.infolist() if not i.is_dir() and _wanted(i.filename)),
                key=lambda i: natural_key(i.filename),
            )
            check_frame_count(str(path), len(infos), MAX_IMAGEJ_FRAMES)
            total = sum(i.file_size for i in infos)
            if total > max_bytes:
                raise CiliaInputError(
                    f"{path}: unpacks to {total / 1e6:.1f} MB, over the limit of "
                    f"{max_bytes / 1e6:g} MB (max_bytes)"
                )
            budget = max_bytes
            for i in infos:
                name = f"{path}:{shorten(i.filename, 80)}"
                try:
                    # Read at most the remaining budget: the sizes in the directory
                    # can lie (a zip bomb), the decompressed stream cannot.
                    with zf.open(i) as fh:
                        raw = fh.read(budget + 1)
                except (zlib.error, EOFError, zipfile.BadZipFile) as exc:
                    raise CiliaInputError(
                        f"{name}: damaged compressed data ({shorten(str(exc), 60)})"
                    ) from None
                except (NotImplementedError, RuntimeError) as exc:  # method, password
                    raise CiliaInputError(f"{name}: cannot be unpacked ({shorten(str(exc), 80)})") from None
                if len(raw) > budget:
                    raise CiliaInputError(
                        f"{path}: unpacks to more than the limit of {max_bytes / 1e6:g} MB (max_bytes)"
                    )
                budget -= len(raw)
                out.append((name, raw))
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise CiliaInputError(f"{path}: damaged zip archive ({shorten(str(exc), 80)})") from None
    return out


def xy_members(path: Path, max_bytes: int) -> list[tuple[str, bytes]]:
    """(display name, bytes) of the per-frame files in a folder or zip, natural order."""
    out = _folder_members(path, max_bytes) if path.is_dir() else _zip_members(path, max_bytes)
    if not out:
        raise CiliaInputError(
            f"{path}: no coordinate files (.txt, .csv, .xy, …) found; expected one ImageJ "
            "XY-coordinates export per frame"
        )
    return out


def _refuse_folder_of_traces(path: Path, members: list, name: str, raw: bytes) -> None:
    """A folder whose files are whole traces (not one ImageJ frame each) says so."""
    try:
        table = sniff_table(decode(raw, name), name)
    except CiliaInputError:
        return
    cols = set(table.columns)
    kind = ("angle table" if "phi_1" in cols else
            "long-CSV trace" if {"point", "x", "y"} <= cols else
            "headerless point, x, y, time trace" if not table.header and len(cols) == 4 else None)
    if kind is None:
        return
    shown_names = [n.rsplit("/", 1)[-1] for n, _ in members]
    shown = ", ".join(shown_names[:3]) + (", …" if len(shown_names) > 3 else "")
    raise CiliaInputError(
        f"{path}: a folder of {len(shown_names)} files ({shown}), and {name.rsplit('/', 1)[-1]} is "
        f"a whole trace ({kind}), not one ImageJ XY frame; load one trace file, or fit them "
        f"all with: cilia batch {path}/*.csv --out DIR"
    )


def imagej_frames(path: Path, fps: float | None, max_bytes: int, warn: list[str]) -> Frames:
    """Every member file as one frame; time = frame index / ``fps``."""
    members = xy_members(path, max_bytes)
    polylines = []
    for name, raw in members:
        try:
            polylines.append(_polyline(decode(raw, name), name))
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
    files = [n for n, _ in members]
    return Frames(
        t, polylines, "imagej-xy", True, unit, fps_used, fps_source,
        [n.rsplit("/", 1)[-1] for n in files], files=files,
    )
