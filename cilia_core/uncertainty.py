"""Coefficient uncertainty of a found effect, by a parametric bootstrap of its θ search.

The θ search's own ± (:func:`cilia_core.trajectory.fit_effect`, Gauss–Newton) treats the
held-out residual as white noise at a fixed control. Most of θ's scatter comes from
elsewhere: the training beats' noise moves the control identified from them, and the
control moves θ. On a smooth-law damping beat (N = 8, 3 beats × 100 frames, 0.1°) the
standard deviation of b2 over 12 noise draws was 6.4× the median Gauss–Newton ±
(docs/model.md, "Coefficient uncertainty"). So a calibrated diagnosis gives each
significant effect the ± of a parametric bootstrap:

1. **The fitted model's beat.** The control of the effect's law is identified on the whole
   recording *with* the effect at θ̂ (and the effects already included), run until
   periodic and sampled at the frames' phases (:func:`cilia_core.calibrate.null_motion`).
2. **Replicates.** Fresh Gaussian noise of the trace's σ̂ on that beat, then exactly the
   trace's scoring: smoothing per fold, the law's held-out error and the θ search
   (:func:`cilia_core.calibrate.score_replicate`).
3. **The ±** is the standard deviation of the refitted θ*; ``bias`` is their mean less
   θ̂. A fitted model that never becomes periodic gives no ± (``ok`` is False): run over
   the recording instead, its replicates' mean came out 1960–3640 below a paper-law b2
   of 2700–5300. A model of another control class than the beat's own (a free law on the
   paper's law) adds an error the bootstrap cannot see: it only resamples the noise.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._workers import stream_tasks
from .calibrate import null_motion
from .effects import Effect
from .errors import CiliaSolverError
from .smoothing import SmoothBeat
from .trajectory import LawSpec

DEFAULT_REPLICATES = 20
MIN_REPLICATES = 5  # fewer finished replicates than this give no ±
METHOD = ("parametric bootstrap: θ refitted on {k} noise draws (σ̂) of the fitted model's beat "
          "(the law's control identified with the effect at θ̂)")


@dataclass(frozen=True)
class CoefficientBootstrap:
    """The bootstrap spread of one effect's coefficients."""

    effect: str
    law: str
    estimate: dict[str, float]  # θ̂, the trace's own
    se: dict[str, float]  # standard deviation of the replicates' θ* (nan: too few replicates)
    bias: dict[str, float]  # mean θ* − θ̂
    replicates: tuple[tuple[float, ...], ...]  # θ* of each finished replicate, in seed order
    requested: int
    failed: int  # replicates whose scoring failed
    distance_rad: float  # RMS distance of the fitted model's beat from the data
    settled: bool  # False: the fitted model never became periodic and the recording was run
    seconds: float
    message: str = ""
    method: str = field(default="")

    @property
    def ok(self) -> bool:
        """The ± stands: enough replicates, of a fitted model that is a periodic beat."""
        return self.settled and len(self.replicates) >= MIN_REPLICATES

    def to_json(self) -> dict[str, Any]:
        def num(v: float) -> float | None:
            return float(v) if np.isfinite(v) else None

        return {"effect": self.effect, "law": self.law, "ok": self.ok,
                "estimate": {k: num(v) for k, v in self.estimate.items()},
                "se": {k: num(v) for k, v in self.se.items()},
                "bias": {k: num(v) for k, v in self.bias.items()},
                "replicates": [list(r) for r in self.replicates], "requested": self.requested,
                "failed": self.failed, "distance_rad": num(self.distance_rad),
                "settled": bool(self.settled),
                "seconds": float(self.seconds), "method": self.method, "message": self.message}


def bootstrap_coefficients(
    phase: np.ndarray,
    phi: np.ndarray,
    beat: np.ndarray,
    beats: Sequence[int],
    spec: LawSpec,
    effect: Effect,
    theta: np.ndarray,
    *,
    damping: float,
    sigma: float,
    whole: SmoothBeat | None = None,
    included: Sequence[Effect] = (),
    inc_theta: np.ndarray | None = None,
    cycles: np.ndarray | None = None,
    options: dict[str, Any] | None = None,
    n_boot: int = DEFAULT_REPLICATES,
    seed: int = 0,
    jobs: int = 1,
    budget: float = np.inf,
    say: Callable[[int, int], None] | None = None,
    cancel: threading.Event | None = None,
) -> CoefficientBootstrap:
    """θ's bootstrap spread under the fitted model of ``spec`` + ``effect`` at ``theta``.

    ``options`` are :func:`~cilia_core.calibrate.score_replicate`'s (smoothing, refinement,
    stiffness_max, functional, max_nfev, the trace's refinement Jacobians ``chords``), so
    that each replicate is scored as the trace was. Replicates are drawn in seed order
    until ``n_boot`` finish or ``budget`` seconds pass; ``say(done, n_boot)`` reports each.
    """
    t0 = time.perf_counter()
    opt = dict(options or {})
    th_in = np.zeros(0) if inc_theta is None else np.asarray(inc_theta, dtype=float)
    theta = np.asarray(theta, dtype=float)
    names = effect.coefficients
    est = {c: float(v) for c, v in zip(names, theta, strict=True)}
    nan = dict.fromkeys(names, float("nan"))
    method = METHOD.format(k=n_boot)
    info: dict[str, Any] = {}
    try:
        clean, dist = null_motion(
            phase, phi, spec, damping=damping, effects=(*included, effect),
            theta=np.concatenate([th_in, theta]), smoothing=opt.get("smoothing"), smooth=whole,
            sigma=sigma, cycles=cycles, stiffness_max=opt.get("stiffness_max", np.inf),
            functional=opt.get("functional", "weak"), info=info)
    except (RuntimeError, CiliaSolverError, np.linalg.LinAlgError, ValueError) as exc:
        return CoefficientBootstrap(effect.name, spec.label, est, nan, nan, (), n_boot, 0,
                                    float("nan"), False, time.perf_counter() - t0,
                                    f"the fitted model could not be simulated: {str(exc)[:200]}",
                                    method)
    payload = {"boot": dict(clean=clean, sigma=float(sigma), phase=phase, beat=beat, beats=beats,
                            spec=spec, effect=effect,
                            options=dict(damping=damping, included=tuple(included),
                                         inc_theta=th_in, **opt))}
    got: dict[int, tuple[float, ...] | None] = {}
    sent = [0]

    def next_task():
        if sent[0] >= n_boot or time.perf_counter() - t0 >= budget:
            return None
        b = sent[0]
        sent[0] += 1
        return ("boot", b, {"seed": int(seed) * 1_000_003 + 104_729 + b})

    def done(key, res):
        got[key] = res
        if say is not None:
            say(len(got), n_boot)

    stream_tasks(next_task, None, n_jobs=jobs, on_done=done, cancel=cancel, payload=payload)
    reps = tuple(got[b] for b in sorted(got) if got[b] is not None)
    failed = sum(1 for v in got.values() if v is None)
    msg = []
    if not info.get("settled", True):
        msg.append("the fitted model never became periodic (its beat was run over the recording "
                   "instead, and is not a beat like the data's), so its spread is not used as the ±")
    if len(got) < n_boot:
        msg.append(f"{len(got)} of {n_boot} replicates within the {budget:g} s budget")
    if failed:
        msg.append(f"{failed} replicate(s) failed to score")
    if len(reps) >= MIN_REPLICATES:
        arr = np.array(reps)
        se = {c: float(v) for c, v in zip(names, arr.std(axis=0, ddof=1), strict=True)}
        bias = {c: float(m - est[c]) for c, m in zip(names, arr.mean(axis=0), strict=True)}
    else:
        se, bias = nan, nan
        msg.append(f"only {len(reps)} replicate(s) finished (≥ {MIN_REPLICATES} needed): no ±")
    return CoefficientBootstrap(effect.name, spec.label, est, se, bias, reps, n_boot, failed,
                                float(dist), bool(info.get("settled", True)),
                                time.perf_counter() - t0, "; ".join(msg),
                                METHOD.format(k=len(reps)))
