"""Uploaded files in the app: private temp folders, a killable load, no server paths.

Uploads go to ``cilia-upload-<pid>-*`` folders that are removed after the load, on
shutdown (SIGTERM included, see :func:`cleanup_uploads`) and, if the server was
killed, at the next start (:func:`sweep_stale_uploads`). The load itself runs in a
worker process (:func:`cilia_core.isolated.load_isolated`) killed after
:data:`~cilia_core.isolated.LOAD_TIMEOUT_S`. Messages name the uploaded file only.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import os
import re
import shutil
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from cilia_core.errors import CiliaInputError
from cilia_core.isolated import LOAD_TIMEOUT_S, load_isolated

if TYPE_CHECKING:
    from cilia_core.trace import Trace

UPLOAD_PREFIX = "cilia-upload-"
#: Folders without a live owner older than this are swept at start-up.
STALE_AFTER_S = 3600.0

_live_dirs: set[str] = set()
_live_lock = threading.Lock()


# ------------------------------------------------------------------ upload folders
@contextlib.contextmanager
def upload_dir() -> Iterator[Path]:
    """A private ``cilia-upload-<pid>-*`` folder, removed on exit and on shutdown."""
    tmp = tempfile.mkdtemp(prefix=f"{UPLOAD_PREFIX}{os.getpid()}-")
    with _live_lock:
        _live_dirs.add(tmp)
    try:
        yield Path(tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        with _live_lock:
            _live_dirs.discard(tmp)


def cleanup_uploads() -> int:
    """Remove every upload folder this process still holds (shutdown, SIGTERM)."""
    with _live_lock:
        dirs = list(_live_dirs)
        _live_dirs.clear()
    for d in dirs:
        shutil.rmtree(d, ignore_errors=True)
    return len(dirs)


atexit.register(cleanup_uploads)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale_uploads(root: str | Path | None = None, *, now: float | None = None) -> list[str]:
    """Remove ``cilia-upload-*`` folders left by a server that was killed (SIGKILL, crash).

    A folder is stale when the process id in its name is gone, or, for names without
    one (older versions), when it is older than :data:`STALE_AFTER_S`. Only folders
    owned by this user are touched.
    """
    root = Path(root or tempfile.gettempdir())
    now = time.time() if now is None else now
    removed = []
    try:
        entries = list(root.glob(f"{UPLOAD_PREFIX}*"))
    except OSError:
        return removed
    for entry in entries:
        try:
            st = entry.lstat()
        except OSError:
            continue
        if not entry.is_dir() or entry.is_symlink() or st.st_uid != os.getuid():
            continue
        m = re.match(rf"{UPLOAD_PREFIX}(\d+)-", entry.name)
        if m:
            pid = int(m.group(1))
            stale = pid != os.getpid() and not _pid_alive(pid)
        else:
            stale = now - st.st_mtime > STALE_AFTER_S
        if stale:
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry.name)
    return removed


_TMP_PATH = re.compile(r"(?:/[^\s:,'\"]*)?/" + UPLOAD_PREFIX + r"[^\s:,'\"]*")


_ABS_PATH = re.compile(r"(?<![\w.:/])(?:/[^\s/:,;'\"()]+){2,}/?")


def hide_paths(text: str) -> str:
    """``text`` with every absolute server path shortened to its last part (file name)."""
    return _ABS_PATH.sub(lambda m: m.group(0).rstrip("/").rsplit("/", 1)[-1], text)


def scrub(text: str, path: Path, name: str) -> str:
    """``text`` with the server's temp path of an upload replaced by the user's file name."""
    text = text.replace(str(path), name).replace(str(path.parent) + "/", "")
    return _TMP_PATH.sub(name, text)


def load_upload(
    name: str,
    content: bytes,
    *,
    fps: float | None = None,
    pixel_size: float | None = None,
    time_unit: str | None = None,
    timeout: float = LOAD_TIMEOUT_S,
) -> Trace:
    """Read uploaded bytes as a trace, in a killable worker; messages name only ``name``.

    The bytes are written under a short fixed name that keeps the extension (a zip
    or a .csv must still be recognised), so no message can carry a server path.
    """
    safe = (Path(name or "upload").name or "upload")[:80]
    suffix = Path(safe).suffix[:10] if re.fullmatch(r"\.[A-Za-z0-9]{1,10}", Path(safe).suffix) else ""
    with upload_dir() as tmp:
        path = tmp / f"upload{suffix}"
        path.write_bytes(content)
        try:
            trace = load_isolated(path, timeout=timeout, fps=fps, pixel_size=pixel_size,
                                  time_unit=time_unit)
        except CiliaInputError as exc:
            raise CiliaInputError(scrub(str(exc), path, safe)) from None
    meta = dict(trace.meta)
    if "files" in meta:
        meta["files"] = [scrub(str(f), path, safe) for f in meta["files"]]
    return dataclasses.replace(
        trace,
        source=safe,
        meta=meta,
        warnings=tuple(scrub(w, path, safe) for w in trace.warnings),
    )
