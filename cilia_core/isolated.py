"""Run :func:`cilia_core.formats.load_trace` in a worker process a time limit can kill.

The loader caps what it reads, but a server shared by a class must also survive what
the caps miss: each load runs in a child forked from a preloaded fork server (a
clean, single-threaded parent, so forking is safe and a load starts in milliseconds),
under an address-space limit, and is killed when it takes longer than the time
limit. The caller only ever sees a :class:`~cilia_core.errors.CiliaInputError`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import os
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from .errors import CiliaInputError

if TYPE_CHECKING:
    from .trace import Trace

__all__ = ["LOAD_MEMORY_BYTES", "LOAD_TIMEOUT_S", "LoadReport", "load_isolated", "measure_load"]

#: Seconds a load may take in the app before its worker is killed.
LOAD_TIMEOUT_S = 15.0
#: Address space a load may add on top of the worker's start (bytes).
LOAD_MEMORY_BYTES = 1024 * 1024 * 1024
#: Modules the fork server imports once, so no load pays for them (pandas alone is ~32 MB
#: and ~0.3 s; the loader imports it only when a table is parsed).
PRELOAD = ("cilia_core.formats", "cilia_core.isolated", "pandas")

Outcome = Literal["ok", "error", "timeout", "memory", "crash"]

_ctx_lock = threading.Lock()
_ctx: Any = None


@dataclasses.dataclass
class LoadReport:
    """What one isolated load did: its outcome, time and the worker's peak extra memory."""

    outcome: Outcome
    trace: Trace | None
    message: str
    seconds: float
    peak_extra_mb: float | None


def _context() -> Any:
    """A fork-server context whose server has :data:`PRELOAD` (the loader, pandas) loaded.

    Forking the threaded app server itself is unsafe; a fork server is a clean,
    single-threaded parent, and preloading makes each load start in milliseconds.
    """
    global _ctx
    with _ctx_lock:
        if _ctx is None:
            method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
            ctx = multiprocessing.get_context(method)
            if method == "forkserver":
                ctx.set_forkserver_preload(list(PRELOAD))
            _ctx = ctx
        return _ctx


def _start_without_main(proc: Any) -> None:
    """Start ``proc`` without the child re-running the parent's ``__main__``.

    multiprocessing's fork server and spawn re-import the main script in every child
    (a script without an ``if __name__ == "__main__"`` guard would then run again);
    the worker needs only ``app.loader``, so the main module is hidden while the
    child's start-up data is prepared.
    """
    main = sys.modules.get("__main__")
    with _ctx_lock, _single_threaded_blas():
        if main is None:
            proc.start()
            return
        saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if k in main.__dict__}
        main.__dict__.pop("__file__", None)
        main.__spec__ = None
        try:
            proc.start()
        finally:
            main.__dict__.update(saved)
            if "__spec__" not in saved:
                main.__dict__.pop("__spec__", None)


@contextlib.contextmanager
def _single_threaded_blas() -> Iterator[None]:
    """One BLAS thread in the workers (read when the fork server starts).

    A load is small linear algebra; on a loaded 2-core machine a multi-threaded BLAS
    made the period estimate of a 1500-frame table 17x slower (14.7 s against 0.8 s),
    and one thread per load is also fairer to the other tabs' fits.
    """
    keys = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {k: os.environ.get(k) for k in keys}
    os.environ.update({k: "1" for k in keys})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _worker(conn: Any, path: str, kwargs: dict, memory_bytes: int) -> None:
    """Child: load under an address-space limit and send back (outcome, payload, peak)."""
    import resource

    start_rss = _rss_bytes()
    try:
        with open("/proc/self/statm") as fh:
            vsize = int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
        resource.setrlimit(resource.RLIMIT_AS, (vsize + memory_bytes, vsize + memory_bytes))
    except (OSError, ValueError):
        pass  # no /proc or no limit: the time limit still holds
    from .formats import load_trace

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result: tuple[str, Any] = ("ok", load_trace(path, **kwargs))
    except CiliaInputError as exc:
        result = ("memory" if "memory available" in str(exc) else "error", str(exc))
    except MemoryError:
        result = ("memory", "needed more memory than a load may use")
    except BaseException as exc:  # reported as a crash: the loader should never get here
        result = ("crash", f"{type(exc).__name__}: {exc}"[:300])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # kB on Linux
    try:
        conn.send((*result, max(0, peak - start_rss)))
    except MemoryError:
        conn.send(("memory", "the loaded trace is too large to send back", None))
    conn.close()


def measure_load(
    path: str | Path,
    *,
    timeout: float = LOAD_TIMEOUT_S,
    memory_bytes: int = LOAD_MEMORY_BYTES,
    **kwargs: Any,
) -> LoadReport:
    """Run ``load_trace(path, **kwargs)`` in a killable worker and report what happened."""
    ctx = _context()
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_worker, args=(send, str(path), kwargs, memory_bytes), daemon=True)
    t0 = time.perf_counter()
    _start_without_main(proc)
    send.close()
    try:
        if recv.poll(timeout):
            try:
                outcome, payload, peak = recv.recv()
            except (EOFError, OSError):  # died without a word: killed for memory, or a crash
                proc.join(5)
                code = proc.exitcode
                kind: Outcome = "memory" if code is not None and code < 0 else "crash"
                return LoadReport(kind, None, f"the reader stopped (exit code {code})",
                                  time.perf_counter() - t0, None)
            proc.join(5)
            seconds = time.perf_counter() - t0
            mb = None if peak is None else peak / 1e6
            if outcome == "ok":
                return LoadReport("ok", payload, "", seconds, mb)
            return LoadReport(outcome, None, str(payload), seconds, mb)
        return LoadReport("timeout", None, f"reading took longer than {timeout:g} s",
                          time.perf_counter() - t0, None)
    finally:
        recv.close()
        if proc.is_alive():
            proc.kill()
        proc.join(5)


def load_isolated(path: str | Path, *, timeout: float = LOAD_TIMEOUT_S, **kwargs: Any) -> Trace:
    """``load_trace`` in a worker; any failure, a timeout included, is a CiliaInputError."""
    report = measure_load(path, timeout=timeout, **kwargs)
    if report.trace is not None:
        return report.trace
    name = Path(path).name
    if report.outcome == "timeout":
        raise CiliaInputError(f"{name}: reading it took longer than {timeout:g} s; it was stopped")
    if report.outcome == "memory":
        raise CiliaInputError(f"{name}: reading it needed more memory than a load may use; it was stopped")
    if report.outcome == "crash":
        raise CiliaInputError(f"{name}: could not be read ({report.message})")
    raise CiliaInputError(report.message)
