"""The Data tab's files: read an upload or a server file, re-read it when the units change.

The file behind the current trace is kept (:class:`~app.loading.TraceFile`), so a new
frame rate, pixel size or time unit re-reads it instead of waiting for another upload; a file that
cannot be read leaves the current trace and fit in place, with the reason in the tab.
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from cilia_core.errors import CiliaInputError

from . import problems_view, validate
from .controller import Controller
from .layout import Layout
from .loading import ReadOptions, TraceFile, read_trace

if TYPE_CHECKING:
    from cilia_core.trace import Trace

SHOWN_WARNINGS = 3


class Files:
    """The current file, its reading options, and the one being read."""

    def __init__(
        self,
        gui: Layout,
        fit: Controller,
        source: TraceFile | None,
        *,
        notify: Callable[..., None],
        set_quietly: Callable[[Any, Any], None],
        quietly: Callable[[], bool],
    ) -> None:
        self.gui = gui
        self.fit = fit
        self.source = source
        self.read_options = ReadOptions()
        self._candidate: tuple[TraceFile, ReadOptions] | None = None
        self._notify = notify
        self._set_quietly = set_quietly
        self._quietly = quietly
        self._lock = threading.Lock()
        self._load_lock = threading.RLock()

    def adopt(self) -> None:
        """The file just read is now the current one (its fit arrived)."""
        with self._lock:
            if self._candidate is not None:
                (self.source, self.read_options), self._candidate = self._candidate, None

    def load(self, source: TraceFile, *, uploaded: bool, same_file: bool = False) -> bool:
        """Read ``source`` and fit it; a new file starts at its own N and without the old file's effects.

        GUI callbacks run concurrently (an fps change, then an upload): one load at a time,
        so the later one is the one that stays.
        """
        with self._load_lock:
            return self._load(source, uploaded=uploaded, same_file=same_file)

    def _load(self, source: TraceFile, *, uploaded: bool, same_file: bool) -> bool:
        try:
            opts = self.options_from_gui()
            trace = read_trace(source, opts)
        except CiliaInputError as exc:
            title = f"Uploaded, but could not read {source.name}" if uploaded else f"Could not read {source.name}"
            body = f"{exc} — the current trace and fit are kept."
            self.gui.upload_md.content = f"⚠ **{title}.** {body}"
            self._notify(title, body, color="yellow")
            return False
        except Exception as exc:  # the core should raise CiliaInputError; be safe anyway
            traceback.print_exc()
            self._notify(f"Could not read {source.name}", f"internal error ({type(exc).__name__})", color="yellow")
            return False
        self.gui.upload_md.content = ""
        if trace.warnings:
            more = len(trace.warnings) - 1
            self._notify(f"{source.name}: {len(trace.warnings)} warning(s)",
                         trace.warnings[0] + (f" (and {more} more in the Data tab)" if more else ""), color="yellow")
        with self._lock:
            self._candidate = (source, opts)
        with self.fit.lock:
            self.fit.candidate = trace
        g = self.gui
        if not same_file:  # a re-read keeps the user's N and effects
            g.n_rods.max = max(g.n_rods.max, trace.n_rods)
            self._set_quietly(g.n_rods, trace.n_rods)
            for box in g.effect_boxes.values():  # one trace's effects are not the next one's baseline
                self._set_quietly(box, False)
        self.fit.request(label="upload" if uploaded else "file", force=True)
        return True

    def options_from_gui(self) -> ReadOptions:
        """The Data tab's reading options, checked (app/validate.py); raises CiliaInputError."""
        g = self.gui
        fps, px = validate.upload_options(g.fps.value, g.pixel_size.value)
        unit = validate.choice("time column", g.time_unit.value, problems_view.TIME_UNITS)
        return ReadOptions(fps=fps, pixel_size=px, time_unit=problems_view.time_unit_option(unit))  # type: ignore[arg-type]

    def reread(self) -> None:
        """A new frame rate, pixel size or time unit re-reads the current file."""
        if self._quietly():
            return
        try:
            self.options_from_gui()
        except CiliaInputError as exc:
            self._revert_read_options()
            self._notify("Value rejected", f"{exc}; fps and µm per pixel must be ≥ 0 (0 = from the file).",
                         color="yellow")
            return
        with self._lock:  # the newest file: one still being fitted counts
            newest = self._candidate[0] if self._candidate is not None else self.source
        if newest is None:
            return
        if not self.load(newest, uploaded=False, same_file=True):
            self._revert_read_options()

    def _revert_read_options(self) -> None:
        self._set_quietly(self.gui.fps, self.read_options.fps or 0.0)
        self._set_quietly(self.gui.pixel_size, self.read_options.pixel_size or 0.0)
        self._set_quietly(self.gui.time_unit, self.read_options.time_unit or "auto")

    def show_trace(self, trace: Trace) -> None:
        g = self.gui
        meta = trace.meta
        units = [f"format {meta['format']}" if meta.get("format") else "",
                 f"units {meta['units']}" if meta.get("units") else "",
                 f"pixel size {meta['pixel_size_um']:g} µm" if meta.get("pixel_size_um") else "pixel size: none",
                 f"{meta['fps']:g} fps" if meta.get("fps") else "fps: times from the file",
                 f"cilium {meta['length_um']:.3g} µm" if meta.get("length_um") else ""]
        period = f"{trace.period * 1e3:.1f} ms (from the file)" if trace.period else "estimated at the fit"
        warns = list(trace.warnings)
        shown = "".join(f"\n- ⚠ {w}" for w in warns[:SHOWN_WARNINGS])
        g.trace_md.content = (f"**Trace** `{trace.source or 'trace'}`: {trace.n_frames} frames, {trace.n_rods} rods, "
                              f"period {period}.\n\n<small>{' · '.join(u for u in units if u)}</small>{shown}")
        rest = warns[SHOWN_WARNINGS:]
        g.warnings_folder.label = f"{len(rest)} more warning(s)"
        g.warnings_folder.visible = bool(rest)
        g.warnings_md.content = "\n".join(f"- ⚠ {w}" for w in rest)

