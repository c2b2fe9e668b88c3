"""Bound an upload while it streams, and give its memory back.

Viser assembles an upload from 512 KiB ``FileTransferPart`` messages and checks
nothing but their count, so a 100 MB file used to be buffered whole before the app's
20 MB check ran, and its bytes then stayed in the button's value. :func:`guard_uploads`
replaces viser's two upload handlers on one tab's GUI with checking ones:

- the start message is refused when its declared size (or part count) is over the
  limit: nothing is buffered;
- a part is refused, and the parts already buffered are dropped, as soon as the bytes
  received pass the limit or the declared size (a client may lie about the size);
- after the app has read an upload, the button's value is emptied, and the C heap is
  trimmed (glibc's ``malloc_trim``) so the freed buffers go back to the system.

These are viser internals (``GuiApi._handle_file_transfer_*``,
``_current_file_upload_states``); pyproject.toml pins the tested viser versions.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import threading
from collections.abc import Callable
from typing import Any

from viser import _messages
from viser._gui_handles import UploadedFile

#: viser's client sends parts of 512 KiB; a part larger than this is not from it.
MAX_PART_BYTES = 1024 * 1024
CLIENT_PART_BYTES = 512 * 1024

_libc: Any = None
_libc_lock = threading.Lock()


def release_memory() -> None:
    """Hand freed heap memory back to the operating system (glibc only; else a no-op)."""
    global _libc
    with _libc_lock:
        if _libc is None:
            try:
                _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                _libc.malloc_trim.argtypes = [ctypes.c_size_t]
            except (OSError, AttributeError):
                _libc = False
        if _libc:
            _libc.malloc_trim(0)


def guard_uploads(gui: Any, *, limit: int, refuse: Callable[[str, str], None]) -> None:
    """Enforce ``limit`` bytes on every upload to this tab's GUI while it streams.

    ``refuse(filename, reason)`` is called (from viser's event loop) when an upload
    is refused; it should notify the user and return quickly.
    """
    iface = gui._websock_interface
    states: dict[str, dict] = gui._current_file_upload_states
    start_orig = gui._handle_file_transfer_start
    part_orig = gui._handle_file_transfer_part
    max_parts = math.ceil(limit / CLIENT_PART_BYTES) + 1

    def start(client_id: Any, message: _messages.FileTransferStartUpload) -> None:
        size, parts = message.size_bytes, message.part_count
        if not (isinstance(size, int) and isinstance(parts, int)) or size < 0 or parts < 0:
            refuse(message.filename, "the upload's size is not valid")
            return
        if size > limit or parts > max_parts:
            refuse(message.filename, f"{size / 1e6:.1f} MB, over the limit of {limit / 1e6:g} MB")
            return
        start_orig(client_id, message)

    def part(client_id: Any, message: _messages.FileTransferPart) -> None:
        state = states.get(message.transfer_uuid)
        if state is None:
            return
        content = message.content
        if not isinstance(content, bytes | bytearray | memoryview) or len(content) > MAX_PART_BYTES:
            _drop(message.transfer_uuid, state, "a part of the upload is not valid")
            return
        received = state["transferred_bytes"] + len(content)
        if received > min(limit, state["total_bytes"]):
            what = "the limit" if received > limit else "its declared size"
            _drop(message.transfer_uuid, state, f"more bytes than {what} ({limit / 1e6:g} MB limit)")
            return
        part_orig(client_id, message)

    def _drop(uuid: str, state: dict, reason: str) -> None:
        states.pop(uuid, None)
        state["parts"].clear()
        refuse(state.get("filename", "upload"), reason)
        release_memory()

    iface.unregister_handler(_messages.FileTransferStartUpload, start_orig)
    iface.unregister_handler(_messages.FileTransferPart, part_orig)
    iface.register_handler(_messages.FileTransferStartUpload, start)
    iface.register_handler(_messages.FileTransferPart, part)


def forget_upload(handle: Any) -> None:
    """Empty an upload button's value once the app has read it, and trim the heap."""
    try:
        handle._impl.value = UploadedFile(name=handle._impl.value.name, content=b"")
    except AttributeError:
        pass
    release_memory()
