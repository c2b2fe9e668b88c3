"""Worker processes of the diagnosis: candidates and null replicates on every core."""

from __future__ import annotations

import multiprocessing as mp
import queue
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from .calibrate import alternative_scores, score_draw
from .errors import CiliaCancelled, CiliaSolverError
from .trajectory import Fold, chord_for, fit_effect, fold_residual, heldout_residual

_WORKER: dict[str, Any] = {}


def _init_worker(payload: dict[str, Any]) -> None:
    # one BLAS thread per worker: the identification's small dense products are 10-90×
    # slower when OpenBLAS threads compete with the other workers for the cores (measured
    # on the 2-core machine: 0.44 s against 0.005 s for one 6400 × 48 normal matrix)
    threadpool_limits(limits=1)
    _WORKER.clear()
    _WORKER.update(payload)


def _run_task(task: tuple) -> tuple:
    kind, key, kw = task
    if kind == "null":  # one bootstrap replicate: fresh noise on the null motion, scored anew
        nul = _WORKER["null"]
        rep = score_draw(nul["clean"][kw["law"]], nul["sigma"], kw["seed"], nul["phase"],
                         nul["beat"], nul["beats"], kw["spec"], kw["effect"], **nul["options"])
        return key, (np.nan, np.nan) if rep is None else (rep.lam, rep.gain)
    if kind == "boot":  # one coefficient replicate: fresh noise on the fitted model, θ refitted
        bt = _WORKER["boot"]
        rep = score_draw(bt["clean"], bt["sigma"], kw["seed"], bt["phase"], bt["beat"],
                         bt["beats"], bt["spec"], bt["effect"], **bt["options"])
        return key, None if rep is None else rep.theta
    if kind == "alt":  # the model with the effect at θ: its noise-free misfit, or scored draws
        return key, alternative_scores(_WORKER["alt"], kw["spec"], kw["effect"], kw["theta"],
                                       seeds=kw.get("seeds", ()), misfit_only=kw.get("misfit", False))
    folds = _WORKER["folds"]
    if kind == "chord":  # a refinement's Jacobian and the law's own refinement, one fold
        fold, spec = folds[kw.pop("fold")], kw.pop("spec")
        try:
            chord = chord_for(fold, spec, stiffness_max=kw["stiffness_max"],
                              functional=kw["functional"])
        except CiliaSolverError:
            chord = None
        fold_residual(fold, spec, **kw)  # the law's own refinement, where not made yet
        return key, (chord, fold.refined.get(spec))
    if kind == "law":
        spec = kw.pop("spec")
        r, failed = heldout_residual(folds, spec, **kw)
        for f in folds:  # a refinement's Jacobian is made again for the laws that need it
            f.chords.pop(spec, None)
        return key, (r, failed)
    return key, fit_effect(folds, kw.pop("spec"), kw.pop("effect"), **kw)


def map_tasks(tasks: list[tuple], folds: list[Fold] | None, *, n_jobs: int,
               on_done: Callable[[Any, Any], None], cancel: threading.Event | None,
               payload: dict[str, Any] | None = None) -> None:
    """Run tasks (in worker processes when n_jobs > 1); call on_done(key, result) as each ends."""
    it = iter(tasks)
    stream_tasks(lambda: next(it, None), folds, n_jobs=min(n_jobs, max(1, len(tasks))),
                 on_done=on_done, cancel=cancel, payload=payload)


def stream_tasks(next_task: Callable[[], tuple | None], folds: list[Fold] | None, *, n_jobs: int,
                 on_done: Callable[[Any, Any], None], cancel: threading.Event | None,
                 payload: dict[str, Any] | None = None) -> None:
    """Feed one pool of workers from ``next_task`` until it returns None with nothing running.

    One pool serves the whole step and a task is asked for whenever a worker frees, so
    nothing waits for the slowest task of a round (the calibration's null beats, which stop
    per effect as soon as its p-value is settled, are drawn this way). ``next_task`` and
    ``on_done`` run in the calling thread, one at a time.
    """
    def check() -> None:
        if cancel is not None and cancel.is_set():
            raise CiliaCancelled("diagnosis cancelled")

    data = {"folds": folds, **(payload or {})}
    if n_jobs <= 1:
        _WORKER.clear()
        _WORKER.update(data)
        with threadpool_limits(limits=1):
            while (task := next_task()) is not None:
                check()
                key, res = _run_task(task)
                on_done(key, res)
        return
    first = next_task()
    if first is None:
        return
    # fork is cheapest and works from unguarded scripts; with other threads alive (the
    # app) a fork could copy a held lock, so a fork server (preloaded with us) is used
    if threading.active_count() == 1 and "fork" in mp.get_all_start_methods():
        ctx = mp.get_context("fork")
    else:
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["cilia_core.diagnose"])
    done: queue.SimpleQueue = queue.SimpleQueue()
    pool = ctx.Pool(n_jobs, initializer=_init_worker, initargs=(data,))
    try:
        running = 0

        def submit(task: tuple) -> None:
            nonlocal running
            pool.apply_async(_run_task, (task,), callback=lambda r: done.put((True, r)),
                             error_callback=lambda e: done.put((False, e)))
            running += 1

        submit(first)
        exhausted = False
        while True:
            # one task queued beyond the busy workers, so a freed worker never waits for us
            while not exhausted and running < n_jobs + 1:
                task = next_task()
                if task is None:
                    exhausted = True
                else:
                    submit(task)
            if running == 0:
                break
            while True:
                check()
                try:
                    ok, res = done.get(timeout=0.2)
                    break
                except queue.Empty:
                    continue
            running -= 1
            if not ok:
                raise res
            on_done(*res)
            exhausted = False  # ask again: on_done may have made more work
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
