"""Reading traces for the app: the current file is kept, so new units re-read it.

A :class:`TraceFile` holds what the user gave (the uploaded bytes, or the path of the
start file) and its display name; :func:`read_trace` reads it with the reading options
of the Data tab (frame rate, pixel size, time unit). Changing those options re-reads
the same file instead of waiting for a new upload. Uploaded bytes are read by
:func:`app.loader.load_upload` (a killable worker process). Messages name the file,
never a server path.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from cilia_core.errors import CiliaInputError
from cilia_core.formats import load_trace

from .loader import hide_paths, load_upload

if TYPE_CHECKING:
    from cilia_core.trace import Trace

#: The one upload limit: checked while an upload streams (app/uploads.py) and again here.
MAX_UPLOAD_BYTES = 20 * 1024 * 1024
TimeUnit = Literal["s", "ms", "frames"]


@dataclasses.dataclass(frozen=True)
class ReadOptions:
    """Reading options that change what a file means (None: from the file)."""

    fps: float | None = None
    pixel_size: float | None = None
    time_unit: TimeUnit | None = None  # None: whole numbers are frames, anything else seconds


@dataclasses.dataclass(frozen=True)
class TraceFile:
    """The file behind the current trace: uploaded bytes, or a path on the server."""

    name: str
    content: bytes | None = None
    path: Path | None = None

    @classmethod
    def upload(cls, name: str, content: bytes) -> TraceFile:
        return cls(name=Path(name or "upload").name or "upload", content=content)

    @classmethod
    def local(cls, path: Path) -> TraceFile:
        return cls(name=Path(path).name, path=Path(path))


def load_trace_file(
    path: Path, *, fps: float | None = None, pixel_size: float | None = None, time_unit: TimeUnit | None = None
) -> Trace:
    """Read a trace in any format ``cilia_core.formats`` knows; the source is the file's name."""
    trace = load_trace(path, fps=fps, pixel_size=pixel_size, time_unit=time_unit)
    return _named(trace, Path(path).name, str(path))


def read_trace(source: TraceFile, options: ReadOptions) -> Trace:
    """Read ``source`` with ``options``; raises CiliaInputError naming the file only."""
    if source.content is not None:
        if len(source.content) > MAX_UPLOAD_BYTES:
            limit = MAX_UPLOAD_BYTES // (1024 * 1024)
            raise CiliaInputError(f"{source.name}: {len(source.content)} bytes (limit {limit} MB)")
        if not source.content:
            raise CiliaInputError(f"{source.name} is empty")
        # In a worker process killed after a time limit; messages name only the file.
        return load_upload(source.name, source.content, fps=options.fps, pixel_size=options.pixel_size,
                           time_unit=options.time_unit)
    assert source.path is not None
    try:
        trace = load_trace(source.path, fps=options.fps, pixel_size=options.pixel_size, time_unit=options.time_unit)
    except CiliaInputError as exc:
        raise CiliaInputError(hide_paths(_scrub(str(exc), str(source.path), source.name))) from None
    return _named(trace, source.name, str(source.path))


def _scrub(text: str, path: str, name: str) -> str:
    return text.replace(path, name).replace(str(Path(path).parent) + "/", "")


def _named(trace: Trace, name: str, path: str) -> Trace:
    """The trace with its file name as source and no server path in its warnings."""
    return dataclasses.replace(trace, source=name, warnings=tuple(_scrub(w, path, name) for w in trace.warnings))
