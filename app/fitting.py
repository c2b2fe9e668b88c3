"""Settings, a shared fit service and a latest-only worker: how the app calls ``cilia_core``.

Nothing here computes physics. It decides *when* ``cilia_core.pipeline.fit`` runs, so a
class of students dragging sliders never queues up stale work or starves the CPU.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import threading
import traceback
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future
from typing import TYPE_CHECKING, Any, Generic, TypeVar, get_args

from cilia_core import ControlLaw, FitResult, fit

if TYPE_CHECKING:
    from cilia_core.trace import Trace


R = TypeVar("R")


@dataclasses.dataclass(frozen=True)
class FitParams:
    """Everything the user can change that requires a refit (hashable: it is a cache key)."""

    n_rods: int | None = None
    n_intervals: int = 50
    damping: float = 5000.0
    stiffness_max: float = math.inf
    smoothing: float | None = None
    control: ControlLaw = "free"
    effects: tuple[str, ...] = ()
    n_harmonics: int = 2  # M of the smooth law (the free law has none)

    def fit_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``cilia_core.pipeline.fit``."""
        kwargs: dict[str, Any] = {
            "n_rods": self.n_rods,
            "n_intervals": self.n_intervals,
            "damping": self.damping,
            "stiffness_max": self.stiffness_max,
            "smoothing": self.smoothing,
            "control": self.control,
            "effects": self.effects,
            "n_harmonics": self.n_harmonics,
        }
        return kwargs

    def describe_change(self, before: FitParams | None) -> str:
        """Short label for the error history, naming only what changed."""
        names = {
            "n_rods": "N",
            "n_intervals": "L",
            "damping": "b",
            "stiffness_max": "C",
            "smoothing": "λ",
            "control": "law",
            "n_harmonics": "M",
            "effects": "effects",
        }
        if before is None:
            return f"N={self.n_rods}, L={self.n_intervals}, b={self.damping:g}"
        parts = []
        for field, short in names.items():
            old, new = getattr(before, field), getattr(self, field)
            if old != new:
                if field == "effects":
                    added = [e for e in new if e not in old]
                    removed = [e for e in old if e not in new]
                    parts += [f"+{e}" for e in added] + [f"−{e}" for e in removed]
                else:
                    parts.append(f"{short} {_fmt(old)}→{_fmt(new)}")
        return ", ".join(parts) or "refit"


def _fmt(value: object) -> str:
    if value is None:
        return "auto"
    if isinstance(value, float):
        return "∞" if math.isinf(value) else f"{value:g}"
    return str(value)


def control_laws() -> tuple[str, ...]:
    """The control laws ``cilia_core.pipeline.fit`` accepts (its ``ControlLaw`` Literal)."""
    return tuple(str(a) for a in get_args(ControlLaw)) or ("free",)


def trace_key(trace: Trace) -> str:
    """Content hash of a trace, so identical uploads share cached fits."""
    h = hashlib.sha1()
    h.update(trace.time.tobytes())
    h.update(trace.phi.tobytes())
    h.update(repr(trace.period).encode())
    return h.hexdigest()


def _core_fit(trace: Trace, params: FitParams) -> FitResult:
    return fit(trace, **params.fit_kwargs())


class FitService:
    """Runs fits for every session of one server.

    At most ``max_parallel`` fits run at once (a 2-core laptop serving a class must
    still answer websocket traffic), and identical (trace, settings) requests —
    thirty students opening the sample beat — share one fit and one cached result.
    """

    def __init__(
        self,
        *,
        max_parallel: int | None = None,
        cache_size: int = 64,
        fit_fn: Callable[[Trace, FitParams], Any] | None = None,
    ) -> None:
        self._fit_fn = fit_fn
        self._slots = threading.BoundedSemaphore(max_parallel or max(1, (os.cpu_count() or 2)))
        self._lock = threading.Lock()
        self._cache: OrderedDict[tuple[str, FitParams], Future[Any]] = OrderedDict()
        self._cache_size = cache_size

    def run(self, job: Callable[[], R]) -> R:
        """Run other heavy core work (a diagnosis) within the same CPU budget as fits."""
        with self._slots:
            return job()

    def fit(self, trace: Trace, params: FitParams) -> Any:
        """Fit (or reuse a finished or running fit); raises what the core raises."""
        key = (trace_key(trace), params)
        with self._lock:
            future = self._cache.get(key)
            owner = future is None
            if future is None:
                future = Future()
                self._cache[key] = future
                while len(self._cache) > self._cache_size:
                    self._cache.popitem(last=False)
            else:
                self._cache.move_to_end(key)
        if owner:
            try:
                with self._slots:
                    fit_fn = self._fit_fn or _core_fit
                    future.set_result(fit_fn(trace, params))
            except BaseException as exc:  # noqa: BLE001 -- handed to every waiter
                with self._lock:
                    self._cache.pop(key, None)
                future.set_exception(exc)
        return future.result()


class LatestOnlyWorker(Generic[R]):
    """One thread per session that always works on the newest request.

    Requests submitted while a job runs replace each other (coalesced), and a result
    that is already outdated when it arrives is dropped, so the last good result stays
    on screen until the result of the *latest* settings replaces it. A running fit
    cannot be interrupted (the core has no cancel hook); it is simply discarded.
    """

    def __init__(
        self,
        *,
        name: str = "cilia-fit",
        on_busy: Callable[[bool], None] | None = None,
    ) -> None:
        self._cond = threading.Condition()
        self._pending: tuple[int, Callable[[], R], Callable[[R], None], Callable[[BaseException], None]] | None = None  # noqa: E501
        self._generation = 0
        self._closed = False
        self._running = False
        self._on_busy = on_busy
        self.completed = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(
        self,
        job: Callable[[], R],
        on_done: Callable[[R], None],
        on_error: Callable[[BaseException], None],
    ) -> int:
        """Queue ``job``, replacing any job not yet started; returns its generation."""
        with self._cond:
            self._generation += 1
            if self._pending is not None:
                self.dropped += 1
            self._pending = (self._generation, job, on_done, on_error)
            self._cond.notify()
            return self._generation

    @property
    def busy(self) -> bool:
        with self._cond:
            return self._running or self._pending is not None

    def is_latest(self, generation: int) -> bool:
        with self._cond:
            return generation == self._generation

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until nothing is queued or running (for tests and scripts)."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._running and self._pending is None, timeout=timeout)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._pending = None
            self._cond.notify_all()

    def _loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._closed or self._pending is not None)
                if self._closed:
                    return
                assert self._pending is not None
                generation, job, on_done, on_error = self._pending
                self._pending = None
                self._running = True
            self._notify_busy(True)
            try:
                result = job()
            except BaseException as exc:  # noqa: BLE001 -- reported to the session
                if self.is_latest(generation):
                    _safe(on_error, exc)
            else:
                if self.is_latest(generation):
                    _safe(on_done, result)
                    self.completed += 1
                else:
                    self.dropped += 1
            with self._cond:
                idle = self._pending is None
            if idle:
                self._notify_busy(False)
            with self._cond:
                self._running = False
                self._cond.notify_all()

    def _notify_busy(self, busy: bool) -> None:
        if self._on_busy is not None:
            _safe(self._on_busy, busy)


def _safe(fn: Callable[[Any], None], arg: Any) -> None:
    try:
        fn(arg)
    except Exception:  # a GUI callback failing must not kill the worker thread
        traceback.print_exc()
