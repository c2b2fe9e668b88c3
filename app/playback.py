"""Playback of one tab: a thread that advances the phase while *Play* is on."""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable

FRAME_SECONDS = 1.0 / 25.0


class Player:
    """Advances the phase at ``speed()`` beats per second and calls ``on_frame(phase)``."""

    def __init__(self, *, speed: Callable[[], float], on_frame: Callable[[float], None], name: str) -> None:
        self._speed = speed
        self._on_frame = on_frame
        self._play = threading.Event()
        self._closed = threading.Event()
        self.phase = 0.0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    @property
    def playing(self) -> bool:
        return self._play.is_set()

    def toggle(self) -> bool:
        """Start or stop; returns whether it now plays."""
        if self._play.is_set():
            self._play.clear()
        else:
            self._play.set()
        return self._play.is_set()

    def stop(self) -> None:
        self._play.clear()

    def _loop(self) -> None:
        last = time.perf_counter()
        while not self._closed.is_set():
            if not self._play.wait(timeout=0.5) or self._closed.is_set():
                last = time.perf_counter()
                continue
            now = time.perf_counter()
            self.phase = (self.phase + (now - last) * float(self._speed())) % 1.0
            last = now
            try:
                self._on_frame(self.phase)
            except Exception:
                if self._closed.is_set():
                    return
                traceback.print_exc()
            time.sleep(FRAME_SECONDS)

    def close(self) -> None:
        self._closed.set()
        self._play.set()
