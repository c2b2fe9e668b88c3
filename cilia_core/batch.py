"""Fit many traces and write one summary table, locally or on a Dask distributed cluster.

Each trace is loaded here (so workers need no access to the files), fitted by
:func:`cilia_core.pipeline.fit` wherever the work runs, and summarised in one row:
K_mean, force residual, period, per-stage timings, or the error that stopped it. A bad
trace never aborts the batch; it gets a row with its error message.

    rows = run_batch(["a.csv", "b.csv"], out_dir="out")            # in this process
    rows = run_batch(paths, out_dir="out", scheduler="tcp://host:8786")  # on a cluster

The cluster path needs ``dask[distributed]`` (in the ``test`` extra), imported only then.
"""

from __future__ import annotations

import csv
import dataclasses
import os
import socket
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TextIO

import numpy as np
from tqdm import tqdm

from .errors import CiliaInputError
from .problems import problems_cell

if TYPE_CHECKING:
    from .stages import ControlLaw, FunctionalName

SUMMARY_NAME = "summary.csv"
STAGES = ("prepare", "smoothing", "inverse_dynamics", "identification", "verification", "total")


@dataclass
class BatchOptions:
    """Load and fit options applied to every trace of a batch (as ``load_trace``/``fit``)."""

    n_rods: int | None = None  # None: each trace's own (20 for polylines)
    n_intervals: int | None = None  # None: 50, capped at each trace's frames per beat
    damping: float = 5000.0
    stiffness_max: float = float("inf")
    verify: bool = True
    smoothing: float | None = None  # None: chosen by GCV, per trace
    control: ControlLaw = "free"
    effects: tuple[str, ...] = ()
    n_harmonics: int = 2
    c_harmonics: int = 0
    functional: FunctionalName = "weak"
    fps: float | None = None
    time_unit: Literal["s", "ms", "frames"] | None = None
    pixel_size: float | None = None
    length_policy: Literal["scale", "truncate"] = "scale"

    def fit_kwargs(self) -> dict[str, Any]:
        return {"n_rods": self.n_rods, "n_intervals": self.n_intervals, "damping": self.damping,
                "stiffness_max": self.stiffness_max, "verify": self.verify,
                "smoothing": self.smoothing, "control": self.control, "effects": self.effects,
                "n_harmonics": self.n_harmonics, "c_harmonics": self.c_harmonics,
                "functional": self.functional}

    def load_kwargs(self) -> dict[str, Any]:
        return {"n_rods": self.n_rods, "fps": self.fps, "time_unit": self.time_unit,
                "pixel_size": self.pixel_size, "length_policy": self.length_policy}

    def check(self) -> None:
        """Refuse, by name, an option that would fail every trace alike, before any work."""
        from .effects import make_effects
        from .formats import check_load_options
        from .pipeline import check_harmonics, check_params
        from .stages import make_functional, make_law

        check_load_options(**self.load_kwargs())
        check_params(n_rods=20 if self.n_rods is None else self.n_rods,
                     n_intervals=50 if self.n_intervals is None else self.n_intervals,
                     damping=self.damping, stiffness_max=self.stiffness_max,
                     smoothing=self.smoothing)
        law = make_law(self.control, n_intervals=self.n_intervals, stiffness_max=self.stiffness_max,
                       n_harmonics=self.n_harmonics, c_harmonics=self.c_harmonics)
        check_harmonics(law, self.effects)
        make_effects(self.effects)
        make_functional(self.functional)


@dataclass
class BatchRow:
    """One line of the summary table: a fitted trace, or the error that stopped it."""

    trace: str
    status: str = "ok"  # "ok" or "error"
    error: str = ""
    n_frames: int | None = None
    n_rods: int | None = None
    n_intervals: int | None = None
    damping: float | None = None
    control: str = ""  # the law fitted: "free", "smooth M=2", "smooth M=4 M_c=1"
    effects: str = ""  # effects fitted, ';'-separated
    effect_coefficients: str = ""  # e.g. "fluid_drag.xi_t=9.8;fluid_drag.xi_n=20.1"
    period_s: float | None = None  # only when seconds are known
    period: float | None = None  # in time_unit
    K_mean: float | None = None
    K_max: float | None = None
    residual_rms_rel: float | None = None
    verified: bool | None = None
    fit_ok: bool | None = None  # the fit ran and no problem was found
    problems: str = ""  # problem kinds, ';'-separated (cilia_core.problems)
    problem_messages: str = ""  # their messages, ' | '-separated
    load_warnings: str = ""  # the loader's warnings (odd frame lengths, …), ' | '-separated
    time_unit: str = ""  # unit of period: "s", or "frames" when no fps was known
    t_prepare: float | None = None
    t_smoothing: float | None = None
    t_inverse_dynamics: float | None = None
    t_identification: float | None = None
    t_verification: float | None = None
    t_total: float | None = None
    wall_s: float | None = None  # time for this trace where it ran, loading included
    worker: str = ""
    extra: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


CSV_COLUMNS = tuple(f.name for f in fields(BatchRow) if f.name != "extra")


def _message(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, CiliaInputError | FileNotFoundError | IsADirectoryError | PermissionError):
        return text
    return f"{type(exc).__name__}: {text}"


def _load(path: str, options: BatchOptions):
    """The trace; its loader warnings go to its row (``load_warnings``), not to stderr."""
    from .errors import CiliaWarning
    from .formats import load_trace

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CiliaWarning)  # all of them are in trace.warnings
        return load_trace(path, **options.load_kwargs())


def fit_trace(name: str, trace: Any, options: BatchOptions) -> BatchRow:
    """Fit one loaded trace and summarise it; every exception becomes an error row.

    This is the unit of work shipped to Dask workers, so it is a plain module-level
    function of picklable arguments.
    """
    from .pipeline import fit

    t0 = time.perf_counter()
    row = BatchRow(trace=name, worker=f"{socket.gethostname()}:{os.getpid()}",
                   load_warnings=" | ".join(getattr(trace, "warnings", ())))
    try:
        res = fit(trace, **options.fit_kwargs())
    except Exception as exc:  # a bad trace is reported, never raised
        row.status, row.error = "error", _message(exc)
        row.n_frames = int(getattr(trace, "n_frames", 0)) or None
        row.wall_s = time.perf_counter() - t0
        return row
    row.n_frames = int(trace.n_frames)
    row.n_rods, row.n_intervals = res.n_rods, res.n_intervals
    row.damping = float(options.damping)
    row.control = _law_label(res.params)
    row.effects = ";".join(res.params.get("effects", ()))
    row.effect_coefficients = ";".join(f"{eff}.{k}={v:.6g}" for eff, coefs in res.effects.items()
                                       for k, v in coefs.items())
    row.period_s = float(res.period) if res.time_unit == "s" else None
    row.period = float(res.period)
    row.time_unit = res.time_unit
    row.fit_ok = bool(res.ok)
    row.problems = problems_cell(res.problems)
    row.problem_messages = " | ".join(p.message for p in res.problems)
    row.K_mean = float(res.K_mean)
    row.K_max = float(np.max(res.K)) if res.K.size else None
    row.residual_rms_rel = float(res.residual_rms_rel)
    row.verified = bool(res.verified)
    for stage in STAGES:
        if stage in res.timings:
            setattr(row, f"t_{stage}", float(res.timings[stage]))
    if options.verify and not res.solver_stats.get("success", True):
        row.status = "error"
        row.error = f"verification failed: {res.solver_stats.get('message', '')}"
    row.wall_s = time.perf_counter() - t0
    return row


def _law_label(params: dict[str, Any]) -> str:
    """The fitted law as the table shows it: "free", "smooth M=2", "smooth M=4 M_c=1"."""
    law = str(params.get("control", ""))
    if law != "smooth":
        return law
    mc = int(params.get("c_harmonics", 0))
    return f"smooth M={int(params.get('n_harmonics', 2))}" + (f" M_c={mc}" if mc else "")


def _load_and_fit(path: str, options: BatchOptions) -> BatchRow:
    t0 = time.perf_counter()
    try:
        trace = _load(path, options)
    except Exception as exc:
        return BatchRow(trace=path, status="error", error=_message(exc),
                        wall_s=time.perf_counter() - t0)
    row = fit_trace(path, trace, options)
    row.wall_s = time.perf_counter() - t0
    return row


def _progress_bar(total: int, stream: TextIO | None) -> tqdm:
    """tqdm's bar on stderr (or ``stream``), one update per finished trace."""
    return tqdm(total=total, file=stream, unit="trace", mininterval=0.0, leave=True)


def _show_row(bar: tqdm, row: BatchRow, failed: int) -> None:
    tail = f" ({failed} failed)" if failed else ""
    bar.set_postfix_str(f"{Path(row.trace).name}: {row.status}{tail}", refresh=False)
    bar.update(1)


def write_summary(rows: Sequence[BatchRow], path: str | Path) -> Path:
    """Write the rows as one CSV table (empty cells where a value is unknown)."""
    path = Path(path)
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        w.writeheader()
        for r in rows:
            d = asdict(r)
            d.pop("extra", None)
            w.writerow({k: ("" if v is None else v) for k, v in d.items()})
    return path


def read_summary(path: str | Path) -> list[dict[str, str]]:
    """The summary table back as a list of string dicts (for tests and scripts)."""
    with Path(path).open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _dask_client(scheduler: str | Any, timeout: float):
    """A dask.distributed Client for an address (or pass a Client through)."""
    try:
        from dask.distributed import Client, as_completed  # noqa: F401  (both needed later)
    except ImportError:
        raise CiliaInputError(
            "--scheduler needs dask.distributed, which is not installed; "
            "install it with: pip install 'dask[distributed]'"
        ) from None
    if not isinstance(scheduler, str):
        return scheduler, False
    try:
        return Client(scheduler, timeout=timeout, set_as_default=False), True
    except (OSError, TimeoutError, ValueError) as exc:
        raise CiliaInputError(f"cannot reach the Dask scheduler at {scheduler!r}: {exc}") from None


def _run_dask(
    paths: Sequence[str], options: BatchOptions, scheduler: str | Any, on_row: Callable[[BatchRow], None],
    timeout: float,
) -> list[BatchRow]:
    client, own = _dask_client(scheduler, timeout)
    from dask.distributed import as_completed

    rows: list[BatchRow | None] = [None] * len(paths)
    try:
        futures = {}
        for k, p in enumerate(paths):
            t0 = time.perf_counter()
            try:  # load here: the workers need not see the files
                trace = _load(p, options)
            except Exception as exc:
                rows[k] = BatchRow(trace=p, status="error", error=_message(exc),
                                   wall_s=time.perf_counter() - t0)
                on_row(rows[k])
                continue
            fut = client.submit(fit_trace, p, trace, options, pure=False, key=f"cilia-fit-{k}-{os.getpid()}")
            futures[fut] = k
        for fut in as_completed(list(futures), loop=client.loop):
            k = futures[fut]
            try:
                row = fut.result()
            except Exception as exc:  # a worker died or the task could not run
                row = BatchRow(trace=paths[k], status="error", error=f"on the cluster: {_message(exc)}")
            rows[k] = row
            on_row(row)
    finally:
        if own:
            client.close()
    return [r for r in rows if r is not None]


def run_batch(
    traces: Sequence[str | Path],
    *,
    out_dir: str | Path,
    scheduler: str | Any | None = None,
    n_rods: int | None = None,
    n_intervals: int | None = None,
    damping: float = 5000.0,
    stiffness_max: float = float("inf"),
    verify: bool = True,
    smoothing: float | None = None,
    control: ControlLaw = "free",
    effects: Sequence[str] = (),
    n_harmonics: int = 2,
    c_harmonics: int = 0,
    functional: FunctionalName = "weak",
    fps: float | None = None,
    time_unit: Literal["s", "ms", "frames"] | None = None,
    pixel_size: float | None = None,
    length_policy: Literal["scale", "truncate"] = "scale",
    progress: bool | TextIO = True,
    timeout: float = 30.0,
) -> list[BatchRow]:
    """Fit every trace, write ``out_dir/summary.csv`` (one row per trace, input order).

    ``scheduler`` is a Dask scheduler address (``tcp://host:8786``) or a
    ``dask.distributed.Client``; ``None`` fits in this process, one trace after another.
    ``progress`` is True for a bar on stderr, False for none, or a text stream.
    The load and fit options are :func:`~cilia_core.load_trace`'s and
    :func:`~cilia_core.fit`'s, the same for every trace. An option error (L, N, b, C, a
    law, an effect, a unit out of range) is raised before any work starts, since it would
    fail every trace alike.
    """
    paths = [str(p) for p in traces]
    if not paths:
        raise CiliaInputError("no traces given")
    options = BatchOptions(
        n_rods=n_rods, n_intervals=n_intervals, damping=damping, stiffness_max=stiffness_max,
        verify=verify, smoothing=smoothing, control=control, effects=tuple(effects),
        n_harmonics=n_harmonics, c_harmonics=c_harmonics, functional=functional, fps=fps,
        time_unit=time_unit, pixel_size=pixel_size, length_policy=length_policy,
    )
    options.check()
    options = dataclasses.replace(options, damping=float(damping), stiffness_max=float(stiffness_max))
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise CiliaInputError(f"{out}: --out must be a directory, and this is a file")
    out.mkdir(parents=True, exist_ok=True)
    bar = _progress_bar(len(paths), None if progress is True else progress) if progress else None
    failed = 0

    def on_row(row: BatchRow) -> None:
        nonlocal failed
        failed += not row.ok
        if bar is not None:
            _show_row(bar, row, failed)

    try:
        if scheduler is not None:
            rows = _run_dask(paths, options, scheduler, on_row, timeout)
            write_summary(rows, out / SUMMARY_NAME)
            return rows
        rows = []
        try:
            for p in paths:
                row = _load_and_fit(p, options)
                rows.append(row)
                on_row(row)
        finally:  # an interrupted batch still leaves the rows it finished
            write_summary(rows, out / SUMMARY_NAME)
        return rows
    finally:
        if bar is not None:
            bar.close()
