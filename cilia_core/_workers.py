"""Worker processes of the diagnosis: candidates and null replicates on every core."""

from __future__ import annotations

import multiprocessing as mp
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from .calibrate import alternative_scores, score_replicate
from .errors import CiliaCancelled, CiliaInputError, CiliaSolverError
from .trajectory import Fold, fit_effect, heldout_residual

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
        rng = np.random.default_rng(kw["seed"])
        clean = nul["clean"][kw["law"]]
        phi = clean + nul["sigma"] * rng.standard_normal(clean.shape)
        try:
            rep = score_replicate(nul["phase"], phi, nul["beat"], nul["beats"], kw["spec"],
                                  kw["effect"], **nul["options"])
            lam, gain = rep.lam, rep.gain
        except (CiliaSolverError, CiliaInputError, np.linalg.LinAlgError, ValueError):
            lam, gain = np.nan, np.nan
        return key, (lam, gain)
    if kind == "alt":  # the model with the effect at θ: its noise-free misfit, or scored draws
        return key, alternative_scores(_WORKER["alt"], kw["spec"], kw["effect"], kw["theta"],
                                       seeds=kw.get("seeds", ()), misfit_only=kw.get("misfit", False))
    folds = _WORKER["folds"]
    if kind == "law":
        r, failed = heldout_residual(folds, kw.pop("spec"), **kw)
        return key, (r, failed)
    return key, fit_effect(folds, kw.pop("spec"), kw.pop("effect"), **kw)


def map_tasks(tasks: list[tuple], folds: list[Fold] | None, *, n_jobs: int,
               on_done: Callable[[Any, Any], None], cancel: threading.Event | None,
               payload: dict[str, Any] | None = None) -> None:
    """Run tasks (in worker processes when n_jobs > 1); call on_done(key, result) as each ends."""
    def check() -> None:
        if cancel is not None and cancel.is_set():
            raise CiliaCancelled("diagnosis cancelled")

    data = {"folds": folds, **(payload or {})}
    if n_jobs <= 1 or len(tasks) <= 1:
        _WORKER.clear()
        _WORKER.update(data)
        with threadpool_limits(limits=1):
            for t in tasks:
                check()
                key, res = _run_task(t)
                on_done(key, res)
        return
    # fork is cheapest and works from unguarded scripts; with other threads alive (the
    # app) a fork could copy a held lock, so a fork server (preloaded with us) is used
    if threading.active_count() == 1 and "fork" in mp.get_all_start_methods():
        ctx = mp.get_context("fork")
    else:
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["cilia_core.diagnose"])
    pool = ctx.Pool(min(n_jobs, len(tasks)), initializer=_init_worker,
                    initargs=(data,))
    try:
        pending = pool.imap_unordered(_run_task, tasks)
        for _ in range(len(tasks)):
            while True:
                check()
                try:
                    key, res = pending.next(timeout=0.2)
                    break
                except mp.TimeoutError:
                    continue
            on_done(key, res)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
