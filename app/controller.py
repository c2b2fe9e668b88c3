"""Settings → fits for one tab: read and check the controls, queue fits, keep the last good one.

An invalid value (out of a slider's range, or refused by ``cilia_core``) is rejected
before any fit runs, with a message naming it, and every control goes back to the last
valid settings, so no control can get stuck on a value that fails every later change.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import traceback
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from cilia_core.errors import CiliaInputError, CiliaSolverError
from cilia_core.pipeline import check_params

from . import validate
from .fitting import FitParams, FitService, LatestOnlyWorker, trace_key
from .layout import Layout

if TYPE_CHECKING:
    from cilia_core.trace import Trace


@dataclasses.dataclass
class HistoryEntry:
    """One fit of the error history: what changed and the errors it reached."""

    label: str
    error: float
    residual: float


def slider_error(label: str, value: float, lo: float, hi: float, *, integer: bool) -> str | None:
    """Why a typed value does not belong to a slider, or None."""
    if not np.isfinite(value) or not lo <= value <= hi:
        return f"{label} must be in {lo:g}…{hi:g}, got {value:g}"
    if integer and value != int(value):
        return f"{label} must be a whole number, got {value:g}"
    return None


class Controller:
    """The trace, settings, fit and error history of one tab, and the rules that change them."""

    def __init__(
        self,
        gui: Layout,
        service: FitService,
        trace: Trace,
        params: FitParams,
        *,
        name: str,
        set_quietly: Callable[[Any, Any], None],
        notify: Callable[..., None],
        on_result: Callable[[Trace, FitParams, Any, bool], None],
        on_busy: Callable[[bool], None],
        closed: threading.Event,
    ) -> None:
        self.gui = gui
        self.service = service
        self.trace = trace
        self.candidate: Trace | None = None
        self.params = params
        self.result: Any = None
        self.histories: dict[tuple[str, int], list[HistoryEntry]] = {}
        self.lock = threading.RLock()
        self._set_quietly = set_quietly
        self._notify = notify
        self._on_result = on_result
        self._closed = closed
        self.worker: LatestOnlyWorker[Any] = LatestOnlyWorker(name=f"cilia-fit-{name}", on_busy=on_busy)

    @property
    def history(self) -> list[HistoryEntry]:
        """The error history of the trace and N on screen (other traces and N keep their own)."""
        n = self.result.n_rods if self.result is not None else (self.params.n_rods or self.trace.n_rods)
        return self.histories.setdefault((trace_key(self.trace), int(n)), [])

    # ------------------------------------------------------------ settings
    def settings(self) -> FitParams:
        """Read the controls into the settings of the next fit."""
        g = self.gui
        # Checked on the server (app/validate.py): a crafted message can send NaN, 1e308 or N = 1.
        return validate.fit_settings(
            n_rods=g.n_rods.value,
            n_intervals=g.n_intervals.value,
            damping=g.damping.value,
            stiffness_max=g.stiffness_max.value,
            smoothing_auto=g.smoothing_auto.value,
            smoothing_log=g.smoothing_log.value,
            control=g.control.value,
            effects={name: box.value for name, box in g.effect_boxes.items()},
            n_harmonics=g.n_harmonics.value,
        )

    def check(self) -> str | None:
        """The first problem with the values in the controls, or None."""
        g = self.gui
        try:
            p = self.settings()  # types and hard ranges (app/validate.py)
        except CiliaInputError as exc:
            return str(exc)
        for handle, label in ((g.n_rods, "N rods"), (g.n_intervals, "L intervals"), (g.smoothing_log, "log10 λ"),
                              (g.n_harmonics, "M harmonics")):
            problem = slider_error(label, float(handle.value), float(handle.min), float(handle.max),
                                   integer=handle is not g.smoothing_log)
            if problem:
                return problem
        try:
            check_params(n_rods=p.n_rods or 1, n_intervals=p.n_intervals, damping=p.damping,
                         stiffness_max=p.stiffness_max, smoothing=p.smoothing)
        except CiliaInputError as exc:
            return str(exc)
        return None

    def revert(self) -> None:
        """Put every control back to the last valid settings."""
        g, p = self.gui, self.params
        n = p.n_rods or self.trace.n_rods
        self._set_quietly(g.n_rods, n)
        self._set_quietly(g.n_intervals, p.n_intervals)
        self._set_quietly(g.damping, p.damping)
        self._set_quietly(g.stiffness_max, 0.0 if math.isinf(p.stiffness_max) else p.stiffness_max)
        self._set_quietly(g.smoothing_auto, p.smoothing is None)
        if p.smoothing is not None and p.smoothing > 0:
            self._set_quietly(g.smoothing_log, float(np.log10(p.smoothing)))
        g.smoothing_log.disabled = p.smoothing is None
        self._set_quietly(g.control, p.control)
        self._set_quietly(g.n_harmonics, p.n_harmonics)
        self.sync_law_controls()
        for name, box in g.effect_boxes.items():
            self._set_quietly(box, name in p.effects)

    def sync_law_controls(self) -> None:
        """M belongs to the smooth law: its slider is live only under that law."""
        self.gui.n_harmonics.disabled = self.gui.control.value != "smooth"

    # ------------------------------------------------------------- fitting
    def request(self, *, label: str | None = None, force: bool = False) -> int:
        """Queue a fit of the current (or just read) trace with the settings in the controls."""
        problem = self.check()
        if problem:
            self.revert()
            self._notify("Value rejected", f"{problem}; the last valid value is back.", color="yellow")
            if self.candidate is None:
                return 0
            params = self.params  # a new file still gets fitted with the last valid settings
        else:
            params = self.settings()
        with self.lock:
            trace = self.candidate or self.trace
            before = self.params if self.result is not None else None
        if not force and trace is self.trace and self.result is not None and params == self.params:
            return 0
        text = label or params.describe_change(before)
        return self.worker.submit(
            lambda: self.service.fit(trace, params),
            lambda result: self._done(trace, params, result, text),
            lambda exc: self._failed(trace, exc),
        )

    def _done(self, trace: Trace, params: FitParams, result: Any, label: str) -> None:
        if self._closed.is_set():
            return
        with self.lock:
            new_trace = self.candidate is trace
            if new_trace:
                self.trace, self.candidate = trace, None
            self.params = params
            self.result = result
            self.history.append(HistoryEntry(
                label=f"{trace.source or 'trace'}: {label}" if new_trace else label,
                error=float(result.K_mean),
                residual=float(result.residual_rms_rel),
            ))
        self._on_result(trace, params, result, new_trace)

    def _failed(self, trace: Trace, exc: BaseException) -> None:
        with self.lock:
            rejected_upload = self.candidate is trace
            if rejected_upload:
                self.candidate = None
        if isinstance(exc, CiliaInputError):
            title = "Could not fit this trace" if rejected_upload else "Could not refit"
            body = str(exc)
        elif isinstance(exc, CiliaSolverError):  # the settings were valid; the solve was not
            title, body = "Fit failed: a solver did not succeed", str(exc)
        else:
            traceback.print_exception(exc)
            title, body = "Fit failed (internal error)", f"{type(exc).__name__}: {exc}"
        body += " — the previous trace and fit are kept." if rejected_upload else " — the last valid settings are back."
        self.revert()
        self._notify(title, body, color="red")
