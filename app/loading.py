"""Reading traces for the app: the current file is kept, so new units re-read it.

A :class:`TraceFile` holds what the user gave (the uploaded bytes, or the path of the
start file) and its display name; :func:`read_trace` reads it with the reading options
of the Data tab (frame rate, pixel size). Changing those options re-reads the same
file instead of waiting for a new upload. Messages name the file, never a server path.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

from cilia_core.errors import CiliaInputError
from cilia_core.formats import load_trace

if TYPE_CHECKING:
    from cilia_core.trace import Trace

MAX_UPLOAD_BYTES = 20 * 1024 * 1024


@dataclasses.dataclass(frozen=True)
class ReadOptions:
    """Reading options that change what a file means (None: from the file)."""

    fps: float | None = None
    pixel_size: float | None = None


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


def load_trace_file(path: Path, *, fps: float | None = None, pixel_size: float | None = None) -> Trace:
    """Read a trace in any format ``cilia_core.formats`` knows; the source is the file's name."""
    trace = load_trace(path, fps=fps, pixel_size=pixel_size)
    return _named(trace, Path(path).name, str(path))


def read_trace(source: TraceFile, options: ReadOptions) -> Trace:
    """Read ``source`` with ``options``; raises CiliaInputError naming the file only."""
    if source.content is not None:
        if len(source.content) > MAX_UPLOAD_BYTES:
            raise CiliaInputError(f"{source.name}: {len(source.content)} bytes (limit 20 MB)")
        if not source.content:
            raise CiliaInputError(f"{source.name} is empty")
        with tempfile.TemporaryDirectory(prefix="cilia-upload-") as tmp:
            path = Path(tmp) / source.name
            path.write_bytes(source.content)
            try:
                trace = load_trace(path, fps=options.fps, pixel_size=options.pixel_size)
            except CiliaInputError as exc:
                raise CiliaInputError(_scrub(str(exc), str(path), source.name)) from None
            return _named(trace, source.name, str(path))
    assert source.path is not None
    try:
        trace = load_trace(source.path, fps=options.fps, pixel_size=options.pixel_size)
    except CiliaInputError as exc:
        raise CiliaInputError(_scrub(str(exc), str(source.path), source.name)) from None
    return _named(trace, source.name, str(source.path))


def _scrub(text: str, path: str, name: str) -> str:
    return text.replace(path, name).replace(str(Path(path).parent) + "/", "")


def _named(trace: Trace, name: str, path: str) -> Trace:
    """The trace with its file name as source and no server path in its warnings."""
    return dataclasses.replace(trace, source=name, warnings=tuple(_scrub(w, path, name) for w in trace.warnings))
