"""The stages of :func:`cilia_core.fit` as small parts to swap, and the cache they share.

In the spirit of PySINDy's differentiation/optimizer objects and ``solve_ivp``'s
``method``: each stage is a frozen dataclass holding its options, with one method that
runs it and returns one frozen, typed result::

    prepare_trace(trace, n_rods)            → PreparedTrace  (angles at N rods, period, phase)
    SplineSmoother(lam).smooth(phase, φ)    → SmoothBeat     (φ̃ and its derivatives)
    forces_on_grid(smooth, functional.grid(L)) → InverseForces (motion and Q^rel on a grid)
    FreeLaw(…) / SmoothLaw(…).identify(…)   → Identification (control, effects, status)
    ForwardVerifier(rtol, atol).verify(…)   → ForwardResult  (the simulated beat)
    beat_error(forward, φ̃)                  → K per rod

A refit that changes only b, C, L, the law or the effects repeats none of the first
three stages: :class:`StageCache` keeps their results, keyed by exactly what each one
depends on (the trace's content, N, the period, the smoother, the grid), within a
memory bound.
"""

from __future__ import annotations

import dataclasses
import hashlib
import threading
from collections import Counter, OrderedDict
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Literal, Protocol, TypeVar

import numpy as np

from .chain import resample_chain
from .effects import Effect
from .errors import CiliaInputError
from .forward import ForwardResult, simulate
from .identify import ControlLaw, Identification, identify_free, weak_interval_stats
from .inverse import InverseForces, inverse_forces
from .laws import identify_for_fit
from .period import PeriodEstimate, estimate_period
from .smoothing import SmoothBeat, fold_phase, smooth_periodic
from .trace import Trace

T = TypeVar("T")
FunctionalName = Literal["weak", "strong"]
#: Samples per interval of the weak form's grid (at least; 400 samples in all).
WEAK_SAMPLES_PER_INTERVAL = 16


# ------------------------------------------------------------------ cache
def trace_digest(trace: Trace) -> str:
    """Content hash of what the cached stages read from a trace (times, angles, period)."""
    h = hashlib.sha1()
    h.update(repr((trace.time.shape, trace.phi.shape, trace.period)).encode())
    h.update(np.ascontiguousarray(trace.time).tobytes())
    h.update(np.ascontiguousarray(trace.phi).tobytes())
    return h.hexdigest()


def _arrays(obj: Any) -> list[np.ndarray]:
    """The numpy arrays a stage result holds (its fields, one level deep)."""
    if isinstance(obj, np.ndarray):
        return [obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: list[np.ndarray] = []
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if isinstance(v, np.ndarray):
                out.append(v)
            elif dataclasses.is_dataclass(v) and not isinstance(v, type):
                out += _arrays(v)
        return out
    if isinstance(obj, tuple):
        return [a for v in obj for a in _arrays(v)]
    return []


class StageCache:
    """A thread-safe LRU of stage results, bounded in entries and in bytes.

    ``max_bytes`` counts the arrays each result holds (at N = 20, L = 50 one trace's
    period, resampling, smoothing and forces are 4 entries of 1.7 MiB in all, so the
    defaults keep about 16 traces: a class of students on the app's sample and a few
    uploads); a result larger than the bound is not kept.
    Cached arrays are made read-only, so no caller can change what a later fit reuses.
    ``hits`` and ``misses`` count lookups per stage.
    """

    def __init__(self, *, max_entries: int = 64, max_bytes: int = 128 * 2**20) -> None:
        self.max_entries = max_entries
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._items: OrderedDict[tuple, tuple[Any, int]] = OrderedDict()
        self._bytes = 0
        self.hits: Counter[str] = Counter()
        self.misses: Counter[str] = Counter()

    def get(self, stage: str, key: Hashable, compute: Callable[[], T]) -> T:
        """The cached result of ``stage`` for ``key``, computing (and keeping) it on a miss."""
        full = (stage, key)
        try:
            hash(full)
        except TypeError:  # an unhashable custom stage object: never cached
            self.misses[stage] += 1
            return compute()
        with self._lock:
            item = self._items.get(full)
            if item is not None:
                self._items.move_to_end(full)
                self.hits[stage] += 1
                return item[0]
            self.misses[stage] += 1
        value = compute()
        arrays = _arrays(value)
        size = int(sum(a.nbytes for a in arrays))
        if size > self.max_bytes:
            return value
        for a in arrays:
            a.setflags(write=False)
        with self._lock:
            if full not in self._items:
                self._items[full] = (value, size)
                self._bytes += size
            while self._items and (len(self._items) > self.max_entries or self._bytes > self.max_bytes):
                _, (_, s) = self._items.popitem(last=False)
                self._bytes -= s
        return value

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0
            self.hits.clear()
            self.misses.clear()

    def __len__(self) -> int:
        return len(self._items)

    @property
    def nbytes(self) -> int:
        return self._bytes


#: The cache ``fit`` uses unless told otherwise (the CLI, batch runs and the app share it).
DEFAULT_CACHE = StageCache()


def _cached(cache: StageCache | None, stage: str, key: Hashable, compute: Callable[[], T]) -> T:
    return compute() if cache is None else cache.get(stage, key, compute)


# ---------------------------------------------------------------- prepare
@dataclass(frozen=True)
class PeriodInfo:
    """The period a fit used and where it came from ("given", "trace" or the estimator's)."""

    period: float
    method: str
    confidence: float | None = None
    estimate: PeriodEstimate | None = None

    def as_dict(self) -> dict[str, Any]:
        """The ``per_info`` dict of earlier versions (problems and reports read it)."""
        out: dict[str, Any] = {"method": self.method}
        if self.confidence is not None:
            out["confidence"] = float(self.confidence)
        return out


def resolve_period_info(trace: Trace, period: float | None = None, *,
                        cache: StageCache | None = None, digest: str | None = None) -> PeriodInfo:
    """The period to use: given, stated by the trace, or estimated from the data (cached)."""
    if period is not None:
        if not (np.isfinite(period) and period > 0):
            raise CiliaInputError(f"period must be a positive number of seconds, got {period}")
        return PeriodInfo(float(period), "given")
    if trace.period is not None:
        return PeriodInfo(float(trace.period), "trace")

    def estimate() -> PeriodInfo:
        est = estimate_period(trace.time, trace.phi)
        return PeriodInfo(float(est.period), est.method, float(est.confidence), est)

    if cache is None:
        return estimate()
    return cache.get("period", digest or trace_digest(trace), estimate)


@dataclass(frozen=True)
class PreparedTrace:
    """A trace at N rods on its beat phase: what every later stage starts from."""

    phi_frames: np.ndarray  # (frames, N) input angles at this N
    phase: np.ndarray  # (frames,) phase of each frame in [0, 1)
    period_info: PeriodInfo
    n_rods: int
    digest: str  # trace_digest of the source, for cache keys

    @property
    def period(self) -> float:
        return self.period_info.period


def prepare_trace(trace: Trace, n_rods: int, *, period: float | None = None,
                  cache: StageCache | None = None) -> PreparedTrace:
    """Resample to ``n_rods``, resolve the period, fold the frames onto one beat.

    Refuses traces with fewer than 3 frames per beat. The resampling and the period
    estimate (the slow parts: a Python loop over frames, a bounded 1-D search) are cached.
    """
    digest = trace_digest(trace)
    phi_frames = _cached(cache, "resample", (digest, int(n_rods)),
                         lambda: resample_chain(trace.phi, n_rods))
    info = resolve_period_info(trace, period, cache=cache, digest=digest)
    per = info.period
    span = trace.time[-1] - trace.time[0]
    n_beats = max(span / per, 1e-12) + (np.median(np.diff(trace.time)) / per)
    if trace.n_frames / n_beats < 3:
        raise CiliaInputError(
            f"{trace.source or 'trace'}: {trace.n_frames / n_beats:.1f} frames per beat "
            f"(period {per:g} s); at least 3 are needed"
        )
    return PreparedTrace(phi_frames=phi_frames, phase=fold_phase(trace.time, per),
                         period_info=info, n_rods=int(n_rods), digest=digest)


# ---------------------------------------------------------- differentiation
class Differentiation(Protocol):
    """Turns folded frames into a periodic beat that can be differentiated.

    ``smooth`` returns a :class:`SmoothBeat` (or an object with the same call
    ``beat(s, deriv)`` and the ``lam``, ``auto`` and ``residual_rms`` arrays the
    problem checks read). Implementations should be frozen dataclasses, so that they
    can key the cache.
    """

    def smooth(self, phase: np.ndarray, phi: np.ndarray) -> SmoothBeat: ...


@dataclass(frozen=True)
class SplineSmoother:
    """Periodic cubic smoothing spline; ``lam=None`` chooses λ per rod by GCV."""

    lam: float | None = None
    max_knots: int = 200

    def smooth(self, phase: np.ndarray, phi: np.ndarray) -> SmoothBeat:
        return smooth_periodic(phase, phi, lam=self.lam, max_knots=self.max_knots)


def smooth_prepared(prepared: PreparedTrace, differentiation: Differentiation, *,
                    cache: StageCache | None = None) -> SmoothBeat:
    """The differentiation stage on a prepared trace (cached per trace, N, period, smoother)."""
    key = (prepared.digest, prepared.n_rods, prepared.period, differentiation)
    return _cached(cache, "smooth", key,
                   lambda: differentiation.smooth(prepared.phase, prepared.phi_frames))


# ------------------------------------------------------------- functional
def phase_grid(n_intervals: int, *, min_samples: int = 400, per_interval: int | None = None):
    """Midpoint grid with the same number of samples in each interval (quadrature for ∫dt)."""
    m = per_interval or max(4, int(np.ceil(min_samples / n_intervals)))
    g = m * n_intervals
    return (np.arange(g) + 0.5) / g


@dataclass(frozen=True)
class WeakForm:
    """Match the equations tested against windows in each interval (needs only φ, φ̇)."""

    samples_per_interval: int = WEAK_SAMPLES_PER_INTERVAL
    min_samples: int = 400
    name: ClassVar[FunctionalName] = "weak"

    def grid(self, n_intervals: int) -> np.ndarray:
        m = max(self.samples_per_interval, int(np.ceil(self.min_samples / n_intervals)))
        return phase_grid(n_intervals, per_interval=m)

    def interval_stats(self, forces: InverseForces, n_intervals: int, damping: float):
        return weak_interval_stats(forces.phi, forces.dphi, n_intervals, damping)


@dataclass(frozen=True)
class StrongForm:
    """Match the forces at every sample of the grid (needs φ̈)."""

    min_samples: int = 400
    name: ClassVar[FunctionalName] = "strong"

    def grid(self, n_intervals: int) -> np.ndarray:
        return phase_grid(n_intervals, min_samples=self.min_samples)

    def interval_stats(self, forces: InverseForces, n_intervals: int, damping: float):
        return None


Functional = WeakForm | StrongForm


def make_functional(spec: FunctionalName | Functional) -> Functional:
    """A functional object from its name ("weak", "strong") or as given."""
    if isinstance(spec, WeakForm | StrongForm):
        return spec
    if spec == "weak":
        return WeakForm()
    if spec == "strong":
        return StrongForm()
    raise CiliaInputError(f"unknown functional {spec!r}; choose 'weak' or 'strong'")


# ---------------------------------------------------------------- forces
def forces_on_grid(smooth: SmoothBeat, t: np.ndarray) -> InverseForces:
    """The inverse-dynamics stage: φ̃, φ̃', φ̃'' on the grid and the forces they need."""
    return inverse_forces(t, smooth(t, 0), smooth(t, 1), smooth(t, 2))


def forces_prepared(prepared: PreparedTrace, differentiation: Differentiation, smooth: SmoothBeat,
                    functional: Functional, n_intervals: int, *,
                    cache: StageCache | None = None) -> InverseForces:
    """:func:`forces_on_grid` on the functional's grid (cached like the smoothing, plus the grid)."""
    key = (prepared.digest, prepared.n_rods, prepared.period, differentiation, functional,
           int(n_intervals))
    return _cached(cache, "forces", key,
                   lambda: forces_on_grid(smooth, functional.grid(n_intervals)))


# ------------------------------------------------------------------- laws
@dataclass(frozen=True)
class FreeLaw:
    """The paper's law: c and ψ⁰ piecewise constant on L intervals, c ≤ C (eqs. 6–8).

    ``n_intervals=None`` lets :func:`cilia_core.fit` choose L (50, capped at the frames
    per beat).
    """

    n_intervals: int | None = None
    stiffness_max: float = np.inf
    name: ClassVar[ControlLaw] = "free"

    def identify(self, forces: InverseForces, *, damping: float,
                 effects: Sequence[str | Effect] = (),
                 functional: Functional = WeakForm()) -> Identification:
        """Exact identification (jointly with the effects' θ when there are any)."""
        n_int = _need_intervals(self)
        if effects:
            return identify_for_fit(
                "free", forces.t, forces.phi, forces.dphi, forces.q_rel, damping=damping,
                effects=effects, n_intervals=n_int, stiffness_max=self.stiffness_max,
                functional=functional.name)
        stats = functional.interval_stats(forces, n_int, damping)
        ident = identify_free(forces.psi, forces.positional_target(damping), n_int,
                              stiffness_max=self.stiffness_max, stats=stats)
        m = forces.t.size // n_int
        c_t = np.repeat(ident.c, m, axis=0)
        p0_t = np.repeat(ident.psi0, m, axis=0)
        return replace(ident, q_model=-c_t * (forces.psi - p0_t) - damping * forces.dpsi)


@dataclass(frozen=True)
class SmoothLaw:
    """Constant c_i ≤ C and ψ⁰_i(t) of ``n_harmonics`` harmonics; L is the display/weak grid.
    ``c_harmonics`` > 0 lets each c_i(t) vary in [0, C] with that many harmonics of its own
    (docs/model.md §4; without effects only)."""

    n_intervals: int | None = None
    n_harmonics: int = 2
    stiffness_max: float = np.inf
    c_harmonics: int = 0
    name: ClassVar[ControlLaw] = "smooth"

    def identify(self, forces: InverseForces, *, damping: float,
                 effects: Sequence[str | Effect] = (),
                 functional: Functional = WeakForm()) -> Identification:
        """Bounded linear least squares, jointly with the effects' θ."""
        return identify_for_fit(
            "smooth", forces.t, forces.phi, forces.dphi, forces.q_rel, damping=damping,
            effects=effects, n_intervals=_need_intervals(self), n_harmonics=self.n_harmonics,
            c_harmonics=self.c_harmonics, stiffness_max=self.stiffness_max,
            functional=functional.name)


Law = FreeLaw | SmoothLaw


def _need_intervals(law: Law) -> int:
    if law.n_intervals is None:
        raise CiliaInputError("the law needs n_intervals (fit chooses it when it is None)")
    return int(law.n_intervals)


def make_law(control: ControlLaw, *, n_intervals: int | None, stiffness_max: float,
             n_harmonics: int = 2, c_harmonics: int = 0) -> Law:
    """The law object for ``fit``'s ``control`` keyword."""
    if control == "free":
        if c_harmonics:
            raise CiliaInputError("c(t)'s harmonics (c_harmonics) belong to the smooth law: "
                                  "choose control='smooth'")
        return FreeLaw(n_intervals=n_intervals, stiffness_max=stiffness_max)
    if control == "smooth":
        return SmoothLaw(n_intervals=n_intervals, n_harmonics=n_harmonics,
                         stiffness_max=stiffness_max, c_harmonics=c_harmonics)
    raise CiliaInputError(f"unknown control law {control!r}; choose 'free' or 'smooth'")


# ---------------------------------------------------------------- verifier
@dataclass(frozen=True)
class ForwardVerifier:
    """Simulate the identified model from the smoothed beat's start, over one cycle."""

    rtol: float = 1e-4
    atol: float = 1e-6
    method: str = "BDF3"

    def verify(self, ident: Identification, smooth: SmoothBeat, t: np.ndarray, *,
               damping: float) -> ForwardResult:
        """The forward motion at ``t``; a model that cannot be simulated gives NaN, not an error."""
        phi0, dphi0 = smooth(np.array([0.0]), 0)[0], smooth(np.array([0.0]), 1)[0]
        try:
            return simulate(ident.control, damping=damping, phi0=phi0, dphi0=dphi0, t_eval=t,
                            rtol=self.rtol, atol=self.atol, extras=ident.extras,
                            method=self.method)
        except (np.linalg.LinAlgError, FloatingPointError, RuntimeError, ValueError) as exc:
            # an identified model can be unphysical (e.g. infinite stiffness): report, go on
            nan = np.full((t.size, ident.c.shape[1]), np.nan)
            return ForwardResult(t=t, phi=nan, dphi=nan.copy(), nfev=0, njev=0, nlu=0,
                                 n_steps=0, success=False, message=str(exc))


def beat_error(forward: ForwardResult | None, phi: np.ndarray) -> np.ndarray:
    """K_i = ∫(φ_i − φ̃_i)² dt per rod: ∞ when the simulation failed, NaN when not run."""
    if forward is None:
        return np.full(phi.shape[1], np.nan)
    if not forward.success:
        return np.full(phi.shape[1], np.inf)
    return np.mean((forward.phi - phi) ** 2, axis=0)


@dataclass(frozen=True)
class FitStages:
    """The stage objects one fit ran (``verifier`` None: not verified)."""

    differentiation: Differentiation
    functional: Functional
    law: Law
    verifier: ForwardVerifier | None
    effects: tuple[str | Effect, ...] = ()
